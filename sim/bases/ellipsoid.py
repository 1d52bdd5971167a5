"""Ellipsoid head base: root sampling and per-root properties from pole values.

Local frame at the head centre (DESIGN.md §1). Polar coordinates (phi, theta)
map to the unit-sphere point (cos theta sin phi, sin theta sin phi, cos phi),
scaled by the semi-axes (a, b, c):

- phi = 0 is the top (+z), phi = pi the bottom (-z);
- theta = 0 is the right (+x), theta = pi/2 the front (+y), theta = pi the
  left (-x), theta = 3 pi/2 the back (-y).

Roots are spread over a (phi, theta) box by the seed's scheme: a uniform grid
of cells, a number of roots per cell proportional to (cell area on the
ellipsoid) x rho(cell centre), and uniformly random points (by surface area)
inside each cell.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sim.bases.expr import compile_expression

__all__ = [
    "POLE_NAMES",
    "EllipsoidRoots",
    "ellipsoid_area_element",
    "ellipsoid_normal",
    "ellipsoid_point",
    "interpolate_pole_values",
    "sample_ellipsoid_roots",
]

POLE_NAMES: tuple[str, ...] = ("top", "bottom", "right", "left", "front", "back")
"""Pole names of :func:`interpolate_pole_values`: +z, -z, +x, -x, +y, -y."""

_TWO_PI = 2.0 * math.pi
_GAUSS_ORDER = 4  # Gauss-Legendre points per cell and direction for cell areas
_ROOTS_PER_CELL = 4  # at least strand_count / 4 cells


@dataclass(frozen=True)
class EllipsoidRoots:
    """Roots sampled on an ellipsoid, in the ellipsoid's local frame.

    Attributes:
        position: [m], shape (strand_count, 3); on the surface.
        normal: unit outward surface normal (normalised gradient of the
            implicit function, not the radial direction), shape (strand_count, 3).
        phi: [rad] polar angle from +z, shape (strand_count,).
        theta: [rad] azimuth from +x towards +y, shape (strand_count,); inside the
            requested theta range as given (not wrapped to [0, 2 pi)).
    """

    position: np.ndarray
    normal: np.ndarray
    phi: np.ndarray
    theta: np.ndarray

    @property
    def strand_count(self) -> int:
        """Number of roots."""
        return int(self.phi.shape[0])


def _check_semi_axes(semi_axes: Sequence[float] | np.ndarray) -> np.ndarray:
    axes = np.asarray(semi_axes, dtype=np.float64)
    if axes.shape != (3,) or not np.all(np.isfinite(axes)) or np.any(axes <= 0.0):
        raise ValueError(f"semi_axes must be three positive finite lengths [m], got {semi_axes!r}")
    return axes


def ellipsoid_point(
    phi: np.ndarray, theta: np.ndarray, semi_axes: Sequence[float] | np.ndarray
) -> np.ndarray:
    """Surface point for polar coordinates.

    Args:
        phi, theta: [rad], broadcastable arrays.
        semi_axes: (a, b, c) [m].

    Returns:
        [m], shape (*broadcast_shape, 3), local frame.
    """
    a, b, c = _check_semi_axes(semi_axes)
    phi = np.asarray(phi, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    sin_phi = np.sin(phi)
    return np.stack(
        np.broadcast_arrays(
            a * np.cos(theta) * sin_phi, b * np.sin(theta) * sin_phi, c * np.cos(phi)
        ),
        axis=-1,
    )


def ellipsoid_normal(points: np.ndarray, semi_axes: Sequence[float] | np.ndarray) -> np.ndarray:
    """Unit outward normal: the normalised gradient (x/a^2, y/b^2, z/c^2).

    Args:
        points: [m], shape (..., 3), local frame, on (or near) the surface.
        semi_axes: (a, b, c) [m].

    Returns:
        shape (..., 3), unit vectors.
    """
    axes = _check_semi_axes(semi_axes)
    grad = np.asarray(points, dtype=np.float64) / axes**2
    return grad / np.linalg.norm(grad, axis=-1, keepdims=True)


def ellipsoid_area_element(
    phi: np.ndarray, theta: np.ndarray, semi_axes: Sequence[float] | np.ndarray
) -> np.ndarray:
    """Surface area per unit (phi, theta) area, |dP/dphi x dP/dtheta|.

    For P = (a cos(theta) sin(phi), b sin(theta) sin(phi), c cos(phi)) this is
    sin(phi) sqrt((b c cos(theta) sin(phi))^2 + (a c sin(theta) sin(phi))^2 + (a b cos(phi))^2).

    Returns:
        [m^2 / rad^2], broadcast shape of ``phi`` and ``theta``.
    """
    a, b, c = _check_semi_axes(semi_axes)
    sin_phi = np.sin(phi)
    return sin_phi * _area_factor(np.asarray(phi), np.asarray(theta), a, b, c)


def _area_factor(phi: np.ndarray, theta: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    # The area element divided by sin(phi); bounded by max(ab, bc, ca).
    sin_phi = np.sin(phi)
    return np.sqrt(
        (b * c * np.cos(theta) * sin_phi) ** 2
        + (a * c * np.sin(theta) * sin_phi) ** 2
        + (a * b * np.cos(phi)) ** 2
    )


def _check_range(
    name: str, value: tuple[float, float], low: float, high: float
) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high) in radians, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} range must be finite, got {value!r}")
    if not lo < hi:
        raise ValueError(f"{name} range {value!r} has zero area: need low < high")
    if lo < low or hi > high:
        raise ValueError(f"{name} range {value!r} must lie within [{low}, {high}]")
    return lo, hi


def _cell_areas(
    phi_edges: np.ndarray, theta_edges: np.ndarray, a: float, b: float, c: float
) -> np.ndarray:
    """Surface area of each (phi, theta) grid cell [m^2], shape (n_phi, n_theta)."""
    nodes, weights = np.polynomial.legendre.leggauss(_GAUSS_ORDER)
    half_phi = 0.5 * np.diff(phi_edges)
    half_theta = 0.5 * np.diff(theta_edges)
    mid_phi = 0.5 * (phi_edges[:-1] + phi_edges[1:])
    mid_theta = 0.5 * (theta_edges[:-1] + theta_edges[1:])
    phi_q = mid_phi[:, None] + half_phi[:, None] * nodes[None, :]  # (n_phi, q)
    theta_q = mid_theta[:, None] + half_theta[:, None] * nodes[None, :]  # (n_theta, q)
    element = np.sin(phi_q)[:, :, None, None] * _area_factor(
        phi_q[:, :, None, None], theta_q[None, None, :, :], a, b, c
    )  # (n_phi, q, n_theta, q)
    integral = np.einsum("i,k,pitk->pt", weights, weights, element)
    return integral * half_phi[:, None] * half_theta[None, :]


def _grid_shape(
    phi_range: tuple[float, float], theta_range: tuple[float, float], axes: np.ndarray, cells: int
) -> tuple[int, int]:
    """Cell counts (n_phi, n_theta) with about square cells and at least ``cells`` cells."""
    a, b, c = axes
    (p0, p1), (t0, t1) = phi_range, theta_range
    # Mean meridian length over the box, and the area; the mean parallel width
    # is area / meridian length, so cells are square on average.
    nodes, weights = np.polynomial.legendre.leggauss(32)
    phi_q = 0.5 * (p0 + p1) + 0.5 * (p1 - p0) * nodes
    theta_q = 0.5 * (t0 + t1) + 0.5 * (t1 - t0) * nodes
    ph, th = phi_q[:, None], theta_q[None, :]
    meridian_speed = np.sqrt(
        (a * np.cos(th) * np.cos(ph)) ** 2
        + (b * np.sin(th) * np.cos(ph)) ** 2
        + (c * np.sin(ph)) ** 2
    )
    area_density = np.sin(ph) * _area_factor(ph, th, a, b, c)
    w2 = weights[:, None] * weights[None, :] * 0.25
    length_phi = float(np.sum(w2 * meridian_speed) * (p1 - p0))  # mean over theta
    area = float(np.sum(w2 * area_density) * (p1 - p0) * (t1 - t0))
    if not (area > 0.0 and length_phi > 0.0):
        raise ValueError(f"the region phi={phi_range}, theta={theta_range} has zero surface area")
    width_theta = area / length_phi
    n_phi = max(1, round(math.sqrt(cells * length_phi / width_theta)))
    n_theta = max(1, math.ceil(cells / n_phi))
    return n_phi, n_theta


def _largest_remainder(weights: np.ndarray, total: int) -> np.ndarray:
    """Integer counts proportional to ``weights`` summing exactly to ``total``."""
    quota = weights * (total / weights.sum())
    counts = np.floor(quota).astype(np.int64)
    short = total - int(counts.sum())
    if short > 0:
        # Stable order: among equal remainders the lower cell index wins.
        order = np.argsort(-(quota - counts), kind="stable")
        counts[order[:short]] += 1
    return counts


def sample_ellipsoid_roots(
    *,
    semi_axes: Sequence[float] | np.ndarray,
    phi: tuple[float, float],
    theta: tuple[float, float],
    strand_count: int,
    seed: int,
    density: str | None = None,
) -> EllipsoidRoots:
    """Sample hair roots on an ellipsoid over a (phi, theta) box.

    Args:
        semi_axes: (a, b, c) [m] along local x (right), y (front), z (top).
        phi: (low, high) [rad], 0 <= low < high <= pi.
        theta: (low, high) [rad], low < high, high - low <= 2 pi; may extend past
            2 pi (e.g. (pi - 0.3, 2 pi + 0.3) wraps round the back).
        strand_count: number of roots (exact).
        seed: seed of the NumPy generator; the same seed gives the same roots.
        density: number density rho(phi, theta) as an expression (see
            :mod:`sim.bases.expr`), e.g. ``"1 + 0.5*cos(phi)"``; None is uniform.
            It is evaluated with theta wrapped to [0, 2 pi), so it is a function
            on the surface. Relative only: roots per unit area ~ rho.

    Returns:
        :class:`EllipsoidRoots`, grouped by grid cell.

    Raises:
        ValueError: bad arguments, a box of zero area, a density that is negative
            or not finite somewhere (the message names the expression and the
            point), or a density that is zero over the whole box.
        sim.bases.expr.ExpressionError: a malformed or disallowed expression.
    """
    axes = _check_semi_axes(semi_axes)
    a, b, c = (float(v) for v in axes)
    phi_range = _check_range("phi", phi, 0.0, math.pi)
    theta_range = _check_range("theta", theta, -math.inf, math.inf)
    if theta_range[1] - theta_range[0] > _TWO_PI * (1.0 + 1e-12):
        raise ValueError(f"theta range {theta!r} spans more than 2 pi")
    if isinstance(strand_count, bool) or not isinstance(strand_count, int | np.integer):
        raise ValueError(f"strand_count must be an int >= 0, got {strand_count!r}")
    strand_count = int(strand_count)
    if strand_count < 0:
        raise ValueError(f"strand_count must be >= 0, got {strand_count}")
    rho = compile_expression(density, ("phi", "theta")) if density is not None else None

    cells = max(1, math.ceil(strand_count / _ROOTS_PER_CELL))
    n_phi, n_theta = _grid_shape(phi_range, theta_range, axes, cells)
    phi_edges = np.linspace(phi_range[0], phi_range[1], n_phi + 1)
    theta_edges = np.linspace(theta_range[0], theta_range[1], n_theta + 1)
    area = _cell_areas(phi_edges, theta_edges, a, b, c).ravel()

    phi_mid = 0.5 * (phi_edges[:-1] + phi_edges[1:])
    theta_mid = 0.5 * (theta_edges[:-1] + theta_edges[1:])
    phi_centre = np.repeat(phi_mid, n_theta)
    theta_centre = np.tile(theta_mid, n_phi)
    if rho is None:
        rho_centre = np.ones_like(area)
    else:
        rho_centre = rho(phi_centre, np.mod(theta_centre, _TWO_PI))
        bad = ~np.isfinite(rho_centre) | (rho_centre < 0.0)
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"density {density!r} is {float(rho_centre[k])!r} at phi={phi_centre[k]:.6g}, "
                f"theta={np.mod(theta_centre[k], _TWO_PI):.6g}; it must be finite and >= 0"
            )
    weight = area * rho_centre
    if strand_count > 0 and not weight.sum() > 0.0:
        raise ValueError(
            f"density {density!r} is zero over the whole region phi={phi!r}, theta={theta!r}"
        )

    if strand_count == 0:
        empty = np.zeros((0, 3))
        return EllipsoidRoots(
            position=empty, normal=empty.copy(), phi=np.zeros(0), theta=np.zeros(0)
        )

    counts = _largest_remainder(weight, strand_count)
    cell = np.repeat(np.arange(counts.size), counts)
    cell_phi, cell_theta = np.divmod(cell, n_theta)
    # Area-uniform points in each cell: cos(phi) uniform makes the proposal
    # uniform on a sphere; the ellipsoid's extra factor (bounded by the largest
    # product of two semi-axes) is handled by rejection.
    cos_hi = np.cos(phi_edges[cell_phi])  # cos is decreasing: cell top
    cos_lo = np.cos(phi_edges[cell_phi + 1])
    t_lo = theta_edges[cell_theta]
    t_hi = theta_edges[cell_theta + 1]
    bound = max(a * b, b * c, c * a)
    rng = np.random.default_rng(seed)
    out_phi = np.empty(strand_count)
    out_theta = np.empty(strand_count)
    pending = np.arange(strand_count)
    while pending.size:
        u = rng.random(pending.size)
        v = rng.random(pending.size)
        w = rng.random(pending.size)
        cos_phi = cos_lo[pending] + u * (cos_hi[pending] - cos_lo[pending])
        p = np.arccos(np.clip(cos_phi, -1.0, 1.0))
        t = t_lo[pending] + v * (t_hi[pending] - t_lo[pending])
        # Keep the box half-open and exact at its edges against rounding.
        p = np.clip(p, phi_edges[cell_phi[pending]], phi_edges[cell_phi[pending] + 1])
        accept = w * bound <= _area_factor(p, t, a, b, c)
        done = pending[accept]
        out_phi[done] = p[accept]
        out_theta[done] = t[accept]
        pending = pending[~accept]

    position = ellipsoid_point(out_phi, out_theta, axes)
    normal = ellipsoid_normal(position, axes)
    for arr in (position, normal, out_phi, out_theta):
        arr.flags.writeable = False
    return EllipsoidRoots(position=position, normal=normal, phi=out_phi, theta=out_theta)


def interpolate_pole_values(
    normal_or_dir: np.ndarray, values: Mapping[str, float | Sequence[float]]
) -> np.ndarray:
    """Blend values given at the six poles by the direction of each root.

    The weights of a unit direction (x, y, z) are (max(z,0)^2, max(-z,0)^2,
    max(x,0)^2, max(-x,0)^2, max(y,0)^2, max(-y,0)^2) for top, bottom, right,
    left, front, back; they sum to 1, so the result is exact at each pole and
    smooth in between. Used for per-root length, colour, stiffness, mass, curl.

    Args:
        normal_or_dir: directions, shape (S, 3); normalised here (need not be unit).
        values: all six of ``POLE_NAMES`` -> a scalar, or a sequence of k numbers
            (e.g. an RGB colour); all six the same shape.

    Returns:
        shape (S,) for scalar values, (S, k) for sequences; float64.

    Raises:
        ValueError: a missing or unknown pole name, mixed value shapes, non-finite
            values, a wrong direction shape, or a zero direction.
    """
    missing = [name for name in POLE_NAMES if name not in values]
    if missing:
        raise ValueError(f"pole value(s) missing: {', '.join(missing)} (need all of {POLE_NAMES})")
    unknown = [name for name in values if name not in POLE_NAMES]
    if unknown:
        raise ValueError(f"unknown pole name(s): {', '.join(map(str, unknown))} (use {POLE_NAMES})")
    table = [np.asarray(values[name], dtype=np.float64) for name in POLE_NAMES]
    shape = table[0].shape
    for name, arr in zip(POLE_NAMES, table, strict=True):
        if arr.shape != shape or arr.ndim > 1:
            raise ValueError(
                f"pole value {name!r} has shape {arr.shape}; all six must be scalars or "
                f"sequences of the same length (first is {shape})"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"pole value {name!r} is not finite: {values[name]!r}")
    direction = np.asarray(normal_or_dir, dtype=np.float64)
    if direction.ndim != 2 or direction.shape[1] != 3:
        raise ValueError(f"normal_or_dir must have shape (S, 3), got {direction.shape}")
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    if np.any(~(norm > 0.0)) or not np.all(np.isfinite(norm)):
        k = int(np.flatnonzero(~(norm[:, 0] > 0.0) | ~np.isfinite(norm[:, 0]))[0])
        raise ValueError(f"direction {k} is zero or not finite: {direction[k]!r}")
    x, y, z = (direction / norm).T
    weights = np.stack(
        [
            np.maximum(z, 0.0) ** 2,
            np.maximum(-z, 0.0) ** 2,
            np.maximum(x, 0.0) ** 2,
            np.maximum(-x, 0.0) ** 2,
            np.maximum(y, 0.0) ** 2,
            np.maximum(-y, 0.0) ** 2,
        ],
        axis=1,
    )  # (S, 6)
    # The squares of a unit vector sum to 1 up to rounding; renormalise so a
    # constant field stays exactly constant.
    weights /= weights.sum(axis=1, keepdims=True)
    pole = np.stack(table, axis=0)  # (6,) or (6, k)
    return weights @ pole
