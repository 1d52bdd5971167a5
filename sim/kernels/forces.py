"""Forces on one strand (vertices a..b-1, root at a), one physical term per kernel.

Energies (SI), with e_j = x_{j+1} - x_j, l_j = |e_j|, t_j = e_j / l_j:
- stretch: E_j = k_j / 2 (l_j - L_j)^2, k_j = EA / L_j.
- bending at vertex i: E_i = c_i / 2 |t_i - t_{i-1} - r_i|^2 with c_i = EI / l_vor,i, which
  is EI / 2 * psi^2 / l_vor for a small turning angle psi (the discrete elastica). Smooth at
  the straight shape, translation invariant (forces on i-1, i, i+1 sum to zero). A clamped
  root uses t_{-1} = root direction and half a Voronoi cell, c_0 = 2 EI / L_0: the tangent of
  segment 0 lives at its midpoint, L_0/2 from the clamp.
- external: gravity m g, drag -c_d (v - v_air), damping -c_m v.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = [
    "add_bend_forces",
    "add_external_forces",
    "add_stretch_forces",
    "compute_edges",
    "transport_bend_targets",
]


@njit(cache=True, nogil=True)
def compute_edges(pos, a, b, tangent, length):  # outputs: tangent, length
    """Unit tangent (V, 3) and length (V,) of each segment j in a..b-2."""
    for j in range(a, b - 1):
        ex = pos[j + 1, 0] - pos[j, 0]
        ey = pos[j + 1, 1] - pos[j, 1]
        ez = pos[j + 1, 2] - pos[j, 2]
        n = math.sqrt(ex * ex + ey * ey + ez * ez)
        inv = 1.0 / n if n > 1e-30 else 0.0
        tangent[j, 0] = ex * inv
        tangent[j, 1] = ey * inv
        tangent[j, 2] = ez * inv
        length[j] = n


@njit(cache=True, nogil=True)
def add_stretch_forces(tangent, length, rest_length, stretch_k, a, b, force):  # outputs: force
    """Hooke springs along each segment: f_{j+1} = -k (l - L) t, f_j = -f_{j+1}."""
    for j in range(a, b - 1):
        s = stretch_k[j] * (length[j] - rest_length[j])
        fx = s * tangent[j, 0]
        fy = s * tangent[j, 1]
        fz = s * tangent[j, 2]
        force[j, 0] += fx
        force[j, 1] += fy
        force[j, 2] += fz
        force[j + 1, 0] -= fx
        force[j + 1, 1] -= fy
        force[j + 1, 2] -= fz


ANGLE_FACTOR_MAX = 10.0
# psi / sin(psi) = asin(x) / (x sqrt(1 - x^2)) with x = d/2 is the series sum_n c_n x^(2n),
# c_n = 4^n (n!)^2 / (2n+1)!; for d <= ANGLE_SERIES_MAX (psi <= 29 degrees, every kink of a
# drooping strand) terms to x^24 leave a truncation error below 6e-17, under half an ulp
ANGLE_SERIES_MAX = 0.5


@njit(cache=True, nogil=True)
def angle_factor(d):
    """psi / sin(psi) for a kink |t_i - t_{i-1}| = d = 2 sin(psi / 2).

    E = c/2 psi^2 (the turning angle itself, as in the continuum M = EI kappa) has the
    gradient c (psi / sin psi) (t_i - t_{i-1}): the plain |t_i - t_{i-1}|^2 energy times
    this smooth factor (1 + psi^2/6 + ...), capped near a fold (psi -> pi). Small kinks take
    the series in d^2 (no asin or sin), larger ones the closed form."""
    if d <= ANGLE_SERIES_MAX:
        return angle_series(0.25 * d * d)
    psi = 2.0 * math.asin(min(0.5 * d, 1.0))
    sp = math.sin(psi)
    if sp * ANGLE_FACTOR_MAX <= psi:
        return ANGLE_FACTOR_MAX
    return psi / sp


@njit(cache=True, nogil=True)
def angle_series(y):
    """sum_n c_n y^n to n = 12 (Horner): angle_factor for y = d^2 / 4 <= ANGLE_SERIES_MAX^2 / 4.
    No branch and no call, so that a loop over kinks vectorises."""
    p = 4194304.0 / 16900975.0
    p = 524288.0 / 2028117.0 + y * p
    p = 262144.0 / 969969.0 + y * p
    p = 65536.0 / 230945.0 + y * p
    p = 32768.0 / 109395.0 + y * p
    p = 2048.0 / 6435.0 + y * p
    p = 1024.0 / 3003.0 + y * p
    p = 256.0 / 693.0 + y * p
    p = 128.0 / 315.0 + y * p
    p = 16.0 / 35.0 + y * p
    p = 8.0 / 15.0 + y * p
    p = 2.0 / 3.0 + y * p
    return 1.0 + y * p


@njit(cache=True, nogil=True)
def _project_div(tx, ty, tz, inv_l, gx, gy, gz):
    """(I - t t^T) g / l."""
    d = tx * gx + ty * gy + tz * gz
    return (gx - d * tx) * inv_l, (gy - d * ty) * inv_l, (gz - d * tz) * inv_l


@njit(cache=True, nogil=True)
def add_bend_forces(
    tangent, length, bend_k, bend_target, root_dir, clamped, a, b, force
):  # outputs: force
    """Bending forces -dE/dx of E_i = c_i/2 |t_i - t_{i-1} - r_i|^2 on i-1, i, i+1.

    bend_target (V, 3) holds r_i in world coordinates (zeros for straight hair); root_dir (3,)
    is the clamp direction t_{-1}, used when ``clamped``.
    """
    first = a if clamped else a + 1
    for i in range(first, b - 1):
        c = bend_k[i]
        if c == 0.0:
            continue
        tx, ty, tz = tangent[i, 0], tangent[i, 1], tangent[i, 2]
        if i == a:
            px, py, pz = root_dir[0], root_dir[1], root_dir[2]
        else:
            px, py, pz = tangent[i - 1, 0], tangent[i - 1, 1], tangent[i - 1, 2]
        dx = tx - px - bend_target[i, 0]
        dy = ty - py - bend_target[i, 1]
        dz = tz - pz - bend_target[i, 2]
        c *= angle_factor(math.sqrt(dx * dx + dy * dy + dz * dz))
        gx = c * dx
        gy = c * dy
        gz = c * dz
        # dE/dx_{i+1} = P_i g / l_i ; dE/dx_{i-1} = P_{i-1} g / l_{i-1}; dE/dx_i = -(both)
        li = length[i]
        inv_li = 1.0 / li if li > 1e-30 else 0.0
        bx, by, bz = _project_div(tx, ty, tz, inv_li, gx, gy, gz)
        force[i + 1, 0] -= bx
        force[i + 1, 1] -= by
        force[i + 1, 2] -= bz
        force[i, 0] += bx
        force[i, 1] += by
        force[i, 2] += bz
        if i > a:
            lp = length[i - 1]
            inv_lp = 1.0 / lp if lp > 1e-30 else 0.0
            qx, qy, qz = _project_div(px, py, pz, inv_lp, gx, gy, gz)
            force[i - 1, 0] -= qx
            force[i - 1, 1] -= qy
            force[i - 1, 2] -= qz
            force[i, 0] += qx
            force[i, 1] += qy
            force[i, 2] += qz


@njit(cache=True, nogil=True)
def add_external_forces(vel, mass, damping, drag, air_vel, gravity, a, b, force):  # outputs: force
    """Gravity m g, air drag -c_d (v - v_air) and damping -c_m v on every vertex."""
    gx, gy, gz = gravity[0], gravity[1], gravity[2]
    for i in range(a, b):
        m = mass[i]
        cd = drag[i]
        cm = damping[i]
        force[i, 0] += m * gx - cd * (vel[i, 0] - air_vel[i, 0]) - cm * vel[i, 0]
        force[i, 1] += m * gy - cd * (vel[i, 1] - air_vel[i, 1]) - cm * vel[i, 1]
        force[i, 2] += m * gz - cd * (vel[i, 2] - air_vel[i, 2]) - cm * vel[i, 2]


@njit(cache=True, nogil=True)
def transport_bend_targets(
    tangent, bend_rest, root_frame, clamped, a, b, bend_target
):  # outputs: bend_target
    """World rest targets r_i from rest components in a frame transported along the strand.

    The root frame (rows: direction, u1, u2) is parallel-transported (Bishop frame, minimal
    rotation) along the current tangents, so a curl keeps its shape relative to the strand;
    frames are lagged (held fixed during a step). bend_rest[i] = (a, b, c) means
    r_i = a t_{i-1} + b u1_{i-1} + c u2_{i-1}.
    """
    tx, ty, tz = root_frame[0, 0], root_frame[0, 1], root_frame[0, 2]
    ux, uy, uz = root_frame[1, 0], root_frame[1, 1], root_frame[1, 2]
    bend_target[a, 0] = 0.0
    bend_target[a, 1] = 0.0
    bend_target[a, 2] = 0.0
    first = a if clamped else a + 1
    for i in range(first, b - 1):
        if i > a:  # frame of segment i-1, transported from the previous one
            nx, ny, nz = tangent[i - 1, 0], tangent[i - 1, 1], tangent[i - 1, 2]
            ux, uy, uz = _transport(tx, ty, tz, nx, ny, nz, ux, uy, uz)
            tx, ty, tz = nx, ny, nz
        bend_target[i, 0], bend_target[i, 1], bend_target[i, 2] = _rest_target(
            tx, ty, tz, ux, uy, uz, bend_rest[i, 0], bend_rest[i, 1], bend_rest[i, 2]
        )
    bend_target[b - 1, 0] = 0.0
    bend_target[b - 1, 1] = 0.0
    bend_target[b - 1, 2] = 0.0


@njit(cache=True, nogil=True)
def _rest_target(tx, ty, tz, ux, uy, uz, ca, cb, cc):
    """r = ca t + cb u1 + cc u2 in the frame (t, u1, u2 = t x u1)."""
    vx = ty * uz - tz * uy
    vy = tz * ux - tx * uz
    vz = tx * uy - ty * ux
    return ca * tx + cb * ux + cc * vx, ca * ty + cb * uy + cc * vy, ca * tz + cb * uz + cc * vz


@njit(cache=True, nogil=True)
def _transport(tx, ty, tz, nx, ny, nz, ux, uy, uz):
    """Parallel transport of u (perpendicular to t) onto the new tangent n."""
    d = 1.0 + tx * nx + ty * ny + tz * nz
    if d < 1e-12:  # reversed tangent: keep u (any perpendicular is as good)
        return ux, uy, uz
    s = (ux * nx + uy * ny + uz * nz) / d
    ux = ux - s * (tx + nx)
    uy = uy - s * (ty + ny)
    uz = uz - s * (tz + nz)
    # re-orthonormalise against drift
    p = ux * nx + uy * ny + uz * nz
    ux -= p * nx
    uy -= p * ny
    uz -= p * nz
    m = math.sqrt(ux * ux + uy * uy + uz * uz)
    if m < 1e-30:
        return ux, uy, uz
    return ux / m, uy / m, uz / m


@njit(cache=True, nogil=True)
def measure_bend_rest(tangent, root_frame, clamped, a, b, bend_rest):  # outputs: bend_rest
    """Inverse of transport_bend_targets on a rest shape: the components (a, b, c) of
    t_i - t_{i-1} in the transported frame (t_{i-1}, u1, u2), so the rest shape has zero
    bending energy."""
    tx, ty, tz = root_frame[0, 0], root_frame[0, 1], root_frame[0, 2]
    ux, uy, uz = root_frame[1, 0], root_frame[1, 1], root_frame[1, 2]
    for i in range(a, b):
        bend_rest[i, 0] = 0.0
        bend_rest[i, 1] = 0.0
        bend_rest[i, 2] = 0.0
    first = a if clamped else a + 1
    for i in range(first, b - 1):
        if i > a:
            nx, ny, nz = tangent[i - 1, 0], tangent[i - 1, 1], tangent[i - 1, 2]
            ux, uy, uz = _transport(tx, ty, tz, nx, ny, nz, ux, uy, uz)
            tx, ty, tz = nx, ny, nz
        vx = ty * uz - tz * uy
        vy = tz * ux - tx * uz
        vz = tx * uy - ty * ux
        dx = tangent[i, 0] - tx
        dy = tangent[i, 1] - ty
        dz = tangent[i, 2] - tz
        bend_rest[i, 0] = dx * tx + dy * ty + dz * tz
        bend_rest[i, 1] = dx * ux + dy * uy + dz * uz
        bend_rest[i, 2] = dx * vx + dy * vy + dz * vz


@njit(cache=True, nogil=True)
def measure_bend_rest_all(
    rest_pos, strand_offsets, root_frame, clamped, tangent, length, bend_rest
):
    # outputs: tangent, length (scratch), bend_rest
    """measure_bend_rest over every strand of a rest shape (run once by the builder)."""
    for s in range(len(strand_offsets) - 1):
        a = strand_offsets[s]
        b = strand_offsets[s + 1]
        compute_edges(rest_pos, a, b, tangent, length)
        measure_bend_rest(tangent, root_frame[s], clamped, a, b, bend_rest)
