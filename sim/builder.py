"""The only producer of a Model: scene spec + base -> Model and the rest State."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim.bases import Base, build_base
from sim.control import quat_to_matrix
from sim.followers import FollowerBinding, bind_followers, check_follower_budget
from sim.kernels.forces import measure_bend_rest_all
from sim.model import Model, partition_strands
from sim.sagfree import MAX_HELD, MAX_STRAIN, fit_sag_free
from sim.scene import SceneError, SceneSpec
from sim.state import State

__all__ = ["build", "build_followers", "build_model", "rest_state", "root_frames"]

LIFT_PASSES = 4  # a groom's vertices pushed out by its collider: at most this many passes


def root_frames(root_dir: np.ndarray) -> np.ndarray:
    """(S, 3, 3) orthonormal frames, rows (d, u1, u2), u1 perpendicular to d."""
    d = root_dir / np.linalg.norm(root_dir, axis=1, keepdims=True)
    helper = np.zeros_like(d)
    idx = np.argmin(np.abs(d), axis=1)
    helper[np.arange(len(d)), idx] = 1.0
    u1 = np.cross(d, helper)
    u1 /= np.linalg.norm(u1, axis=1, keepdims=True)
    u2 = np.cross(d, u1)
    return np.stack([d, u1, u2], axis=1)


def _rest_curves(
    frames: np.ndarray, lengths: np.ndarray, segments: int, curvature: np.ndarray, torsion: float
) -> np.ndarray:
    """(S, segments+1, 3) rest shapes from the root (origin) along constant curvature and
    torsion (a helix; straight where curvature is 0), sampled at equal arc length."""
    S = len(frames)
    ds = lengths / segments
    T, B = frames[:, 0].copy(), frames[:, 2].copy()
    out = np.zeros((S, segments + 1, 3))
    # The Darboux vector w = tau T + kappa B is constant in the moving frame, so the
    # frame turns rigidly by |w| ds per segment about w (exact for a helix).
    w = torsion * T + curvature[:, None] * B
    wn = np.linalg.norm(w, axis=1)
    axis = np.where(wn[:, None] > 0, w / np.maximum(wn, 1e-300)[:, None], 0.0)
    angle = wn * ds

    def rotate(v: np.ndarray, ang: np.ndarray) -> np.ndarray:
        c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
        return (
            v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=1, keepdims=True) * (1 - c)
        )

    for j in range(segments):
        # segment j points along the curve's tangent at its mid arc length
        Tm = rotate(T, angle / 2)
        out[:, j + 1] = out[:, j] + Tm * ds[:, None]
        T = rotate(T, angle)
    return out


def _check_fits(
    dtype: np.dtype, values: np.ndarray, key: str, what: str, *, nonzero: bool = False
) -> None:
    """Refuse a scene whose model values overflow the model dtype (or, with `nonzero`,
    vanish in it): an infinite rest position would be reset to itself by the guard forever,
    and a mass that rounds to 0 or infinity makes a vertex kinematic or non-finite."""
    with np.errstate(over="ignore", under="ignore"):
        cast = values.astype(dtype)
    bad = ~np.isfinite(cast)
    if nonzero:
        bad |= cast == 0
    if np.any(bad):
        worst = float(np.max(np.abs(values[bad])))
        info = np.finfo(dtype)
        raise SceneError(
            f"{key}: gives {what} of {worst:.3g}, outside the range of {dtype.name} "
            f"({info.tiny:.1e} to {info.max:.1e})"
        )


def _clear_of_surface(
    base: Base, strand_offsets: np.ndarray, points: np.ndarray, dtype: np.dtype
) -> np.ndarray:
    """A groom's vertices (but the roots) where its collider would push them in the first
    step (grooms are authored on the scalp and a little into it), so that the rest shape
    is one the collider leaves alone: the collider's own push, repeated while it moves
    something (a push out of a crease can end in another part). Says how many and how far."""
    collider = base.collider
    if collider is None:
        return points
    inv_mass = np.ones(len(points), dtype=dtype)
    inv_mass[strand_offsets[:-1]] = 0.0
    one = np.array([0, len(points)], dtype=np.int64)
    depth, count = np.zeros(1), np.zeros(1, dtype=np.int64)
    moved = points.astype(dtype)
    for _ in range(LIFT_PASSES):
        collider.collide(moved, inv_mass, one, np.eye(3), np.zeros(3), depth, count)
        if count[0] == 0:
            break
    shift = moved.astype(np.float64) - points.astype(dtype).astype(np.float64)
    size = np.linalg.norm(shift, axis=1)
    if size.max() == 0.0:
        return points
    warning = (
        f"hair.file: {int((size > 0).sum())} groom vertices inside the collision surface "
        f"pushed out with the collider's margin, by up to {size.max() * 1e3:.3g} mm "
        f"(median {np.median(size[size > 0]) * 1e3:.3g} mm)"
    )
    _warn_once(base, warning)
    return points + shift


def _warn_once(base: Base, warning: str) -> None:
    """A warning of the build, once: a hair edit rebuilds the model from the same base."""
    if warning not in base.warnings:
        base.warnings.append(warning)


def build_model(spec: SceneSpec, base: Base) -> Model:
    """Model arrays from the scene and the base's roots and per-root properties."""
    hair = spec.hair
    sim = spec.simulation
    dtype = np.dtype(sim.dtype)
    props = base.properties
    S = len(base.root_local)
    if S == 0:
        raise SceneError("base: no strands (the hair region is empty)")
    clamped = hair.root == "clamped"
    if base.strands is not None:
        points, strand_offsets = base.strands
        strand_offsets = np.asarray(strand_offsets, dtype=np.int64)
        rest = _clear_of_surface(base, strand_offsets, np.asarray(points, dtype=np.float64),
                                 np.dtype(sim.dtype))  # fmt: skip
        frames = root_frames(base.root_dir)
    else:
        frames = root_frames(base.root_dir)
        n = hair.segments
        curves = _rest_curves(frames, props["length"], n, props["curvature"], hair.torsion)
        rest = (curves + base.root_local[:, None, :]).reshape(-1, 3)
        strand_offsets = np.arange(S + 1, dtype=np.int64) * (n + 1)
    V = int(strand_offsets[-1])
    counts = np.diff(strand_offsets)
    if np.any(counts < 2):
        raise SceneError("hair.segments: every strand needs at least one segment")
    strand_of_vertex = np.repeat(np.arange(S), counts)
    is_root = np.zeros(V, dtype=bool)
    is_root[strand_offsets[:-1]] = True
    is_last = np.zeros(V, dtype=bool)
    is_last[strand_offsets[1:] - 1] = True

    seg = np.zeros(V)
    seg[:-1] = np.linalg.norm(rest[1:] - rest[:-1], axis=1)
    seg[is_last] = 0.0
    prev_seg = np.zeros(V)
    prev_seg[1:] = seg[:-1]
    prev_seg[is_root] = 0.0
    l_vor = 0.5 * (seg + prev_seg)

    mu = props["mass_per_length"][strand_of_vertex]
    ei = props["bend_stiffness"][strand_of_vertex]
    ea = props["stretch_stiffness"][strand_of_vertex]
    mass = mu * l_vor
    if np.any(mass[~is_root] <= 0):
        bad = int(strand_of_vertex[np.argmax((mass <= 0) & ~is_root)])
        raise SceneError(f"hair: strand {bad} has a vertex with zero mass (zero-length segments)")
    inv_mass = np.where(is_root, 0.0, 1.0 / np.where(mass > 0, mass, 1.0))
    with np.errstate(divide="ignore"):
        stretch_k = np.where(seg > 0, ea / np.where(seg > 0, seg, 1.0), 0.0)
        # interior: EI / l_vor; clamped root: half cell -> 2 EI / L_0; tip: none
        bend_k = np.where((l_vor > 0) & ~is_last, ei / np.where(l_vor > 0, l_vor, 1.0), 0.0)
    if not clamped:
        bend_k[is_root] = 0.0
    bend_k[is_last] = 0.0

    tangent = np.zeros((V, 3))
    length = np.zeros(V)
    bend_rest = np.zeros((V, 3))
    held = np.zeros((V, 3))
    rest_length = seg
    if hair.rest == "sag_free":
        collider = base.collider
        fit = fit_sag_free(
            rest, strand_offsets, mass, bend_k, stretch_k, clamped,
            np.asarray(sim.gravity, dtype=np.float64),
            collider.surface if collider is not None else None, spec.base.margin,
            previous=base.rest_fit,
        )  # fmt: skip
        held, rest_length = fit.delta, fit.rest_length
        base.rest_fit = fit
        if not fit.held.all():
            worst = int(np.argmax(fit.residual))
            _warn_once(
                base,
                f"hair.rest: {int((~fit.held).sum())} of {len(fit.held)} strands cannot be "
                f"held within a bounded rest (bends up to {MAX_HELD:g}, lengths within "
                f"{MAX_STRAIN:.1%}): they sag as far as that leaves them (strand {worst} "
                f"worst, {fit.residual[worst]:.3g} of a vertex's weight unbalanced)",
            )
    curved = base.strands is not None or bool(np.any(props["curvature"] != 0))
    if curved:
        measure_bend_rest_all(
            rest, strand_offsets, frames, clamped, held, tangent, length, bend_rest
        )  # fmt: skip
    _check_fits(dtype, rest, "hair.length or base", "rest positions [m]")
    _check_fits(dtype, mass[~is_root], "hair.mass_per_length", "vertex masses [kg]", nonzero=True)
    _check_fits(dtype, inv_mass[~is_root], "hair.mass_per_length", "1/mass [1/kg]", nonzero=True)
    _check_fits(dtype, stretch_k, "hair.stretch_stiffness", "stretch stiffnesses [N/m]")
    _check_fits(dtype, bend_k, "hair.bend_stiffness", "bend stiffnesses [N m]")
    _check_fits(dtype, props["damping"][strand_of_vertex] * mass, "hair.damping", "dampings")
    _check_fits(dtype, props["drag"][strand_of_vertex] * l_vor, "hair.drag", "drags")
    parts = partition_strands(strand_offsets, sim.partitions)
    return Model(
        dtype=dtype,
        strand_offsets=strand_offsets,
        partition_strand_offsets=parts,
        partition_vertex_offsets=strand_offsets[parts].astype(np.int64),
        vertex_mass=mass.astype(dtype),
        vertex_inv_mass=inv_mass.astype(dtype),
        segment_rest_length=rest_length.astype(dtype),
        segment_stretch_k=stretch_k.astype(dtype),
        vertex_bend_k=bend_k.astype(dtype),
        vertex_bend_rest=bend_rest.astype(dtype),
        vertex_damping=(props["damping"][strand_of_vertex] * mass).astype(dtype),
        vertex_drag=(props["drag"][strand_of_vertex] * l_vor).astype(dtype),
        vertex_rest_local=rest,
        strand_root_local=rest[strand_offsets[:-1]].copy(),
        strand_frame_local=frames,
        strand_color=np.clip(props["color"], 0, 1).astype(np.float32),
        strand_length=np.add.reduceat(seg, strand_offsets[:-1]),
        has_rest_curvature=curved,
        clamped=clamped,
    )


def build_followers(spec: SceneSpec, base: Base, model: Model) -> FollowerBinding | None:
    """The follower binding of ``[hair] followers`` around the model's guide roots, on
    the base's surface (sim/followers.py); None without followers. An explicit base
    without a groom has no surface to grow them on, and a count over the vertex budget
    is refused with the numbers."""
    hair = spec.hair
    if hair.followers == 0:
        return None
    if spec.base.kind == "explicit" and base.strands is None:
        raise SceneError(
            f"hair.followers: {hair.followers} asked for on an explicit base without a groom: "
            "it lists its roots and has no surface to grow followers on (use an ellipsoid or "
            "mesh base, or a groom in hair.file)"
        )
    check_follower_budget(hair.followers, model.strand_offsets)
    return bind_followers(
        per_guide=hair.followers, clump=hair.follower_clump, noise=hair.follower_noise,
        seed=spec.base.seed, strand_offsets=model.strand_offsets,
        partition_strand_offsets=model.partition_strand_offsets,
        root_local=model.strand_root_local.astype(np.float64),
        root_frame=model.strand_frame_local, strand_length=model.strand_length,
        snap=_surface_snap(spec, base), dtype=model.dtype,
    )  # fmt: skip


def _surface_snap(spec: SceneSpec, base: Base) -> Callable[[np.ndarray], np.ndarray] | None:
    """Base-frame points -> points on the base's surface: radially onto the ellipsoid, to
    the closest point of a mesh; None for an explicit base (a groom's tangent planes)."""
    if spec.base.kind == "ellipsoid":
        semi = np.asarray(spec.base.semi_axes, dtype=np.float64)

        def onto_ellipsoid(points: np.ndarray) -> np.ndarray:
            return points / np.sqrt(np.sum((points / semi) ** 2, axis=1, keepdims=True))

        return onto_ellipsoid
    if spec.base.kind == "mesh" and base.surface_vertices is not None:
        from sim.bases.mesh import bind_roots, mesh_from_arrays

        mesh = mesh_from_arrays(base.surface_vertices, base.surface_faces)
        return lambda points: bind_roots(mesh, points).position
    return None


def rest_state(model: Model, base_pos: np.ndarray, base_quat: np.ndarray) -> State:
    """Every strand at its rest shape under the given base pose, at rest."""
    R = quat_to_matrix(base_quat)
    pos = (model.vertex_rest_local @ R.T + base_pos).astype(model.dtype)
    return State(
        vertex_pos=pos,
        vertex_vel=np.zeros_like(pos),
        base_pos=np.asarray(base_pos, dtype=np.float64).copy(),
        base_quat=np.asarray(base_quat, dtype=np.float64).copy(),
    )


def build(spec: SceneSpec) -> tuple[Model, State, Base]:
    """Model, the rest State at the initial base pose, and the Base."""
    base = build_base(spec.base, spec.hair)
    model = build_model(spec, base)
    start = model.vertex_rest_local + base.initial_pos
    _check_fits(model.dtype, start, "base.center", "initial positions [m]")
    return model, rest_state(model, base.initial_pos, np.array([1.0, 0, 0, 0])), base
