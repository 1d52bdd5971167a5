"""Forces on strands, one physical term per kernel.

Energies (SI), with e_j = x_{j+1} - x_j, l_j = |e_j|, t_j = e_j / l_j:
- stretch: E_j = k_j / 2 (l_j - L_j)^2, k_j = EA / L_j (its tension k (l - L) comes from
  lanes.lane_edges).
- bending at vertex i: E_i = c_i / 2 |t_i - t_{i-1} - r_i|^2 with c_i = EI / l_vor,i, which
  is EI / 2 * psi^2 / l_vor for a small turning angle psi (the discrete elastica), made
  exactly c/2 psi^2 by the angle factor. Smooth at the straight shape, translation
  invariant (forces on i-1, i, i+1 sum to zero). A clamped root uses t_{-1} = root
  direction and half a Voronoi cell, c_0 = 2 EI / L_0: the tangent of segment 0 lives at
  its midpoint, L_0/2 from the clamp. Rest targets r_i come from rest components in a
  frame transported along the strand.
- external: gravity m g, drag -c_d (v - v_air), damping -c_m v.

The stepping kernels work on lane groups (sim.kernels.lanes: vertex i of lane l at
column i nl + l of a group's blocks); ``compute_edges`` and ``measure_bend_rest`` work on
one strand of a flat array (the builder measures rest shapes with them).
"""

from __future__ import annotations

import math

from numba import njit

from sim.kernels.lanes import (
    Q_BEND,
    Q_BEND_REST,
    Q_DAMPING,
    Q_DRAG,
    Q_MASS,
    W_COMMON,
    W_INV_L,
    W_R,
    W_T,
    W_TENSION,
    X_AIR,
    X_VEL,
)

__all__ = [
    "ANGLE_FACTOR_MAX",
    "ANGLE_SERIES_MAX",
    "W_B",
    "W_BEND_EFF",
    "W_F",
    "W_FORCE_ROWS",
    "W_Q",
    "angle_factor",
    "angle_series",
    "compute_edges",
    "lane_bend_gradients",
    "lane_bend_targets",
    "lane_forces",
    "measure_bend_rest",
    "measure_bend_rest_all",
]


@njit(cache=True, nogil=True, error_model="numpy")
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


ANGLE_FACTOR_MAX = 10.0
# psi / sin(psi) = asin(x) / (x sqrt(1 - x^2)) with x = d/2 is the series sum_n c_n x^(2n),
# c_n = 4^n (n!)^2 / (2n+1)!; for d <= ANGLE_SERIES_MAX (psi <= 29 degrees, every kink of a
# drooping strand) terms to x^24 leave a truncation error below 6e-17, under half an ulp
ANGLE_SERIES_MAX = 0.5


@njit(cache=True, nogil=True, error_model="numpy")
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


@njit(cache=True, nogil=True, error_model="numpy")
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


@njit(cache=True, nogil=True, error_model="numpy")
def _rest_target(tx, ty, tz, ux, uy, uz, ca, cb, cc):
    """r = ca t + cb u1 + cc u2 in the frame (t, u1, u2 = t x u1)."""
    vx = ty * uz - tz * uy
    vy = tz * ux - tx * uz
    vz = tx * uy - ty * ux
    return ca * tx + cb * ux + cc * vx, ca * ty + cb * uy + cc * vy, ca * tz + cb * uz + cc * vz


@njit(cache=True, nogil=True, error_model="numpy")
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


@njit(cache=True, nogil=True, error_model="numpy")
def measure_bend_rest(tangent, root_frame, clamped, a, b, held, bend_rest):  # outputs: bend_rest
    """Inverse of transport_bend_targets on a rest shape: the components (a, b, c) of
    t_i - t_{i-1} - held_i in the transported frame (t_{i-1}, u1, u2), so the rest shape
    bends by ``held`` (V, 3) from its rest (zero: it has no bending energy; sim.sagfree:
    the bend that holds it up)."""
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
        dx = tangent[i, 0] - tx - held[i, 0]
        dy = tangent[i, 1] - ty - held[i, 1]
        dz = tangent[i, 2] - tz - held[i, 2]
        bend_rest[i, 0] = dx * tx + dy * ty + dz * tz
        bend_rest[i, 1] = dx * ux + dy * uy + dz * uz
        bend_rest[i, 2] = dx * vx + dy * vy + dz * vz


@njit(cache=True, nogil=True, error_model="numpy")
def measure_bend_rest_all(
    rest_pos, strand_offsets, root_frame, clamped, held, tangent, length, bend_rest
):
    # outputs: tangent, length (scratch), bend_rest
    """measure_bend_rest over every strand of a rest shape (run once by the builder)."""
    for s in range(len(strand_offsets) - 1):
        a = strand_offsets[s]
        b = strand_offsets[s + 1]
        compute_edges(rest_pos, a, b, tangent, length)
        measure_bend_rest(tangent, root_frame[s], clamped, a, b, held, bend_rest)


@njit(cache=True, nogil=True, error_model="numpy")
def lane_bend_targets(q, w, root_frame, clamped, s0, nl, n):  # outputs: w rows W_R (3)
    """World rest targets r_i from the rest components (rows Q_BEND_REST: r_i = a t_{i-1} +
    b u1_{i-1} + c u2_{i-1}) in the root frame (rows: direction, u1, u2) parallel-
    transported (Bishop frame, minimal rotation) along the current tangents (rows W_T), so
    a curl keeps its shape relative to the strand; frames are lagged (held fixed during a
    step). The inverse of measure_bend_rest."""
    tx = w[W_T]
    ty = w[W_T + 1]
    tz = w[W_T + 2]
    r0 = w[W_R]
    r1 = w[W_R + 1]
    r2 = w[W_R + 2]
    first = 0 if clamped else 1
    for lane in range(nl):
        f = root_frame[s0 + lane]
        fx, fy, fz = f[0, 0], f[0, 1], f[0, 2]
        ux, uy, uz = f[1, 0], f[1, 1], f[1, 2]
        r0[lane] = r1[lane] = r2[lane] = 0.0
        for i in range(first, n - 1):
            m = i * nl + lane
            if i > 0:
                k = m - nl
                ux, uy, uz = _transport(fx, fy, fz, tx[k], ty[k], tz[k], ux, uy, uz)
                fx, fy, fz = tx[k], ty[k], tz[k]
            r0[m], r1[m], r2[m] = _rest_target(
                fx, fy, fz, ux, uy, uz,
                q[Q_BEND_REST, m], q[Q_BEND_REST + 1, m], q[Q_BEND_REST + 2, m],
            )  # fmt: skip
        m = (n - 1) * nl + lane
        r0[m] = r1[m] = r2[m] = 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def _bend_gradient(tx, ty, tz, il, px, py, pz, ilp, dx, dy, dz, c):
    """dE/dx_{i+1} = P_i g / l_i and dE/dx_{i-1} = P_{i-1} g / l_{i-1} (dE/dx_i = -both)
    of the bending at i, P = I - t t^T, g = c d with c including the angle factor."""
    g0 = c * dx
    g1 = c * dy
    g2 = c * dz
    gt = tx * g0 + ty * g1 + tz * g2
    gp = px * g0 + py * g1 + pz * g2
    return (
        (g0 - gt * tx) * il, (g1 - gt * ty) * il, (g2 - gt * tz) * il,
        (g0 - gp * px) * ilp, (g1 - gp * py) * ilp, (g2 - gp * pz) * ilp,
    )  # fmt: skip


# float64 work rows of the force stages (explicit and implicit): bending gradients b (3,
# dE/dx_{i+1}) and q (3, dE/dx_{i-1}) at each vertex, the bending stiffness times the
# angle factor at each vertex, the force on each vertex (3)
W_B, W_Q, W_BEND_EFF, W_F = W_COMMON, W_COMMON + 3, W_COMMON + 6, W_COMMON + 7
W_FORCE_ROWS = W_COMMON + 10


@njit(cache=True, nogil=True, error_model="numpy")
def lane_bend_gradients(q, w, root_dir, curved, clamped, s0, nl, n):
    # outputs: w rows W_B, W_Q (3 each, vertices 0 .. n, zero where nothing bends)
    """Bending gradients -dE/dx of E_i = c_i/2 |t_i - t_{i-1} - r_i|^2 (times the angle
    factor) at every vertex of a lane group, and c_i times the angle factor. The
    static bend_k row is zero where a vertex does not bend (the tip, a spring root); the
    rest targets (rows W_R) are used when ``curved``; root_dir (S, 3) are the clamp
    directions. Kinks past ANGLE_SERIES_MAX are redone with the closed-form angle factor
    after the vector loop."""
    bend_k = q[Q_BEND]
    tx = w[W_T]
    ty = w[W_T + 1]
    tz = w[W_T + 2]
    inv_l = w[W_INV_L]
    r0 = w[W_R]
    r1 = w[W_R + 1]
    r2 = w[W_R + 2]
    b0 = w[W_B]
    b1 = w[W_B + 1]
    b2 = w[W_B + 2]
    q0 = w[W_Q]
    q1 = w[W_Q + 1]
    q2 = w[W_Q + 2]
    ceff = w[W_BEND_EFF]
    for lane in range(nl):  # vertex 0: the clamp direction is t_{-1}, nothing before it
        c = bend_k[lane] if clamped else 0.0
        b0[lane] = b1[lane] = b2[lane] = 0.0
        q0[lane] = q1[lane] = q2[lane] = 0.0
        ceff[lane] = 0.0
        if c != 0.0:
            px, py, pz = root_dir[s0 + lane, 0], root_dir[s0 + lane, 1], root_dir[s0 + lane, 2]
            dx = tx[lane] - px
            dy = ty[lane] - py
            dz = tz[lane] - pz
            if curved:
                dx -= r0[lane]
                dy -= r1[lane]
                dz -= r2[lane]
            c *= angle_factor(math.sqrt(dx * dx + dy * dy + dz * dz))
            ceff[lane] = c
            g = _bend_gradient(tx[lane], ty[lane], tz[lane], inv_l[lane], px, py, pz, 0.0,
                               dx, dy, dz, c)  # fmt: skip
            b0[lane], b1[lane], b2[lane] = g[0], g[1], g[2]
    for m in range((n - 1) * nl, (n + 1) * nl):
        b0[m] = b1[m] = b2[m] = 0.0
        q0[m] = q1[m] = q2[m] = 0.0
        ceff[m] = 0.0
    if n < 3:
        return
    # vertices 1 .. n-2 at m + nl: their tangent at m + nl, the previous one at m
    tcx = tx[nl:]
    tcy = ty[nl:]
    tcz = tz[nl:]
    ilc = inv_l[nl:]
    kc = bend_k[nl:]
    rc0 = r0[nl:]
    rc1 = r1[nl:]
    rc2 = r2[nl:]
    bc0 = b0[nl:]
    bc1 = b1[nl:]
    bc2 = b2[nl:]
    qc0 = q0[nl:]
    qc1 = q1[nl:]
    qc2 = q2[nl:]
    ec = ceff[nl:]
    big = 0
    for m in range((n - 2) * nl):
        dx = tcx[m] - tx[m]
        dy = tcy[m] - ty[m]
        dz = tcz[m] - tz[m]
        if curved:
            dx -= rc0[m]
            dy -= rc1[m]
            dz -= rc2[m]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        big |= d > ANGLE_SERIES_MAX
        c = kc[m] * angle_series(0.25 * d * d)
        ec[m] = c
        g = _bend_gradient(tcx[m], tcy[m], tcz[m], ilc[m], tx[m], ty[m], tz[m], inv_l[m],
                           dx, dy, dz, c)  # fmt: skip
        bc0[m] = g[0]
        bc1[m] = g[1]
        bc2[m] = g[2]
        qc0[m] = g[3]
        qc1[m] = g[4]
        qc2[m] = g[5]
    if big:
        for m in range((n - 2) * nl):
            dx = tcx[m] - tx[m]
            dy = tcy[m] - ty[m]
            dz = tcz[m] - tz[m]
            if curved:
                dx -= rc0[m]
                dy -= rc1[m]
                dz -= rc2[m]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            if d > ANGLE_SERIES_MAX:
                c = kc[m] * angle_factor(d)
                ec[m] = c
                g = _bend_gradient(tcx[m], tcy[m], tcz[m], ilc[m], tx[m], ty[m], tz[m],
                                   inv_l[m], dx, dy, dz, c)  # fmt: skip
                bc0[m], bc1[m], bc2[m], qc0[m], qc1[m], qc2[m] = g


@njit(cache=True, nogil=True, error_model="numpy")
def lane_forces(q, w, gravity, nl, n, x):  # outputs: w rows W_F (vertices 0 .. n-1)
    """The force on every vertex, summed in this order: stretch of segments i-1 and i,
    bending at i-1, i, i+1, then gravity, drag and damping; one loop per component."""
    # vertex i at m + nl; its segment and bending at m + nl, those of i-1 at m, i+1 at m + 2 nl
    mass = q[Q_MASS]
    damping = q[Q_DAMPING]
    drag = q[Q_DRAG]
    mc = mass[nl:]
    dc = damping[nl:]
    cc = drag[nl:]
    tension = w[W_TENSION]
    sc = tension[nl:]
    for k in range(3):
        gk = gravity[k]
        t = w[W_T + k]
        b = w[W_B + k]
        qq = w[W_Q + k]
        tc = t[nl:]
        bc = b[nl:]
        qc = qq[nl:]
        qn = qq[2 * nl :]
        a = x[X_AIR + k]
        v = x[X_VEL + k]
        ac = a[nl:]
        vc = v[nl:]
        f = w[W_F + k]
        fc = f[nl:]
        for lane in range(nl):  # the root: no segment or bending before it
            u = v[lane]
            f0 = (0.0 + tension[lane] * t[lane]) + b[lane] - qq[nl + lane]
            f[lane] = f0 + (mass[lane] * gk - drag[lane] * (u - a[lane]) - damping[lane] * u)
        for m in range((n - 1) * nl):
            u = vc[m]
            f1 = (0.0 - tension[m] * t[m]) + sc[m] * tc[m] - b[m] + bc[m] + qc[m] - qn[m]
            fc[m] = f1 + (mc[m] * gk - cc[m] * (u - ac[m]) - dc[m] * u)
