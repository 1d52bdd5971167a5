"""NumPy twins of sim/kernels/collide_ellipsoid.py (slow, high accuracy, float64).

The closest point is found by plain bisection on the Lagrange multiplier run
to the last bit (not Newton), so it shares no iteration logic with the kernel.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "closest_point_ref",
    "collide_ellipsoid_ref",
    "implicit_ref",
    "project_radial_ref",
    "radial_point_ref",
]


def implicit_ref(points: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """sum_i (x_i / a_i)^2 per point, shape (N,)."""
    return np.sum((np.asarray(points, dtype=np.float64) / axes) ** 2, axis=-1)


def closest_point_ref(points: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Closest surface point of the ellipsoid ``axes`` to each INTERIOR point.

    x_i = a_i^2 y_i / (a_i^2 + t), t in (-a_min^2, 0] the root of
    sum (a_i y_i / (a_i^2 + t))^2 = 1, bisected in u = t + a_min^2 until the
    bracket is two adjacent doubles. Degenerate points (no component along
    the smallest axis and no root) get the direct formula; the remainder goes
    on the + side of the last smallest axis, as the kernel does.

    Args:
        points: [m], shape (N, 3), local frame, inside or on the surface.
        axes: [m], shape (3,).

    Returns:
        [m], shape (N, 3).
    """
    y = np.asarray(points, dtype=np.float64)
    axes = np.asarray(axes, dtype=np.float64)
    sign = np.where(y >= 0.0, 1.0, -1.0)
    z = np.abs(y)
    amin = axes.min()
    tied = axes - amin <= 1e-12 * amin
    d = np.where(tied, 0.0, axes**2 - amin**2)  # (3,)
    pole = np.sum(np.where(tied, z**2, 0.0), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        free = np.where(tied, 0.0, axes**2 * z / np.where(tied, 1.0, d))
    f_lim = np.sum((free / axes) ** 2, axis=1) - 1.0
    degenerate = (pole == 0.0) & (f_lim <= 0.0)

    def f(u: np.ndarray, zz: np.ndarray) -> np.ndarray:
        return np.sum((axes * zz / (d + u[:, None])) ** 2, axis=1) - 1.0

    out = np.empty_like(y)
    regular = ~degenerate
    if np.any(regular):
        zz = z[regular]
        lo = np.zeros(zz.shape[0])
        hi = np.full(zz.shape[0], amin**2)
        for _ in range(2000):
            mid = 0.5 * (lo + hi)
            active = (mid > lo) & (mid < hi)
            if not np.any(active):
                break
            with np.errstate(divide="ignore", invalid="ignore"):
                positive = f(mid, zz) > 0.0
            lo = np.where(active & positive, mid, lo)
            hi = np.where(active & ~positive, mid, hi)
        u = 0.5 * (lo + hi)
        out[regular] = axes**2 * zz / (d + u[:, None])
    if np.any(degenerate):
        x = free[degenerate].copy()
        rest = np.sqrt(np.maximum(1.0 - np.sum((x / axes) ** 2, axis=1), 0.0))
        last_tied = int(np.flatnonzero(tied)[-1])
        x[:, last_tied] = axes[last_tied] * rest
        out[degenerate] = x
    return sign * out


def radial_point_ref(points: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Surface point on the centre-to-point ray, shape (N, 3); the centre goes
    to the + end of the smallest semi-axis."""
    y = np.asarray(points, dtype=np.float64)
    g = implicit_ref(y, axes)
    out = np.empty_like(y)
    nz = g > 0.0
    out[nz] = y[nz] / np.sqrt(g[nz])[:, None]
    k = int(np.argmin(axes))
    centre = np.zeros(3)
    centre[k] = axes[k]
    out[~nz] = centre
    return out


def _collide_ref(
    vertex_pos: np.ndarray,
    vertex_inv_mass: np.ndarray,
    base_rot: np.ndarray,
    base_pos: np.ndarray,
    semi_axes: np.ndarray,
    margin: float,
    closest: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    axes = np.asarray(semi_axes, dtype=np.float64) + margin
    pos = np.asarray(vertex_pos, dtype=np.float64)
    local = (pos - base_pos) @ base_rot  # rows: R^T (x - p)
    inside = (vertex_inv_mass > 0.0) & (implicit_ref(local, axes) < 1.0)
    target = local.copy()
    if np.any(inside):
        fn = closest_point_ref if closest else radial_point_ref
        target[inside] = fn(local[inside], axes)
    moved = np.linalg.norm(target - local, axis=1)
    out = pos.copy()
    out[inside] = target[inside] @ base_rot.T + base_pos
    return out, inside, moved


def collide_ellipsoid_ref(
    vertex_pos: np.ndarray,
    vertex_inv_mass: np.ndarray,
    base_rot: np.ndarray,
    base_pos: np.ndarray,
    semi_axes: np.ndarray,
    margin: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Twin of collide_ellipsoid: (new positions float64 (V,3), moved mask (V,),
    displacement [m] (V,))."""
    return _collide_ref(vertex_pos, vertex_inv_mass, base_rot, base_pos, semi_axes, margin, True)


def project_radial_ref(
    vertex_pos: np.ndarray,
    vertex_inv_mass: np.ndarray,
    base_rot: np.ndarray,
    base_pos: np.ndarray,
    semi_axes: np.ndarray,
    margin: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Twin of project_radial, same outputs as :func:`collide_ellipsoid_ref`."""
    return _collide_ref(vertex_pos, vertex_inv_mass, base_rot, base_pos, semi_axes, margin, False)
