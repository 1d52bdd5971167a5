"""Hair bases: where roots grow (in the base's own frame) and what hair must not pass.

A base yields roots (position, unit direction) in its local frame, per-root hair
properties, a collider that keeps vertices outside it (resolved in the base frame), and
the surface to draw.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from sim.scene import BaseSpec, HairSpec, SceneError

if TYPE_CHECKING:
    from sim.bases.mesh import MeshData, MeshRoots
    from sim.sagfree import RestFit

__all__ = ["Base", "Collider", "build_base"]

PROPERTY_KEYS = (
    "length",
    "mass_per_length",
    "bend_stiffness",
    "stretch_stiffness",
    "damping",
    "drag",
    "curvature",
)


class Collider(Protocol):
    """Keeps vertices outside the base (in the base frame). ``surface`` is a mesh
    collider's mesh (sim.kernels.sdf.MeshSurface; None for the ellipsoid): roots are placed
    against it and ``max_penetration`` is measured against it, whatever the collider's own
    approximation; ``fit`` is the SDF grid's measured error (sim.kernels.sdf.SdfFit; None
    for the others)."""

    surface: Any
    fit: Any

    def collide(
        self,
        vertex_pos: np.ndarray,
        vertex_inv_mass: np.ndarray,
        partition_vertex_offsets: np.ndarray,
        base_rot: np.ndarray,
        base_pos: np.ndarray,
        out_depth: np.ndarray,
        out_count: np.ndarray,
    ) -> None: ...

    def resolve(
        self,
        model: Any,
        state: Any,
        base_rot: np.ndarray,
        base_pos: np.ndarray,
        iterations: int,
        length_tolerance: float,
        inv_h: float,
        out_depth: np.ndarray,
        out_count: np.ndarray,
        out_bad: np.ndarray,
    ) -> int:
        """The post-step stages after a solver step (sim/simulation.py, stage c and d):
        per strand, root to tip, each vertex alternates push-out and length step (none
        when `length_tolerance` is 0), at most `iterations` pushes, until both hold; then
        the velocity correction v += (x - x_before) * inv_h and the non-finite flag in
        `out_bad`; `out_depth` / `out_count` per partition: the largest push and the
        pushes summed. Returns the number of strands flagged."""
        ...


@dataclass
class _EllipsoidCollider:
    semi_axes: np.ndarray
    margin: float
    surface: Any = None  # exact already: the analytic ellipsoid is the collider
    fit: Any = None

    def collide(self, vertex_pos, vertex_inv_mass, pvo, base_rot, base_pos, out_depth, out_count):
        from sim.kernels.collide_ellipsoid import collide_ellipsoid

        collide_ellipsoid(
            vertex_pos, vertex_inv_mass, pvo, base_rot, base_pos, self.semi_axes, self.margin,
            out_depth, out_count,
        )  # fmt: skip

    def resolve(
        self, model, state, base_rot, base_pos, iterations, length_tolerance, inv_h,
        out_depth, out_count, out_bad,
    ) -> int:  # fmt: skip
        """`Collider.resolve` in one pass per strand (collide_constrain_ellipsoid)."""
        from sim.kernels.collide_ellipsoid import collide_constrain_ellipsoid

        m = model
        return collide_constrain_ellipsoid(
            m.strand_offsets, m.partition_strand_offsets, m.vertex_inv_mass,
            m.segment_rest_length, base_rot, base_pos, self.semi_axes, self.margin, iterations,
            length_tolerance, inv_h, state.vertex_pos, state.vertex_vel, out_depth, out_count,
            out_bad,
        )  # fmt: skip


@dataclass
class _BspCollider:
    tree: Any
    directions: np.ndarray
    margin: float
    surface: Any = None  # sim.kernels.sdf.MeshSurface: the mesh, for exact measures
    fit: Any = None  # a BSP is exact: no grid error

    def collide(self, vertex_pos, vertex_inv_mass, pvo, base_rot, base_pos, out_depth, out_count):
        from sim.kernels.bsp import collide_bsp

        t = self.tree
        collide_bsp(
            vertex_pos, vertex_inv_mass, pvo, base_rot, base_pos, t.node_plane, t.node_front,
            t.node_back, t.cell_origin, t.cell_inv_size, t.cell_node, self.directions,
            self.margin, out_depth, out_count,
        )  # fmt: skip

    def resolve(
        self, model, state, base_rot, base_pos, iterations, length_tolerance, inv_h,
        out_depth, out_count, out_bad,
    ) -> int:  # fmt: skip
        """`Collider.resolve` in one pass per strand (collide_constrain_bsp)."""
        from sim.kernels.bsp import collide_constrain_bsp

        m, t = model, self.tree
        return collide_constrain_bsp(
            m.strand_offsets, m.partition_strand_offsets, m.vertex_inv_mass,
            m.segment_rest_length, base_rot, base_pos, t.node_plane, t.node_front, t.node_back,
            t.cell_origin, t.cell_inv_size, t.cell_node, self.directions, self.margin,
            iterations, length_tolerance, inv_h, state.vertex_pos, state.vertex_vel, out_depth,
            out_count, out_bad,
        )  # fmt: skip


@dataclass
class _SdfCollider:
    grid: Any
    margin: float
    surface: Any = None  # sim.kernels.sdf.MeshSurface: the mesh, for exact measures
    fit: Any = None  # sim.kernels.sdf.SdfFit: the grid's measured error and resolution

    def collide(self, vertex_pos, vertex_inv_mass, pvo, base_rot, base_pos, out_depth, out_count):
        from sim.kernels.sdf import collide_sdf

        g = self.grid
        collide_sdf(
            vertex_pos, vertex_inv_mass, pvo, base_rot, base_pos, g.origin, g.spacing, g.values,
            self.margin, out_depth, out_count,
        )  # fmt: skip

    def resolve(
        self, model, state, base_rot, base_pos, iterations, length_tolerance, inv_h,
        out_depth, out_count, out_bad,
    ) -> int:  # fmt: skip
        """`Collider.resolve` in one pass per strand (collide_constrain_sdf)."""
        from sim.kernels.sdf import collide_constrain_sdf

        m, g = model, self.grid
        return collide_constrain_sdf(
            m.strand_offsets, m.partition_strand_offsets, m.vertex_inv_mass,
            m.segment_rest_length, base_rot, base_pos, g.origin, g.spacing, g.values,
            self.margin, iterations, length_tolerance, inv_h, state.vertex_pos,
            state.vertex_vel, out_depth, out_count, out_bad,
        )  # fmt: skip


@dataclass
class Base:
    """Roots and surfaces in the base frame (world = R local + p at the base pose)."""

    root_local: np.ndarray  # [m] (S, 3)
    root_dir: np.ndarray  # (S, 3) unit
    properties: dict[str, np.ndarray]  # per-root values (S,) or (S, 3) for "color"
    initial_pos: np.ndarray  # [m] (3,) initial base position
    collider: Collider | None = None
    surface_vertices: np.ndarray | None = None  # [m] (N, 3) for drawing, base frame
    surface_faces: np.ndarray | None = None  # (F, 3)
    surface_colors: np.ndarray | None = None  # (F, 3) per-face colour 0..1
    strands: tuple[np.ndarray, np.ndarray] | None = None  # groom: (points, offsets), base frame
    warnings: list[str] = field(default_factory=list)  # given before a run (e.g. SDF error)
    root_binding: MeshRoots | None = None  # mesh: each root's triangle and barycentric
    root_shift: np.ndarray | None = None  # [m] (S,) groom on a mesh: how far binding moved roots
    rest_fit: RestFit | None = None  # a groom's sag-free rest (set by the builder)


def _defaults(hair: HairSpec, count: int) -> dict[str, np.ndarray]:
    props = {k: np.full(count, float(getattr(hair, k))) for k in PROPERTY_KEYS}
    props["color"] = np.tile(np.asarray(hair.color, dtype=np.float64), (count, 1))
    return props


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    if np.any(n < 1e-12):
        raise SceneError(f"{what}: zero-length direction")
    return v / n


def _ellipsoid_mesh(semi_axes: np.ndarray, rings: int = 48) -> tuple[np.ndarray, np.ndarray]:
    phi = np.linspace(0, np.pi, rings + 1)
    theta = np.linspace(0, 2 * np.pi, 2 * rings, endpoint=False)
    P, T = np.meshgrid(phi, theta, indexing="ij")
    verts = (
        np.stack([np.cos(T) * np.sin(P), np.sin(T) * np.sin(P), np.cos(P)], axis=-1).reshape(-1, 3)
        * semi_axes
    )
    nt = len(theta)
    faces = []
    for i in range(rings):
        for j in range(nt):
            a = i * nt + j
            b = i * nt + (j + 1) % nt
            faces.append((a, a + nt, b))
            faces.append((b, a + nt, b + nt))
    return verts, np.asarray(faces, dtype=np.int64)


def _groom_strands(hair: HairSpec, base: BaseSpec) -> tuple[np.ndarray, np.ndarray]:
    """The groom of ``hair.file`` in metres, Z-up (``[base] scale`` and ``up``), resampled
    to ``hair.segments``; a strand of zero length is refused with its index."""
    from sim.bases.groom import GroomError, read_hair, read_tfx, resample_strands, to_z_up

    path = hair.file
    assert path is not None
    readers = {".tfx": read_tfx, ".hair": read_hair}
    reader = readers.get(path.suffix.lower())
    if reader is None:
        raise SceneError(
            f"hair.file: {path}: unknown groom format {path.suffix!r} (expected .tfx, .hair)"
        )
    # a file that cannot be read or parsed is the scene's error: name the key and the path
    try:
        groom = reader(path)
        points = groom.points * base.scale
        if base.up == "y":
            points = to_z_up(points)
        _check_strand_lengths(points, groom.strand_offsets)
        points, offsets = resample_strands(points, groom.strand_offsets, hair.segments)[:2]
    except OSError as exc:
        raise SceneError(f"hair.file: {path}: cannot read: {exc.strerror or exc}") from exc
    except GroomError as exc:
        text = str(exc)
        raise SceneError(
            f"hair.file: {text}" if text.startswith(str(path)) else f"hair.file: {path}: {text}"
        ) from exc
    return points, offsets


def _check_strand_lengths(points: np.ndarray, offsets: np.ndarray) -> None:
    """Refuse a strand of zero length (one point, or all its points at one place): it
    has no rest length to simulate."""
    from sim.bases.groom import GroomError, strand_lengths

    zero = np.flatnonzero(strand_lengths(points, offsets) <= 0.0)
    if zero.size:
        s = int(zero[0])
        raise GroomError(
            f"strand {s} has zero length: {offsets[s + 1] - offsets[s]} point(s), all at "
            f"{points[offsets[s]].tolist()} ({zero.size} strand(s) of zero length in all)"
        )


def build_base(base: BaseSpec, hair: HairSpec) -> Base:
    """Roots, properties and collider of the scene's base (all in the base frame)."""
    groom = _groom_strands(hair, base) if hair.file is not None else None
    if base.kind == "explicit":
        if groom is not None and not base.roots:
            points, offsets = groom
            roots = points[offsets[:-1]]
            dirs = _unit(points[offsets[:-1] + 1] - roots, "hair.file first segment")
        else:
            roots = np.asarray(base.roots, dtype=np.float64).reshape(-1, 3)
            dirs = _unit(np.asarray(base.directions, dtype=np.float64).reshape(-1, 3), "base")
        out = Base(roots, dirs, _defaults(hair, len(roots)), np.zeros(3), strands=groom)
        return out
    if base.kind == "ellipsoid":
        if groom is not None:
            raise SceneError("hair.file: grooms bind to explicit or mesh bases, not ellipsoids")
        return _build_ellipsoid_base(base, hair)
    return _build_mesh_base(base, hair, groom)


def _build_ellipsoid_base(base: BaseSpec, hair: HairSpec) -> Base:
    from sim.bases.ellipsoid import interpolate_pole_values, sample_ellipsoid_roots

    semi = np.asarray(base.semi_axes, dtype=np.float64)
    try:
        er = sample_ellipsoid_roots(
            semi_axes=semi,
            phi=base.phi,
            theta=base.theta,
            strand_count=int(base.strand_count or 0),
            seed=base.seed,
            density=base.density_expr,
        )
    except ValueError as exc:
        raise SceneError(f"base: {exc}") from exc
    props = _defaults(hair, len(er.position))
    unit_dir = er.position / np.linalg.norm(er.position, axis=1, keepdims=True)
    for key, poles in hair.poles.items():
        props[key] = np.asarray(interpolate_pole_values(unit_dir, poles), dtype=np.float64)
    verts, faces = _ellipsoid_mesh(semi)
    collider = (
        _EllipsoidCollider(semi, float(base.margin)) if base.collision == "ellipsoid" else None
    )
    return Base(
        er.position,
        er.normal,
        props,
        np.asarray(base.center, dtype=np.float64),
        collider=collider,
        surface_vertices=verts,
        surface_faces=faces,
        surface_colors=np.tile([0.85, 0.7, 0.6], (len(faces), 1)),
    )


def _load_base_mesh(base: BaseSpec, key: str) -> MeshData:
    from sim.bases.mesh import MeshError, load_mesh

    path = base.path if key == "base.path" else base.collision_path
    assert path is not None
    try:
        return load_mesh(path, scale=base.scale, up=base.up)
    except MeshError as exc:
        raise SceneError(f"{key}: {exc}") from exc


def _build_mesh_base(
    base: BaseSpec, hair: HairSpec, groom: tuple[np.ndarray, np.ndarray] | None
) -> Base:
    mesh = _load_base_mesh(base, "base.path")
    warnings: list[str] = []
    shift = None
    if groom is None:
        roots = _sample_roots(base, mesh)
        dirs = roots.normal
    else:
        roots, groom, shift = _bind_groom(mesh, groom)
        points, offsets = groom
        dirs = _unit(points[offsets[:-1] + 1] - roots.position, "hair.file first segment")
        warnings.append(
            f"hair.file: {len(shift)} groom roots moved onto the mesh with their strands, "
            f"by up to {shift.max() * 1e3:.3g} mm (median {np.median(shift) * 1e3:.3g} mm)"
        )
    props = _defaults(hair, roots.strand_count)
    for mi, name in enumerate(mesh.material_names):
        sel = roots.material_index == mi
        for key, value in base.materials.get(name, {}).items():
            if key != "density":
                props[key][sel] = value
    collider = _mesh_collider(base, mesh)
    if collider is not None and collider.fit is not None:
        warnings.extend(w for w in [collider.fit.warning()] if w)
    return Base(
        roots.position,
        dirs,
        props,
        np.zeros(3),
        collider=collider,
        surface_vertices=mesh.vertices,
        surface_faces=mesh.faces,
        surface_colors=mesh.material_colors[mesh.face_material],
        strands=groom,
        warnings=warnings,
        root_binding=roots,
        root_shift=shift,
    )


def _sample_roots(base: BaseSpec, mesh: MeshData) -> MeshRoots:
    from sim.bases.mesh import MeshError, sample_mesh_roots

    weights: dict[str, float] | None = None
    if base.hair_materials is not None:
        weights = {
            name: float(base.materials.get(name, {}).get("density", 1.0))
            for name in base.hair_materials
        }
    try:
        return sample_mesh_roots(
            mesh,
            materials=weights,
            strand_count=base.strand_count,
            density=base.density,
            seed=base.seed,
        )
    except MeshError as exc:
        raise SceneError(f"base.hair_materials: {exc}") from exc


def _bind_groom(
    mesh: MeshData, groom: tuple[np.ndarray, np.ndarray]
) -> tuple[MeshRoots, tuple[np.ndarray, np.ndarray], np.ndarray]:
    """Each groom root bound to its nearest triangle and its strand moved with it:
    (the binding, the moved strands, how far each root moved [m] (S,)). A root farther
    off the mesh than its strand is long is refused: the groom and the mesh disagree in
    units or axes."""
    from sim.bases.groom import strand_lengths
    from sim.bases.mesh import bind_roots

    points, offsets = groom
    first = offsets[:-1]
    binding = bind_roots(mesh, points[first])
    offset = binding.position - points[first]
    distance = np.linalg.norm(offset, axis=1)
    length = strand_lengths(points, offsets)
    far = np.flatnonzero(distance > length)
    if far.size:
        s = int(far[np.argmax(distance[far])])
        raise SceneError(
            f"hair.file: {far.size} of {len(first)} roots lie farther from the mesh than "
            f"their strand is long; strand {s} is {distance[s]:.3g} m off it and "
            f"{length[s]:.3g} m long: check [base] scale (file units -> m, for the mesh "
            "and the groom together) and up ('y' or 'z')"
        )
    moved = points + np.repeat(offset, np.diff(offsets), axis=0)
    moved[first] = binding.position  # exactly on the surface, as the binding puts it
    return binding, (moved, offsets), distance


def _mesh_collider(base: BaseSpec, mesh: MeshData) -> Collider | None:
    """The collider of ``[base] collision`` against the collision mesh (the visual one
    where ``collision_path`` is absent)."""
    from sim.bases.mesh import MeshError, check_closed

    if base.collision == "none":
        return None
    if base.collision_path is not None:
        cmesh = _load_base_mesh(base, "base.collision_path")
    else:
        cmesh = mesh  # the visual surface; the scene's margin keeps hair off it
    try:
        check_closed(cmesh)
    except MeshError as exc:
        key = "base.collision_path" if base.collision_path else "base.path"
        raise SceneError(f"{key}: {exc}") from exc
    if base.collision == "bsp":
        from sim.kernels.bsp import build_bsp, default_directions
        from sim.kernels.sdf import build_mesh_surface

        tree = build_bsp(cmesh)
        return _BspCollider(
            tree, default_directions(), float(base.margin), build_mesh_surface(cmesh, bsp=tree)
        )
    return _sdf_collider(cmesh, base)


# the last SDF collider built, by mesh and settings: a density edit regrows the roots but
# keeps the collision mesh, and a fine grid takes seconds to build
_SDF_CACHE: dict[tuple, _SdfCollider] = {}


def _sdf_collider(cmesh: Any, base: BaseSpec) -> _SdfCollider:
    """A signed-distance collider for the scene's margin: the grid's resolution chosen by
    its error measured against the mesh (sim.kernels.sdf.fit_sdf_grid) at surface points
    sampled area-weighted with a fixed seed, within base.sdf_max_cells."""
    from sim.bases.mesh import sample_mesh_roots
    from sim.kernels.bsp import build_bsp
    from sim.kernels.sdf import SDF_ERROR_SAMPLES, build_mesh_surface, fit_sdf_grid, sdf_grid_key

    pad = 4 * base.margin + 0.01
    key = (sdf_grid_key(cmesh, 0, pad), float(base.margin), int(base.sdf_max_cells))
    if key in _SDF_CACHE:
        return _SDF_CACHE[key]
    tree = build_bsp(cmesh)
    sample = sample_mesh_roots(cmesh, strand_count=SDF_ERROR_SAMPLES, seed=0)
    # the face's own normal: exact on the triangle (interpolated vertex normals are not)
    normals = cmesh.face_normals[sample.face_index]
    fit = fit_sdf_grid(
        cmesh, margin=float(base.margin), pad=pad, max_cells=int(base.sdf_max_cells),
        points=sample.position, normals=normals, bsp=tree,
    )  # fmt: skip
    collider = _SdfCollider(
        fit.grid, float(base.margin), surface=build_mesh_surface(cmesh, bsp=tree), fit=fit
    )
    _SDF_CACHE.clear()
    _SDF_CACHE[key] = collider
    return collider
