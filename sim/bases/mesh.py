"""Mesh hair base: load a triangle mesh with materials, grow roots on chosen materials, or
bind given roots (a groom's) to their nearest triangles (:func:`bind_roots`).

Hair grows where a "hair material" is applied (DESIGN.md section 1); each material may
carry its own relative density. A separate collision mesh (usually the visual mesh
expanded by a margin, :func:`expand_mesh`) must be closed (:func:`check_closed`) to be
turned into a BSP tree (:mod:`sim.kernels.bsp`) or a signed-distance grid
(:mod:`sim.kernels.sdf`).

Formats: OBJ (+MTL) through our own parser (:mod:`sim.bases.objfile`; trimesh 5.2
mis-reads negative OBJ indices), GLB/glTF and PLY through ``trimesh.load_scene``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np

from sim.bases.groom import to_z_up
from sim.bases.objfile import ObjParseError, read_obj
from sim.kernels.sdf import closest_faces

__all__ = [
    "MeshData",
    "MeshError",
    "MeshRoots",
    "bind_roots",
    "check_closed",
    "expand_mesh",
    "load_mesh",
    "merge_vertex_positions",
    "sample_mesh_roots",
]

# Colour given to materials whose file states none.
DEFAULT_COLOR = (0.5, 0.5, 0.5)
# A face whose area is below this fraction of (bounding-box diagonal)^2 is degenerate.
DEGENERATE_AREA_FRACTION = 1e-14
# Vertices closer than this fraction of the bounding-box diagonal are merged.
MERGE_TOLERANCE_FRACTION = 1e-8

_TRIMESH_SUFFIXES = (".glb", ".gltf", ".ply")
_SUPPORTED = (".obj", *_TRIMESH_SUFFIXES)


class MeshError(ValueError):
    """A mesh file or a mesh-base request is invalid; the message names the file and problem."""


@dataclass(frozen=True, eq=False)
class MeshData:
    """A triangle mesh with per-face materials. Arrays are read-only.

    Attributes:
        vertices: [m], shape (vertex_count, 3), float64. Only referenced vertices.
        faces: shape (face_count, 3), int64; counter-clockwise seen from outside.
        face_material: shape (face_count,), int64; index into ``material_names``.
        material_names: material names, index = material id.
        material_colors: shape (material_count, 3), float64 in 0..1 (diffuse colour;
            grey where the file gives none).
        dropped_faces: number of degenerate (zero-area) faces removed at load.
        source: where the mesh came from (file path), for messages.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    material_names: list[str]
    material_colors: np.ndarray
    dropped_faces: int = 0
    source: str = field(default="<memory>")

    @property
    def vertex_count(self) -> int:
        """Number of vertices."""
        return int(self.vertices.shape[0])

    @property
    def face_count(self) -> int:
        """Number of triangles."""
        return int(self.faces.shape[0])

    @cached_property
    def face_cross(self) -> np.ndarray:
        """(b - a) x (c - a) per face [m^2], shape (face_count, 3): twice the area vector."""
        tri = self.vertices[self.faces]
        return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        """Face areas [m^2], shape (face_count,)."""
        return 0.5 * np.linalg.norm(self.face_cross, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """Unit face normals, shape (face_count, 3) (zero rows for degenerate faces)."""
        length = np.linalg.norm(self.face_cross, axis=1, keepdims=True)
        return np.divide(
            self.face_cross, length, out=np.zeros_like(self.face_cross), where=length > 0
        )

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals, shape (vertex_count, 3).

        Computed on the vertices as stored: vertices split in the file (hard edges,
        material seams) keep separate normals. Zero rows where undefined.
        """
        return _area_weighted_normals(self.vertices.shape[0], self.faces, self.face_cross)

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds [m], shape (2, 3): min row, max row."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def material_face_count(self, name: str) -> int:
        """Number of faces carrying material ``name``."""
        return int(np.count_nonzero(self.face_material == self._material_id(name)))

    def _material_id(self, name: str) -> int:
        try:
            return self.material_names.index(name)
        except ValueError:
            raise MeshError(
                f"{self.source}: mesh has no material {name!r}; "
                f"it has: {', '.join(repr(n) for n in self.material_names)}"
            ) from None


@dataclass(frozen=True, eq=False)
class MeshRoots:
    """Hair roots sampled on a mesh surface.

    Attributes:
        position: [m], shape (strand_count, 3), float64.
        normal: unit outward surface normal at each root, shape (strand_count, 3).
        face_index: triangle holding each root, shape (strand_count,), int64.
        material_index: material of that triangle, shape (strand_count,), int64.
        barycentric: barycentric coordinates in that triangle, shape (strand_count, 3).
    """

    position: np.ndarray
    normal: np.ndarray
    face_index: np.ndarray
    material_index: np.ndarray
    barycentric: np.ndarray

    @property
    def strand_count(self) -> int:
        """Number of roots."""
        return int(self.position.shape[0])


def _area_weighted_normals(vertex_count: int, faces: np.ndarray, cross: np.ndarray) -> np.ndarray:
    """Sum of face area vectors at each vertex, normalised; shape (vertex_count, 3)."""
    acc = np.zeros((vertex_count, 3))
    for corner in range(3):
        np.add.at(acc, faces[:, corner], cross)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, length, out=np.zeros_like(acc), where=length > 0)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _finish_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_material: np.ndarray,
    material_names: list[str],
    material_colors: np.ndarray,
    source: str,
) -> MeshData:
    """Validate, drop degenerate faces and unreferenced vertices, freeze."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    face_material = np.asarray(face_material, dtype=np.int64).reshape(-1)
    if faces.shape[0] == 0:
        raise MeshError(f"{source}: mesh has no faces")
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(vertices), axis=1)))
        raise MeshError(f"{source}: {bad} vertices have NaN or infinite coordinates")
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise MeshError(
            f"{source}: face index out of range: indices span {faces.min()}..{faces.max()} "
            f"but there are {vertices.shape[0]} vertices"
        )
    colors = np.array(material_colors, dtype=np.float64).reshape(len(material_names), 3)
    colors[~np.all(np.isfinite(colors), axis=1)] = DEFAULT_COLOR

    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    used = vertices[np.unique(faces)]
    diag = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
    keep = area2 > 2.0 * DEGENERATE_AREA_FRACTION * diag * diag
    dropped = int(np.count_nonzero(~keep))
    faces, face_material = faces[keep], face_material[keep]
    if faces.shape[0] == 0:
        raise MeshError(f"{source}: all {dropped} faces are degenerate (zero area)")

    referenced, inverse = np.unique(faces, return_inverse=True)
    return MeshData(
        vertices=_readonly(vertices[referenced]),
        faces=_readonly(inverse.reshape(-1, 3).astype(np.int64)),
        face_material=_readonly(face_material),
        material_names=list(material_names),
        material_colors=_readonly(colors),
        dropped_faces=dropped,
        source=source,
    )


def _load_obj(path: Path) -> tuple:
    try:
        data = read_obj(path)
    except ObjParseError as exc:
        raise MeshError(str(exc)) from None
    return (
        data.vertices,
        data.faces,
        data.face_material,
        data.material_names,
        data.material_colors,
    )


def _material_of(geometry, geometry_name: str) -> tuple[str, np.ndarray]:
    """Material name and diffuse colour (0..1, NaN if unknown) of a trimesh geometry."""
    material = getattr(getattr(geometry, "visual", None), "material", None)
    name = getattr(material, "name", None) or geometry_name
    color = np.full(3, np.nan)
    if material is not None:
        main = getattr(material, "main_color", None)
        if main is not None:
            color = np.asarray(main, dtype=np.float64)[:3] / 255.0
    return str(name), color


def _load_trimesh(path: Path) -> tuple:
    import trimesh  # heavy: import only when a non-OBJ mesh is loaded

    try:
        scene = trimesh.load_scene(str(path))
    except Exception as exc:  # trimesh raises many types for broken files
        raise MeshError(f"{path}: cannot read mesh: {type(exc).__name__}: {exc}") from None
    vertex_blocks, face_blocks, material_blocks = [], [], []
    names: list[str] = []
    colors: list[np.ndarray] = []
    offset = 0
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph[node]
        geometry = scene.geometry.get(geometry_name)
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue  # point clouds, paths
        v = np.asarray(geometry.vertices, dtype=np.float64)
        v = v @ transform[:3, :3].T + transform[:3, 3]
        f = np.asarray(geometry.faces, dtype=np.int64)
        if np.linalg.det(transform[:3, :3]) < 0:
            f = f[:, ::-1]  # a mirroring node transform flips the winding
        name, color = _material_of(geometry, geometry_name)
        if name not in names:
            names.append(name)
            colors.append(color)
        vertex_blocks.append(v)
        face_blocks.append(f + offset)
        material_blocks.append(np.full(len(f), names.index(name), dtype=np.int64))
        offset += len(v)
    if not face_blocks:
        raise MeshError(f"{path}: mesh has no faces")
    return (
        np.concatenate(vertex_blocks),
        np.concatenate(face_blocks),
        np.concatenate(material_blocks),
        names,
        np.array(colors).reshape(-1, 3),
    )


def load_mesh(path: str | Path, *, scale: float = 1.0, up: Literal["y", "z"] = "z") -> MeshData:
    """Load a triangle mesh with its materials.

    Args:
        path: an .obj (with optional .mtl), .glb, .gltf or .ply file.
        scale: factor from file units to metres (e.g. 0.001 for millimetres).
        up: the file's up axis; a Y-up file is turned Z-up (:func:`sim.bases.groom.to_z_up`,
            a rotation: the winding stays outward).

    Returns:
        :class:`MeshData`; polygons fan-triangulated, scene-graph transforms applied
        (glTF), degenerate faces dropped (counted in ``dropped_faces``), unreferenced
        vertices removed. Faces of a glTF/PLY file are grouped by material name (the
        geometry name where a geometry has no material).

    Raises:
        MeshError: missing or unreadable file, unknown format, no faces, NaN
            coordinates, a face index out of range.
    """
    path = Path(path)
    if not path.exists():
        raise MeshError(f"{path}: mesh file not found")
    if not path.is_file():
        raise MeshError(f"{path}: not a file")
    suffix = path.suffix.lower()
    if suffix == ".obj":
        vertices, faces, face_material, names, colors = _load_obj(path)
    elif suffix in _TRIMESH_SUFFIXES:
        vertices, faces, face_material, names, colors = _load_trimesh(path)
    else:
        raise MeshError(
            f"{path}: unknown mesh format {suffix or '(no suffix)'!r}; "
            f"supported: {', '.join(_SUPPORTED)}"
        )
    if not (np.isfinite(scale) and scale > 0):
        raise MeshError(f"{path}: scale must be a positive number, got {scale!r}")
    vertices = np.asarray(vertices, dtype=np.float64) * scale
    if up == "y":
        vertices = to_z_up(vertices)
    return _finish_mesh(vertices, faces, face_material, names, colors, str(path))


def mesh_from_arrays(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    face_material: np.ndarray | None = None,
    material_names: list[str] | None = None,
    source: str = "<memory>",
) -> MeshData:
    """Make a :class:`MeshData` from arrays (tests, generated meshes), cleaned as at load.

    Args:
        vertices: [m], shape (N, 3).
        faces: shape (F, 3) vertex indices.
        face_material: shape (F,) material ids (default all 0).
        material_names: names (default ``["default"]``).
        source: a label for messages.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if face_material is None:
        face_material = np.zeros(faces.shape[0], dtype=np.int64)
    names = list(material_names) if material_names is not None else ["default"]
    return _finish_mesh(
        vertices, faces, face_material, names, np.full((len(names), 3), np.nan), source
    )


def sample_mesh_roots(
    mesh: MeshData,
    *,
    materials: dict[str, float] | None = None,
    strand_count: int | None = None,
    density: float | None = None,
    seed: int = 0,
) -> MeshRoots:
    """Sample hair roots on the surface, area-weighted, on the chosen materials.

    Each root picks a face with probability proportional to (face area x material
    weight), then a uniform point in that triangle (the square-root trick, Osada et al.
    2002, "Shape distributions", eq. 1).

    Args:
        mesh: the visual mesh.
        materials: material name -> relative density weight (>= 0); faces of other
            materials get no hair. None: the whole surface with weight 1.
        strand_count: total number of roots. Give exactly one of this and ``density``.
        density: roots per m^2 of weight-1 surface; the count is
            round(density x sum(area x weight)).
        seed: seed of ``numpy.random.default_rng``.

    Returns:
        :class:`MeshRoots`; normals interpolated from area-weighted vertex normals (the
        face normal where that interpolation vanishes).

    Raises:
        MeshError: unknown material (the message lists the names the mesh has), a
            negative or non-finite weight, a hair region of zero area, neither or both
            of strand_count and density, a negative count.
    """
    if (strand_count is None) == (density is None):
        raise MeshError(
            f"{mesh.source}: give exactly one of strand_count and density "
            f"(got strand_count={strand_count!r}, density={density!r})"
        )
    weight = np.zeros(len(mesh.material_names))
    if materials is None:
        weight[:] = 1.0
        region = "the whole surface"
    else:
        if not materials:
            raise MeshError(f"{mesh.source}: hair materials are empty; give at least one name")
        for name, w in materials.items():
            if not (np.isfinite(w) and w >= 0):
                raise MeshError(
                    f"{mesh.source}: weight of material {name!r} must be finite and >= 0, got {w!r}"
                )
            weight[mesh._material_id(name)] = float(w)
        region = f"materials {', '.join(repr(n) for n in materials)}"
    face_weight = mesh.face_areas * weight[mesh.face_material]
    total = float(face_weight.sum())
    if not total > 0:
        raise MeshError(f"{mesh.source}: the hair region ({region}) has zero area")
    if density is not None:
        if not (np.isfinite(density) and density > 0):
            raise MeshError(f"{mesh.source}: density must be > 0 [1/m^2], got {density!r}")
        count = round(density * total)
    else:
        count = int(strand_count)
        if count < 0:
            raise MeshError(f"{mesh.source}: strand_count must be >= 0, got {strand_count!r}")

    rng = np.random.default_rng(seed)
    cdf = np.cumsum(face_weight)
    cdf /= cdf[-1]
    face = np.searchsorted(cdf, rng.random(count), side="right")
    # Rounding can put u just past the last positive-weight face: step back to one.
    positive = np.flatnonzero(face_weight > 0)
    face = np.minimum(face, positive[-1])
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)

    return _roots_at(mesh, face, bary)


def bind_roots(mesh: MeshData, points: np.ndarray) -> MeshRoots:
    """Bind each point to its nearest triangle: the closest point on the surface, as
    barycentric coordinates in that triangle (a root there rides the mesh exactly).

    Args:
        mesh: the surface (open or closed).
        points: [m], shape (n, 3), in the mesh's frame.

    Returns:
        :class:`MeshRoots` at the closest points (``position - points`` is how far each
        point is off the surface), normals as :func:`sample_mesh_roots` gives them.
    """
    tri = mesh.vertices[mesh.faces]
    face, closest = closest_faces(tri, points)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    # Cramer's rule on the triangle's Gram matrix (Ericson 2005, section 3.4)
    e0, e1, e2 = b - a, c - a, closest - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (e2 * e0).sum(1), (e2 * e1).sum(1)
    denom = d00 * d11 - d01 * d01  # > 0: degenerate faces are dropped at load
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    bary = np.clip(np.stack([1.0 - v - w, v, w], axis=1), 0.0, 1.0)
    return _roots_at(mesh, face, bary / bary.sum(axis=1, keepdims=True))


def _roots_at(mesh: MeshData, face: np.ndarray, bary: np.ndarray) -> MeshRoots:
    """Roots at barycentric ``bary`` (S, 3) in faces ``face`` (S,)."""
    corners = mesh.faces[face]  # (S, 3)
    position = np.einsum("sk,skj->sj", bary, mesh.vertices[corners])
    normal = np.einsum("sk,skj->sj", bary, mesh.vertex_normals[corners])
    length = np.linalg.norm(normal, axis=1)
    fallback = length < 1e-9
    normal[fallback] = mesh.face_normals[face[fallback]]
    length[fallback] = 1.0
    normal /= length[:, None]
    return MeshRoots(
        position=position,
        normal=normal,
        face_index=face.astype(np.int64),
        material_index=mesh.face_material[face].astype(np.int64),
        barycentric=bary,
    )


def merge_vertex_positions(vertices: np.ndarray, *, tolerance: float | None = None) -> np.ndarray:
    """Group vertices that lie within ``tolerance`` of each other (transitively).

    Args:
        vertices: [m], shape (N, 3).
        tolerance: [m]; default 1e-8 x the bounding-box diagonal.

    Returns:
        shape (N,), int64: a group id per vertex, 0..G-1.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, dtype=np.float64)
    n = vertices.shape[0]
    if tolerance is None:
        diag = float(np.linalg.norm(np.ptp(vertices, axis=0))) if n else 0.0
        tolerance = MERGE_TOLERANCE_FRACTION * max(diag, 1e-300)
    pairs = cKDTree(vertices).query_pairs(r=tolerance, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return labels.astype(np.int64)


def expand_mesh(mesh: MeshData, margin: float) -> MeshData:
    """Offset every vertex by ``margin`` along its area-weighted normal.

    Normals are computed on vertices merged by position, so vertices split at hard
    edges or material seams move together and a closed mesh stays closed.

    Args:
        mesh: the visual mesh.
        margin: [m] offset (negative shrinks).

    Returns:
        a new :class:`MeshData` with the same faces and materials.
    """
    group = merge_vertex_positions(mesh.vertices)
    normals = _area_weighted_normals(int(group.max()) + 1, group[mesh.faces], mesh.face_cross)
    vertices = mesh.vertices + float(margin) * normals[group]
    return MeshData(
        vertices=_readonly(vertices),
        faces=mesh.faces,
        face_material=mesh.face_material,
        material_names=list(mesh.material_names),
        material_colors=mesh.material_colors,
        dropped_faces=mesh.dropped_faces,
        source=f"{mesh.source} (expanded by {margin:g} m)",
    )


def check_closed(mesh: MeshData, *, tolerance: float | None = None) -> None:
    """Check that a collision mesh is closed and consistently oriented.

    Vertices are merged by position first (``tolerance``, see
    :func:`merge_vertex_positions`). Every edge must then be shared by exactly two
    faces that traverse it in opposite directions.

    Raises:
        MeshError: the mesh is not closed (with the number of boundary edges and of
            non-manifold edges), not consistently oriented, or inside out.
    """
    group = merge_vertex_positions(mesh.vertices, tolerance=tolerance)
    f = group[mesh.faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    boundary = int(np.count_nonzero(counts == 1))
    nonmanifold = int(np.count_nonzero(counts > 2))
    if boundary or nonmanifold:
        raise MeshError(
            f"{mesh.source}: the collision mesh is not closed (a BSP tree or signed-distance "
            f"grid needs a closed surface): {boundary} boundary edges, "
            f"{nonmanifold} non-manifold edges"
        )
    # Each undirected edge is used twice; consistent orientation means one use is (a<b)
    # and the other (a>b).
    forward = (directed[:, 0] < directed[:, 1]).astype(np.int64)
    per_edge = np.bincount(inverse.reshape(-1), weights=forward, minlength=len(counts))
    flipped = int(np.count_nonzero(per_edge != 1))
    if flipped:
        raise MeshError(
            f"{mesh.source}: the collision mesh is not consistently oriented: {flipped} edges "
            f"are traversed in the same direction by both of their faces"
        )
    tri = mesh.vertices[mesh.faces]
    volume = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0
    if volume <= 0:
        raise MeshError(
            f"{mesh.source}: the collision mesh is inside out (enclosed volume {volume:.3g} m^3 "
            f"<= 0): its faces must be counter-clockwise seen from outside"
        )
