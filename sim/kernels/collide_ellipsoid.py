"""Ellipsoid collision: move penetrating vertices onto an expanded ellipsoid.

Two responses over the same arguments, so both can be measured
(bench/bench_ellipsoid.py):

- :func:`collide_ellipsoid` moves a vertex to the CLOSEST point of the
  expanded surface (the smallest displacement that resolves the contact); a
  shallow one (within SHALLOW_DEPTH) goes along the normal where it starts, to
  the surface, which is within 1 % of the push of the closest point and costs
  one square root instead of Newton's iterations;
- :func:`project_radial` is the seed's push-out along the ray from the centre.

The expanded ellipsoid has semi-axes ``semi_axes + margin`` (it is an
ellipsoid, not the offset surface of the head). All arithmetic is float64;
vertex positions may be float32 or float64 and are written back in their dtype.

Closest point (Eberly, "Distance from a Point to an Ellipse, an Ellipsoid, or a
Hyperellipsoid", 2013): for a local point y inside, reflected into the first
octant, the closest surface point is x_i = a_i^2 y_i / (a_i^2 + t) with t the
root in (-a_min^2, 0] of

    F(t) = sum_i (a_i y_i / (a_i^2 + t))^2 - 1,

which is convex and decreasing there. We solve it in u = t + a_min^2 (so the
denominators d_i + u, d_i = a_i^2 - a_min^2, carry no cancellation) as
G(u) = S(u)^(-1/2) = 1 with S = F + 1. G is the power mean of exponent -2 of
the affine functions (d_i + u) / (a_i |y_i|), so it is concave and increasing,
and exactly linear for a sphere: Newton's method on G from a lower bound of the
root rises monotonically to it without a bracket, in two or three steps for
points near a head-like surface. When y has no component along the smallest
axis (or axes) and F stays negative up to the pole, the closest point lies off
the formula (Eberly's degenerate case) and is computed directly.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim.kernels.sweep import make_collider_kernels

__all__ = [
    "closest_point_on_ellipsoid",
    "collide_constrain_ellipsoid",
    "collide_ellipsoid",
    "project_radial",
]

_NEWTON_MAX_ITER = 64
_NEWTON_RTOL = 1e-9
_TIE_RTOL = 1e-12  # semi-axes this close to the smallest count as equal to it
SHALLOW_DEPTH = 3e-3  # [m] pushes up to this long go along the normal (_shallow_point)
CONTACT_SLOP = 1e-6  # [m] penetration a length step may leave (_push_ellipsoid)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _square(v):
    return v * v


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _sum_and_slope(u, c0, c1, c2, d0, d1, d2):
    """S(u) = sum (c_i / (d_i + u))^2 and dS/du, with c_i = a_i |y_i|.

    A term with c_i = 0 is 0 even where its denominator is 0. One division per
    term: divisions dominate the cost.
    """
    s = 0.0
    ds = 0.0
    if c0 > 0.0:
        inv = 1.0 / (d0 + u)
        r2 = _square(c0 * inv)
        s += r2
        ds -= 2.0 * r2 * inv
    if c1 > 0.0:
        inv = 1.0 / (d1 + u)
        r2 = _square(c1 * inv)
        s += r2
        ds -= 2.0 * r2 * inv
    if c2 > 0.0:
        inv = 1.0 / (d2 + u)
        r2 = _square(c2 * inv)
        s += r2
        ds -= 2.0 * r2 * inv
    return s, ds


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _newton_step(u, s, ds):
    """Newton step for G(u) = S(u)^(-1/2) = 1 (see the module docstring)."""
    return u - 2.0 * s * (math.sqrt(s) - 1.0) / ds


@njit(cache=True, nogil=True, error_model="numpy")
def closest_point_on_ellipsoid(y0, y1, y2, a0, a1, a2):
    """Closest point of the ellipsoid surface to an INTERIOR point (float64 scalars).

    Args:
        y0, y1, y2: the point [m], local frame, with sum (y_i / a_i)^2 <= 1.
        a0, a1, a2: semi-axes [m], > 0.

    Returns:
        (x0, x1, x2) [m] on the surface; at the exact centre, or on the medial
        set where two points are equally close, the one on the + side of the
        smallest axis.
    """
    s0 = 1.0 if y0 >= 0.0 else -1.0
    s1 = 1.0 if y1 >= 0.0 else -1.0
    s2 = 1.0 if y2 >= 0.0 else -1.0
    z0 = abs(y0)
    z1 = abs(y1)
    z2 = abs(y2)
    amin = min(a0, min(a1, a2))
    amin2 = amin * amin
    # d_i = a_i^2 - amin^2 >= 0; tied axes get exactly 0.
    tie = _TIE_RTOL * amin
    d0 = 0.0 if a0 - amin <= tie else a0 * a0 - amin2
    d1 = 0.0 if a1 - amin <= tie else a1 * a1 - amin2
    d2 = 0.0 if a2 - amin <= tie else a2 * a2 - amin2
    # Component of y in the subspace of the smallest axis (or axes).
    pole = 0.0
    if d0 == 0.0:
        pole += z0 * z0
    if d1 == 0.0:
        pole += z1 * z1
    if d2 == 0.0:
        pole += z2 * z2

    if pole == 0.0:
        # F(u) stays finite as u -> 0: its limit decides whether a root exists.
        f_lim = -1.0
        if d0 > 0.0:
            f_lim += _square(a0 * z0 / d0)
        if d1 > 0.0:
            f_lim += _square(a1 * z1 / d1)
        if d2 > 0.0:
            f_lim += _square(a2 * z2 / d2)
        if f_lim <= 0.0:
            # Degenerate case: the free axes take x_i = a_i^2 y_i / d_i and the
            # smallest axis takes what is left of the surface equation.
            x0 = a0 * a0 * z0 / d0 if d0 > 0.0 else 0.0
            x1 = a1 * a1 * z1 / d1 if d1 > 0.0 else 0.0
            x2 = a2 * a2 * z2 / d2 if d2 > 0.0 else 0.0
            rest = 1.0 - _square(x0 / a0) - _square(x1 / a1) - _square(x2 / a2)
            rest = math.sqrt(max(rest, 0.0))
            # Put the remainder on the last tied axis (z for a sphere).
            if d2 == 0.0:
                x2 = a2 * rest
            elif d1 == 0.0:
                x1 = a1 * rest
            else:
                x0 = a0 * rest
            return s0 * x0, s1 * x1, s2 * x2

    # Newton on G(u) = 1 from a point left of the root; G is concave and
    # increasing, so the iterates then rise monotonically to the root with no
    # overshoot. Two lower bounds of the root:
    # - one Newton step from u = amin^2 (t = 0, where G >= 1): a tangent of a
    #   concave function stays above it, so the step lands left of the root;
    # - each term of S is <= 1 at the root, so u >= a_i |y_i| - d_i and
    #   u >= amin |y_pole|; this one stays good near the degenerate case, where
    #   the root is tiny and the first bound is not.
    c0 = a0 * z0
    c1 = a1 * z1
    c2 = a2 * z2
    s, ds = _sum_and_slope(amin2, c0, c1, c2, d0, d1, d2)
    u = _newton_step(amin2, s, ds) if 0.0 < s < 1.0 else amin2
    u = max(u, amin * math.sqrt(pole))
    u = max(u, c0 - d0)
    u = max(u, c1 - d1)
    u = max(u, c2 - d2)
    u = min(max(u, 0.0), amin2)
    for _ in range(_NEWTON_MAX_ITER):
        s, ds = _sum_and_slope(u, c0, c1, c2, d0, d1, d2)
        if not s > 1.0:
            break  # at the root, or past it by rounding
        u_new = min(_newton_step(u, s, ds), amin2)
        # Quadratic convergence: a step of relative size 1e-9 leaves an error
        # of order 1e-18, so it is the last one needed.
        converged = u_new - u <= _NEWTON_RTOL * u_new
        u = u_new
        if converged:
            break
    x0 = a0 * a0 * z0 / (d0 + u) if z0 > 0.0 else 0.0
    x1 = a1 * a1 * z1 / (d1 + u) if z1 > 0.0 else 0.0
    x2 = a2 * a2 * z2 / (d2 + u) if z2 > 0.0 else 0.0
    # Remove the last rounding residue of the surface equation (a relative
    # change of ~1e-16): the point is then on the surface to machine precision.
    scale = 1.0 / math.sqrt(_square(x0 / a0) + _square(x1 / a1) + _square(x2 / a2))
    return s0 * x0 * scale, s1 * x1 * scale, s2 * x2 * scale


@njit(cache=True, nogil=True, error_model="numpy")
def _radial_point(y0, y1, y2, a0, a1, a2, g):
    """Surface point on the centre-to-point ray; ``g`` = sum (y_i/a_i)^2 < 1."""
    if g == 0.0:
        # No ray at the centre: leave along the smallest semi-axis (+ side).
        if a0 <= a1 and a0 <= a2:
            return a0, 0.0, 0.0
        if a1 <= a2:
            return 0.0, a1, 0.0
        return 0.0, 0.0, a2
    s = 1.0 / math.sqrt(g)
    return y0 * s, y1 * s, y2 * s


@njit(cache=True, nogil=True, error_model="numpy")
def _shallow_point(y0, y1, y2, ia0, ia1, ia2, g):
    """The surface point along the normal at an interior point y within SHALLOW_DEPTH of
    the surface: y + t n with n = (y_i / a_i^2) and t the root of the quadratic
    g(y + t n) = 1 (on the surface to rounding); NaN for a deeper point. The normal turns
    little over so short a move: for head-like semi-axes (8-12 cm) the point is within
    about 3.8 d^2 / m of the closest point for a push of d (1 % of a 3 mm push;
    tests/sim/test_ellipsoid.py)."""
    if not g > 0.5:  # far from the surface (the centre too): never within SHALLOW_DEPTH
        return math.nan, math.nan, math.nan
    n0 = y0 * ia0 * ia0
    n1 = y1 * ia1 * ia1
    n2 = y2 * ia2 * ia2
    qa = _square(n0 * ia0) + _square(n1 * ia1) + _square(n2 * ia2)
    qb = 2.0 * (y0 * n0 * ia0 * ia0 + y1 * n1 * ia1 * ia1 + y2 * n2 * ia2 * ia2)
    qc = g - 1.0  # < 0
    t = -2.0 * qc / (qb + math.sqrt(qb * qb - 4.0 * qa * qc))  # the root > 0, no cancellation
    if not t * math.sqrt(n0 * n0 + n1 * n1 + n2 * n2) <= SHALLOW_DEPTH:
        return math.nan, math.nan, math.nan
    return y0 + t * n0, y1 + t * n1, y2 + t * n2


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _push_ellipsoid(collider, scratch, y0, y1, y2, it, p0, p1, p2):
    """The push-out of the sweep (sim.kernels.sweep) for the local point y: none if it is
    outside the expanded ellipsoid (after a first push, outside by less than CONTACT_SLOP
    counts as outside: a length step leaves it so), else to the closest point (a shallow
    one along the normal, `_shallow_point`) or, with ``closest`` False, along the ray from
    the centre; the contact normal is the expanded ellipsoid's there. (The parent p is not
    needed: the surface is convex, so the closest point is on the parent's side.)"""
    a0, a1, a2, ia0, ia1, ia2, g_slop, closest = collider
    g = _square(y0 * ia0) + _square(y1 * ia1) + _square(y2 * ia2)
    if not g < (1.0 if it == 0 else g_slop):
        return False, 0.0, y0, y1, y2, 0.0, 0.0, 0.0
    if closest:
        x0, x1, x2 = _shallow_point(y0, y1, y2, ia0, ia1, ia2, g)
        if x0 != x0:  # NaN: not shallow
            x0, x1, x2 = closest_point_on_ellipsoid(y0, y1, y2, a0, a1, a2)
    else:
        x0, x1, x2 = _radial_point(y0, y1, y2, a0, a1, a2, g)
    n0, n1, n2 = x0 * ia0 * ia0, x1 * ia1 * ia1, x2 * ia2 * ia2
    n = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    moved = math.sqrt(_square(x0 - y0) + _square(x1 - y1) + _square(x2 - y2))
    return True, moved, x0, x1, x2, n0 / n, n1 / n, n2 / n


@njit(cache=True, nogil=True, error_model="numpy")
def _ellipsoid(semi_axes, margin, closest):
    """The collider tuple of _push_ellipsoid: the expanded semi-axes [m], their inverses,
    the g below which a vertex once pushed is still inside by CONTACT_SLOP, ``closest``."""
    a0 = semi_axes[0] + margin
    a1 = semi_axes[1] + margin
    a2 = semi_axes[2] + margin
    # a length step leaves a vertex less than CONTACT_SLOP inside (radially, so also along
    # the normal) where g > g_slop: that ends its alternation
    g_slop = 1.0 - 2.0 * CONTACT_SLOP / max(a0, max(a1, a2))
    return a0, a1, a2, 1.0 / a0, 1.0 / a1, 1.0 / a2, g_slop, closest


_collide, _collide_constrain = make_collider_kernels(_push_ellipsoid)


@njit(cache=True, nogil=True, error_model="numpy")
def collide_ellipsoid(
    vertex_pos: np.ndarray, vertex_inv_mass: np.ndarray, partition_vertex_offsets: np.ndarray,
    base_rot: np.ndarray, base_pos: np.ndarray, semi_axes: np.ndarray, margin: float,
    out_depth: np.ndarray, out_count: np.ndarray, closest: bool = True,
) -> None:  # fmt: skip
    """Move vertices inside the expanded ellipsoid to its closest surface point.

    Args:
        vertex_pos: [m], shape (V, 3), float32 or float64, world frame; updated
            in place.
        vertex_inv_mass: [1/kg], shape (V,); vertices with inv_mass <= 0 (roots,
            pinned) are not touched.
        partition_vertex_offsets: int64, shape (P + 1,); partition p owns vertices
            offsets[p]..offsets[p+1].
        base_rot: float64 (3, 3), world-from-local rotation of the head.
        base_pos: float64 (3,) [m], head centre in the world.
        semi_axes: float64 (3,) [m], head semi-axes (a, b, c).
        margin: [m], added to each semi-axis.
        out_depth: float64 (P,), outputs: largest displacement [m] per partition.
        out_count: int64 (P,), outputs: number of vertices moved per partition.
        closest: False moves along the ray from the centre instead (`project_radial`).
    """
    _collide(
        _ellipsoid(semi_axes, margin, closest), vertex_pos, vertex_inv_mass,
        partition_vertex_offsets, base_rot, base_pos, out_depth, out_count,
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def collide_constrain_ellipsoid(
    strand_offsets: np.ndarray, partition_strand_offsets: np.ndarray,
    vertex_inv_mass: np.ndarray, segment_rest_length: np.ndarray,
    base_rot: np.ndarray, base_pos: np.ndarray, semi_axes: np.ndarray, margin: float,
    iterations: int, length_tolerance: float, inv_h: float,
    vertex_pos: np.ndarray, vertex_vel: np.ndarray,
    out_depth: np.ndarray, out_count: np.ndarray, out_bad: np.ndarray,
) -> int:  # fmt: skip
    """The post-step stages with the ellipsoid, one strand at a time in one pass: the
    collision and length sweep (`sim.kernels.sweep`: per vertex up to ``iterations``
    closest-point pushes, each followed by a follow-the-leader length step;
    ``length_tolerance`` 0 turns the length steps off), then v += (x - x_before) * inv_h
    and the non-finite flag (``constraints.finish_strands``). On hair lying on the scalp
    this lands close to as many whole-strand rounds (`collide_ellipsoid` on every vertex,
    then follow-the-leader over every segment, tests/reference/rounds.py;
    tests/sim/test_ellipsoid.py), for less: a vertex stops as soon as both constraints hold,
    its parent being final (docs/BENCHMARKS.md, "Collision share of the frame: one sweep
    per strand").

    Outputs: vertex_pos, vertex_vel (in place); out_depth (P,) largest push [m] and
    out_count (P,) pushes summed, per partition; out_bad (S,) uint8, 1 for a strand with a
    non-finite value. Returns the number of strands flagged.
    """
    return _collide_constrain(
        _ellipsoid(semi_axes, margin, True), strand_offsets, partition_strand_offsets,
        vertex_inv_mass, segment_rest_length, base_rot, base_pos, iterations,
        length_tolerance, margin, inv_h, vertex_pos, vertex_vel, out_depth, out_count, out_bad,
    )  # fmt: skip


def project_radial(
    vertex_pos: np.ndarray,
    vertex_inv_mass: np.ndarray,
    partition_vertex_offsets: np.ndarray,
    base_rot: np.ndarray,
    base_pos: np.ndarray,
    semi_axes: np.ndarray,
    margin: float,
    out_depth: np.ndarray,
    out_count: np.ndarray,
) -> None:
    """The seed's response: push inside vertices out along the centre-to-point ray.

    Same arguments and outputs as :func:`collide_ellipsoid`. The displacement is
    larger than needed wherever the ray is not normal to the surface (everywhere
    on a non-spherical head except the six axis points). A vertex exactly at the
    centre leaves along the smallest semi-axis.
    """
    collide_ellipsoid(
        vertex_pos, vertex_inv_mass, partition_vertex_offsets, base_rot, base_pos, semi_axes,
        margin, out_depth, out_count, False,
    )  # fmt: skip
