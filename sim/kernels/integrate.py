"""Time steppers over partitions: symplectic Euler and XPBD.

Every stepper loops ``prange`` over partitions and serially over the strands of a
partition, so results do not depend on the thread count. Roots (vertex a of each strand)
are kinematic: they are placed at ``root_pos`` (the pose at the end of the step) with the
matching velocity.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from sim.kernels.constraints import finish_strand
from sim.kernels.forces import (
    ANGLE_SERIES_MAX,
    _rest_target,
    _transport,
    add_bend_forces,
    add_external_forces,
    add_stretch_forces,
    angle_factor,
    angle_series,
    compute_edges,
    transport_bend_targets,
)
from sim.kernels.lanes import (
    Q_BEND,
    Q_BEND_REST,
    Q_DAMPING,
    Q_DRAG,
    Q_INV_MASS,
    Q_MASS,
    Q_ROWS,
    X_AIR,
    X_POS,
    X_VEL,
    finish_lanes,
    group_block,
    lane_edges,
    load_lanes,
    store_lanes,
)

__all__ = ["step_explicit", "step_pbd", "strand_forces"]


@njit(cache=True)
def strand_forces(
    pos,
    vel,
    mass,
    rest_length,
    stretch_k,
    bend_k,
    bend_rest,
    damping,
    drag,
    air_vel,
    gravity,
    root_frame,
    clamped,
    curved,
    a,
    b,
    tangent,
    length,
    bend_target,
    force,
):  # outputs: tangent, length, bend_target, force
    """All forces on strand a..b-1 at (pos, vel)."""
    for i in range(a, b):
        force[i, 0] = 0.0
        force[i, 1] = 0.0
        force[i, 2] = 0.0
    compute_edges(pos, a, b, tangent, length)
    if curved:
        transport_bend_targets(tangent, bend_rest, root_frame, clamped, a, b, bend_target)
    add_stretch_forces(tangent, length, rest_length, stretch_k, a, b, force)
    add_bend_forces(tangent, length, bend_k, bend_target, root_frame[0], clamped, a, b, force)
    add_external_forces(vel, mass, damping, drag, air_vel, gravity, a, b, force)


@njit(cache=True)
def _bend_gradient(tx, ty, tz, il, px, py, pz, ilp, dx, dy, dz, c):
    """dE/dx_{i+1} = P_i g / l_i and dE/dx_{i-1} = P_{i-1} g / l_{i-1} of the bending at i
    (forces.add_bend_forces), g = c d with c including the angle factor."""
    g0 = c * dx
    g1 = c * dy
    g2 = c * dz
    gt = tx * g0 + ty * g1 + tz * g2
    gp = px * g0 + py * g1 + pz * g2
    return (
        (g0 - gt * tx) * il, (g1 - gt * ty) * il, (g2 - gt * tz) * il,
        (g0 - gp * px) * ilp, (g1 - gp * py) * ilp, (g2 - gp * pz) * ilp,
    )  # fmt: skip


# rows of the explicit step's float64 work block: tangent (3), 1 / length, tension,
# bending gradients b (3, dE/dx_{i+1}) and q (3, dE/dx_{i-1}), rest targets (3)
W_T, W_INV_L, W_TENSION, W_B, W_Q, W_R = 0, 3, 4, 5, 8, 11
W_ROWS = 14


@njit(cache=True, error_model="numpy")
def lane_bend_gradients(q, w, root_dir, curved, clamped, s0, nl, n):
    # outputs: w rows W_B, W_Q (3 each, vertices 0 .. n, zero where nothing bends)
    """Bending gradients of every vertex of a lane group (forces.add_bend_forces). The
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
    for lane in range(nl):  # vertex 0: the clamp direction is t_{-1}, nothing before it
        c = bend_k[lane] if clamped else 0.0
        b0[lane] = b1[lane] = b2[lane] = 0.0
        q0[lane] = q1[lane] = q2[lane] = 0.0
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
            g = _bend_gradient(tx[lane], ty[lane], tz[lane], inv_l[lane], px, py, pz, 0.0,
                               dx, dy, dz, c)  # fmt: skip
            b0[lane], b1[lane], b2[lane] = g[0], g[1], g[2]
    for m in range((n - 1) * nl, (n + 1) * nl):
        b0[m] = b1[m] = b2[m] = 0.0
        q0[m] = q1[m] = q2[m] = 0.0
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
                g = _bend_gradient(tcx[m], tcy[m], tcz[m], ilc[m], tx[m], ty[m], tz[m],
                                   inv_l[m], dx, dy, dz, c)  # fmt: skip
                bc0[m], bc1[m], bc2[m], qc0[m], qc1[m], qc2[m] = g


@njit(cache=True, error_model="numpy")
def lane_kick_drift(q, w, gravity, h, nl, n, x):  # outputs: x (vertices 1 .. n-1)
    """v += h f / m; x += h v with f the force on vertex i summed in the order of
    integrate.strand_forces (stretch of segments i-1 and i, bending at i-1, i, i+1, then
    gravity, drag and damping); one loop per component."""
    # vertex i at m + nl; its segment and bending at m + nl, those of i-1 at m, i+1 at m + 2 nl
    mc = q[Q_MASS, nl:]
    wc = q[Q_INV_MASS, nl:]
    dc = q[Q_DAMPING, nl:]
    cc = q[Q_DRAG, nl:]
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
        ac = x[X_AIR + k, nl:]
        xc = x[X_POS + k, nl:]
        vc = x[X_VEL + k, nl:]
        for m in range((n - 1) * nl):
            u = vc[m]
            f = (0.0 - tension[m] * t[m]) + sc[m] * tc[m] - b[m] + bc[m] + qc[m] - qn[m]
            f += mc[m] * gk - cc[m] * (u - ac[m]) - dc[m] * u
            vc[m] = u + h * wc[m] * f
            xc[m] += h * vc[m]


@njit(cache=True)
def lane_bend_targets(q, w, root_frame, clamped, s0, nl, n):  # outputs: w rows W_R (3)
    """forces.transport_bend_targets lane by lane: world rest targets from the rest
    components (rows Q_BEND_REST) in the root frame transported along the current
    tangents (rows W_T)."""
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


@njit(cache=True, parallel=True)
def step_explicit(
    strand_offsets,
    groups,
    partition_group_offsets,
    lane_param,
    clamped,
    curved,
    gravity,
    air_vel,
    root_pos,
    root_frame,
    h,
    length_tolerance,
    finish,
    work,
    lane_state,
    flags,
    pos,
    vel,
    bad,
):  # outputs: work, lane_state, flags (scratch); pos, vel (state, in place); bad
    """Symplectic Euler: v += h M^-1 f(x, v); x += h v (the seed's scheme), strands in lane
    groups (sim.kernels.lanes; lane_param: the static rows Q_*).

    With ``finish`` each strand also gets the post-step stages in the same pass while it is
    in cache: length projection within length_tolerance (0: none) with the velocity taking
    the move / h, and the non-finite guard (bad[s] = 1). Returns the number flagged."""
    inv_h = 1.0 / h
    root_dir = root_frame[:, 0]
    for p in prange(len(partition_group_offsets) - 1):
        w = work[p]
        x = lane_state[p]
        fl = flags[p]
        for g in range(partition_group_offsets[p], partition_group_offsets[p + 1]):
            s0, nl, n, base = groups[g, 0], groups[g, 1], groups[g, 2], groups[g, 3]
            q = group_block(lane_param, Q_ROWS, base, n, nl)
            load_lanes(pos, strand_offsets, s0, nl, n, x, X_POS)
            load_lanes(vel, strand_offsets, s0, nl, n, x, X_VEL)
            load_lanes(air_vel, strand_offsets, s0, nl, n, x, X_AIR)
            lane_edges(q, x, nl, n, w, W_T)
            if curved:
                lane_bend_targets(q, w, root_frame, clamped, s0, nl, n)
            lane_bend_gradients(q, w, root_dir, curved, clamped, s0, nl, n)
            lane_kick_drift(q, w, gravity, h, nl, n, x)
            for lane in range(nl):  # roots: kinematic, at the end-of-step pose
                for k in range(3):
                    x[X_VEL + k, lane] = (root_pos[s0 + lane, k] - x[X_POS + k, lane]) / h
                    x[X_POS + k, lane] = root_pos[s0 + lane, k]
            if finish:
                finish_lanes(q, length_tolerance, inv_h, nl, n, x, fl)
                for lane in range(nl):
                    bad[s0 + lane] = fl[lane]
            store_lanes(x, X_POS, strand_offsets, s0, nl, n, pos)
            store_lanes(x, X_VEL, strand_offsets, s0, nl, n, vel)
    return np.count_nonzero(bad) if finish else 0


@njit(cache=True)
def _solve3_sym(s00, s01, s02, s11, s12, s22, r0, r1, r2):
    """Solve the symmetric 3x3 system S x = r by cofactors."""
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    det = s00 * c00 + s01 * c01 + s02 * c02
    if abs(det) < 1e-300:
        return 0.0, 0.0, 0.0
    c11 = s00 * s22 - s02 * s02
    c12 = s01 * s02 - s00 * s12
    c22 = s00 * s11 - s01 * s01
    inv = 1.0 / det
    x0 = (c00 * r0 + c01 * r1 + c02 * r2) * inv
    x1 = (c01 * r0 + c11 * r1 + c12 * r2) * inv
    x2 = (c02 * r0 + c12 * r1 + c22 * r2) * inv
    return x0, x1, x2


@njit(cache=True)
def _edge(pos, j):
    ex = pos[j + 1, 0] - pos[j, 0]
    ey = pos[j + 1, 1] - pos[j, 1]
    ez = pos[j + 1, 2] - pos[j, 2]
    n = math.sqrt(ex * ex + ey * ey + ez * ez)
    inv = 1.0 / n if n > 1e-30 else 0.0
    return ex * inv, ey * inv, ez * inv, inv


@njit(cache=True)
def _project_bend(pos, inv_mass, bend_target, root_dir, compliance, lam, a, i):
    # outputs: pos, lam
    """XPBD vector constraint C = t_i - t_{i-1} - r_i (3 rows) at vertex i.

    Gradients: dC/dx_{i+1} = P_i / l_i = B, dC/dx_{i-1} = P_{i-1} / l_{i-1} = A,
    dC/dx_i = -(A + B), with P = I - t t^T (all symmetric)."""
    tx, ty, tz, il = _edge(pos, i)
    if i == a:
        px, py, pz = root_dir[0], root_dir[1], root_dir[2]
        ip = 0.0
    else:
        px, py, pz, ip = _edge(pos, i - 1)
    cx = tx - px - bend_target[i, 0]
    cy = ty - py - bend_target[i, 1]
    cz = tz - pz - bend_target[i, 2]
    # B and A as symmetric 3x3 (upper triangle)
    b00 = (1.0 - tx * tx) * il
    b01 = -tx * ty * il
    b02 = -tx * tz * il
    b11 = (1.0 - ty * ty) * il
    b12 = -ty * tz * il
    b22 = (1.0 - tz * tz) * il
    a00 = (1.0 - px * px) * ip
    a01 = -px * py * ip
    a02 = -px * pz * ip
    a11 = (1.0 - py * py) * ip
    a12 = -py * pz * ip
    a22 = (1.0 - pz * pz) * ip
    wp = inv_mass[i - 1] if i > a else 0.0
    wi = inv_mass[i]
    wn = inv_mass[i + 1]
    # J_i = -(A + B)
    m00 = a00 + b00
    m01 = a01 + b01
    m02 = a02 + b02
    m11 = a11 + b11
    m12 = a12 + b12
    m22 = a22 + b22
    # S = wp A^2 + wi M^2 + wn B^2 + compliance I  (X^2 for symmetric X)
    s00 = wp * (a00 * a00 + a01 * a01 + a02 * a02) + wi * (m00 * m00 + m01 * m01 + m02 * m02)
    s00 += wn * (b00 * b00 + b01 * b01 + b02 * b02) + compliance
    s01 = wp * (a00 * a01 + a01 * a11 + a02 * a12) + wi * (m00 * m01 + m01 * m11 + m02 * m12)
    s01 += wn * (b00 * b01 + b01 * b11 + b02 * b12)
    s02 = wp * (a00 * a02 + a01 * a12 + a02 * a22) + wi * (m00 * m02 + m01 * m12 + m02 * m22)
    s02 += wn * (b00 * b02 + b01 * b12 + b02 * b22)
    s11 = wp * (a01 * a01 + a11 * a11 + a12 * a12) + wi * (m01 * m01 + m11 * m11 + m12 * m12)
    s11 += wn * (b01 * b01 + b11 * b11 + b12 * b12) + compliance
    s12 = wp * (a01 * a02 + a11 * a12 + a12 * a22) + wi * (m01 * m02 + m11 * m12 + m12 * m22)
    s12 += wn * (b01 * b02 + b11 * b12 + b12 * b22)
    s22 = wp * (a02 * a02 + a12 * a12 + a22 * a22) + wi * (m02 * m02 + m12 * m12 + m22 * m22)
    s22 += wn * (b02 * b02 + b12 * b12 + b22 * b22) + compliance
    # E = c/2 psi^2 (see forces.angle_factor): stiffer by psi / sin(psi) at a large kink
    compliance /= angle_factor(math.sqrt(cx * cx + cy * cy + cz * cz))
    r0 = -cx - compliance * lam[i, 0]
    r1 = -cy - compliance * lam[i, 1]
    r2 = -cz - compliance * lam[i, 2]
    d0, d1, d2 = _solve3_sym(s00, s01, s02, s11, s12, s22, r0, r1, r2)
    lam[i, 0] += d0
    lam[i, 1] += d1
    lam[i, 2] += d2
    # dx_j = w_j J_j dlam
    if wp > 0.0:
        pos[i - 1, 0] += wp * (a00 * d0 + a01 * d1 + a02 * d2)
        pos[i - 1, 1] += wp * (a01 * d0 + a11 * d1 + a12 * d2)
        pos[i - 1, 2] += wp * (a02 * d0 + a12 * d1 + a22 * d2)
    if wi > 0.0:
        pos[i, 0] -= wi * (m00 * d0 + m01 * d1 + m02 * d2)
        pos[i, 1] -= wi * (m01 * d0 + m11 * d1 + m12 * d2)
        pos[i, 2] -= wi * (m02 * d0 + m12 * d1 + m22 * d2)
    if wn > 0.0:
        pos[i + 1, 0] += wn * (b00 * d0 + b01 * d1 + b02 * d2)
        pos[i + 1, 1] += wn * (b01 * d0 + b11 * d1 + b12 * d2)
        pos[i + 1, 2] += wn * (b02 * d0 + b12 * d1 + b22 * d2)


@njit(cache=True)
def _solve_stretch_direct(
    pos, inv_mass, rest_length, stretch_k, inv_h2, a, b, tangent, length, lam, diag, upper, rhs
):  # outputs: pos, lam; scratch tangent, length, diag, upper, rhs (strand a..b-1)
    """All stretch constraints of a strand at once: one Newton step of the XPBD system
    (J M^-1 J^T + alpha~) dlam = -C - alpha~ lam, tridiagonal for a chain (neighbours
    couple through their shared vertex: -w_{j+1} t_j . t_{j+1}), solved by the Thomas
    algorithm. Gauss-Seidel needs O(n) sweeps to pass a tension along a strand; this
    needs one."""
    if b - 1 - a <= 0:
        return
    compute_edges(pos, a, b, tangent, length)
    for j in range(a, b - 1):
        alpha = inv_h2 / stretch_k[j]
        diag[j] = inv_mass[j] + inv_mass[j + 1] + alpha
        rhs[j] = -(length[j] - rest_length[j]) - alpha * lam[j]
        if j + 1 < b - 1:
            upper[j] = -inv_mass[j + 1] * (
                tangent[j, 0] * tangent[j + 1, 0]
                + tangent[j, 1] * tangent[j + 1, 1]
                + tangent[j, 2] * tangent[j + 1, 2]
            )
    # Thomas: forward elimination (symmetric tridiagonal), then back substitution
    for j in range(a + 1, b - 1):
        w = upper[j - 1] / diag[j - 1]
        diag[j] -= w * upper[j - 1]
        rhs[j] -= w * rhs[j - 1]
    rhs[b - 2] /= diag[b - 2]
    for j in range(b - 3, a - 1, -1):
        rhs[j] = (rhs[j] - upper[j] * rhs[j + 1]) / diag[j]
    for j in range(a, b - 1):
        d = rhs[j]
        lam[j] += d
        wa = inv_mass[j]
        wb = inv_mass[j + 1]
        for k in range(3):
            pos[j, k] -= wa * d * tangent[j, k]
            pos[j + 1, k] += wb * d * tangent[j, k]


@njit(cache=True, parallel=True)
def step_pbd(
    strand_offsets,
    partition_strand_offsets,
    mass,
    inv_mass,
    rest_length,
    stretch_k,
    bend_k,
    bend_rest,
    damping,
    drag,
    clamped,
    curved,
    gravity,
    air_vel,
    root_pos,
    root_frame,
    h,
    iterations,
    length_tolerance,
    finish,
    tangent,
    length,
    bend_target,
    pos_prev,
    lam_stretch,
    lam_bend,
    diag,
    upper,
    rhs,
    pos,
    vel,
    bad,
):  # outputs: scratch (tangent .. rhs); pos, vel (state, in place); bad
    """XPBD (Macklin, Mueller, Chentanez 2016): predict with gravity and (implicit) drag,
    then per iteration a direct (tridiagonal) solve of the stretch constraints and a
    Gauss-Seidel sweep over the bending constraints from root to tip, with compliances
    L/EA and l_vor/EI; v = (x - x_prev) / h. ``finish``: as step_explicit."""
    inv_h2 = 1.0 / (h * h)
    count = 0
    for p in prange(len(partition_strand_offsets) - 1):
        for s in range(partition_strand_offsets[p], partition_strand_offsets[p + 1]):
            a = strand_offsets[s]
            b = strand_offsets[s + 1]
            if curved:
                compute_edges(pos, a, b, tangent, length)
                transport_bend_targets(
                    tangent, bend_rest, root_frame[s], clamped, a, b, bend_target
                )
            for i in range(a, b):
                m = mass[i]
                cd = drag[i]
                den = m + h * (cd + damping[i])
                for k in range(3):
                    pos_prev[i, k] = pos[i, k]
                    if i > a:
                        vel[i, k] = (
                            m * vel[i, k] + h * (m * gravity[k] + cd * air_vel[i, k])
                        ) / den
                        pos[i, k] += h * vel[i, k]
                    else:
                        pos[i, k] = root_pos[s, k]
            for j in range(a, b):
                lam_stretch[j] = 0.0
                lam_bend[j, 0] = 0.0
                lam_bend[j, 1] = 0.0
                lam_bend[j, 2] = 0.0
            first_bend = a if clamped else a + 1
            for _ in range(iterations):
                _solve_stretch_direct(
                    pos, inv_mass, rest_length, stretch_k, inv_h2, a, b, tangent, length,
                    lam_stretch, diag, upper, rhs,
                )  # fmt: skip
                for j in range(a, b - 1):
                    if j >= first_bend and bend_k[j] > 0.0:
                        _project_bend(
                            pos, inv_mass, bend_target, root_frame[s, 0], inv_h2 / bend_k[j],
                            lam_bend, a, j,
                        )  # fmt: skip
            for i in range(a, b):
                for k in range(3):
                    vel[i, k] = (pos[i, k] - pos_prev[i, k]) / h
            if finish:
                count += finish_strand(rest_length, length_tolerance, h, a, b, pos, vel, bad, s)
    return count
