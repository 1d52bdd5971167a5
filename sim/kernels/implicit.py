"""Linearly implicit backward Euler or BDF2 with a per-strand block-pentadiagonal solve.

One Newton step of backward Euler (Baraff & Witkin 1998, eq. 6-7):
    (M + h C + h^2 K) dv = h f(x, v) - h^2 K v~,   x+ = x + h (v + dv)
with K = -df/dx made positive semi-definite (stretch: the transverse term clamped at
l < L; bending: the Gauss-Newton term c J^T J) and C = -df/dv (drag + damping, diagonal).
v~ is v with each kinematic root's end-of-step velocity. Bending couples vertices two
apart, so A is block-pentadiagonal in 3x3 blocks over the free vertices of a strand
(a band of half-width 8 scalar rows), factored by block Cholesky in float64. Cost per
strand is linear in its vertex count. Then ``iterations`` Newton steps of a projection
(lane_project_stretch) take out the lengthening that one linearised step gives
a rotating segment.

BDF2 (order 2) is the same system with 2h/3 for h about a start extrapolated from the
state one step back (step_implicit): second order in time where backward Euler is first,
for the same solve (docs/ACCURACY.md, "Reading the chart": BDF2).

Strands run in lane groups (sim.kernels.lanes): the forces and the per-segment and
per-bend terms of K are flat vector loops; assembly, factorisation and the two
substitutions are sweeps along the strand with the lanes innermost. A lane's blocks live
in a slot per vertex of a per-group scratch (``chol``) at compile-time row offsets, so
the vectoriser sees the rows of one slot apart.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim.kernels.forces import (
    W_BEND_EFF,
    W_F,
    W_FORCE_ROWS,
    lane_bend_gradients,
    lane_bend_targets,
    lane_forces,
)
from sim.kernels.lanes import (
    Q_DAMPING,
    Q_DRAG,
    Q_INV_MASS,
    Q_MASS,
    Q_REST,
    Q_STRETCH,
    SWEEP_LANES,
    W_COMMON,
    W_LEN,
    W_T,
    X_POS,
    X_PREV,
    X_ROWS,
    X_VEL,
    X_VPREV,
    lane_edges,
    make_lane_stepper,
)

__all__ = [
    "C_D",
    "C_E",
    "C_F",
    "C_R",
    "C_ROWS",
    "W_IMPLICIT_ROWS",
    "X_IMPLICIT_ROWS",
    "lane_assemble",
    "lane_block_cholesky",
    "step_implicit",
]

# float64 work rows of the implicit step after the force rows: per segment the stretch
# stiffness block S = k [t t^T + g (I - t t^T)] (6, lower triangle row by row), its
# matrix-free K v~ term y (3) and the projector P / l^2 (6); per bending vertex
# AB = (P_{i-1} / l_{i-1}^2)(P_i / l_i^2) l_{i-1} l_i (9, row-major) and the two halves of
# its J^T J v~ term (3 + 3)
W_S, W_Y, W_P2 = W_FORCE_ROWS, W_FORCE_ROWS + 6, W_FORCE_ROWS + 9
W_AB, W_BW, W_AW = W_FORCE_ROWS + 15, W_FORCE_ROWS + 24, W_FORCE_ROWS + 27
W_IMPLICIT_ROWS = W_FORCE_ROWS + 30

# rows of a vertex slot of the block scratch: the diagonal block (6, lower triangle row
# by row; its Cholesky factor in place), the blocks to vertex i-1 and i-2 (9 each,
# row-major; their factors in place), the right-hand side (3; then the solution), the
# factor's inverse diagonal (3). Slot s holds vertex s - 1; slots 0, 1 (before the first
# free vertex) and n + 1, n + 2 (past the tip) are padding: identity and zeros.
C_D, C_E, C_F, C_R, C_INV = 0, 6, 15, 24, 27
C_ROWS = 30

# rows of the implicit step's lane state after the shared ones: the velocity before the
# step (lanes.X_VPREV: BDF2's history, with X_PREV), the step's xh and vh (3 each)
X_HAT, X_VHAT = X_VPREV + 3, X_VPREV + 6
X_IMPLICIT_ROWS = X_ROWS + 9


# the stretch solve's float64 work rows (lane_solve_stretch): the tridiagonal system
# (diagonal, upper, right-hand side); the implicit step's projection: targets (1 row) and
# float64 positions (3), within the implicit work rows (W_COMMON on: the force rows'
# place, free again once the step's solve is done)
W_DIAG, W_UPPER, W_RHS = W_COMMON, W_COMMON + 1, W_COMMON + 2
W_TARGET, W_PROJ = W_COMMON + 3, W_COMMON + 4
assert W_PROJ + 3 <= W_IMPLICIT_ROWS  # the projection's rows lie in the implicit work rows


@njit(cache=True, nogil=True, error_model="numpy")
def lane_solve_stretch(q, rest, nl, n, w, x):  # outputs: x, w (scratch)
    """All stretch constraints |e_j| = rest_j of each strand at once: one Newton step of
    J M^-1 J^T dlam = -C, tridiagonal for a chain (neighbours couple through their
    shared vertex: -w_{j+1} t_j . t_{j+1}), solved by the Thomas algorithm, lane by lane.
    Gauss-Seidel needs O(n) sweeps to pass a tension along a strand; this needs one."""
    if n < 2:
        return
    lane_edges(q, x, nl, n, w)
    inv_mass = q[Q_INV_MASS]
    wn = inv_mass[nl:]
    tx = w[W_T]
    ty = w[W_T + 1]
    tz = w[W_T + 2]
    txn = tx[nl:]
    tyn = ty[nl:]
    tzn = tz[nl:]
    length = w[W_LEN]
    diag = w[W_DIAG]
    upper = w[W_UPPER]
    rhs = w[W_RHS]
    for m in range((n - 1) * nl):
        diag[m] = inv_mass[m] + wn[m]
        rhs[m] = rest[m] - length[m]
    for m in range((n - 2) * nl):
        upper[m] = -wn[m] * (tx[m] * txn[m] + ty[m] * tyn[m] + tz[m] * tzn[m])
    # Thomas: forward elimination (symmetric tridiagonal), each pivot replaced by its
    # inverse once it is final (one division a row), then back substitution
    unl = np.uint64(nl)  # unsigned lane indices: no wraparound select in the inner loops
    for j in range(1, n - 1):
        c0 = np.uint64(j) * unl
        for lane in range(unl):
            c = c0 + lane
            p = c - unl
            ip = 1.0 / diag[p]
            diag[p] = ip
            f = upper[p] * ip
            diag[c] -= f * upper[p]
            rhs[c] -= f * rhs[p]
    c0 = np.uint64(n - 2) * unl
    for lane in range(unl):
        ip = 1.0 / diag[c0 + lane]
        diag[c0 + lane] = ip
        rhs[c0 + lane] *= ip
    for j in range(n - 3, -1, -1):
        c0 = np.uint64(j) * unl
        for lane in range(unl):
            c = c0 + lane
            rhs[c] = (rhs[c] - upper[c] * rhs[c + unl]) * diag[c]
    # x_j -= w_j d_j t_j after x_j += w_j d_{j-1} t_{j-1} (the order of a sweep over j)
    for k in range(3):
        t = w[W_T + k]
        xk = x[X_POS + k]
        xc = xk[nl:]
        for m in range((n - 1) * nl):
            xc[m] += wn[m] * rhs[m] * t[m]
        for m in range((n - 1) * nl):
            xk[m] -= inv_mass[m] * rhs[m] * t[m]


@njit(cache=True, nogil=True, error_model="numpy")
def lane_project_stretch(q, inv_h, iterations, nl, n, w, x):  # outputs: x, w (scratch)
    """The implicit step's projection of the stretch it did not mean (after Goldenthal et
    al. 2007's fast projection): one linearised step moves a rotating segment along its
    old tangent t, so the new edge e is longer than the length the step gave it, t . e,
    by |e_perp|^2 / 2l; the next step's stiff spring takes that out together with the
    kinetic energy it carries, and released hair lags far behind (docs/ACCURACY.md,
    "Reading the chart": the implicit step's stretch projection).
    ``iterations`` Newton steps of the constraints |e| = t . e (at least half the rest
    length; mass-weighted, all of a strand at once: lane_solve_stretch) move the
    vertices back, and v += (x - x_stepped) / h. Motion along the tangents is left as
    the step made it, so the stretch spring's own dynamics are untouched. The moves are
    made on a copy of the positions (w rows W_PROJ), and the velocity takes them from
    there. Needs the tangents of the step's start in w rows W_T. Returns the constraint
    residual left, the largest | |e| - t . e | over the rest length (0 without
    iterations)."""
    if iterations < 1:
        return 0.0
    rest = q[Q_REST]
    target = w[W_TARGET]
    y = w[W_PROJ - X_POS :]  # float64 positions at rows X_POS .. X_POS + 2, as in x
    tx = w[W_T]
    ty = w[W_T + 1]
    tz = w[W_T + 2]
    for k in range(3):
        for m in range(n * nl):
            y[X_POS + k, m] = x[X_POS + k, m]
    y0 = y[X_POS]
    y1 = y[X_POS + 1]
    y2 = y[X_POS + 2]
    for m in range((n - 1) * nl):
        along = tx[m] * (y0[m + nl] - y0[m])
        along += ty[m] * (y1[m + nl] - y1[m]) + tz[m] * (y2[m + nl] - y2[m])
        target[m] = max(along, 0.5 * rest[m])
    for _ in range(iterations):
        lane_solve_stretch(q, target, nl, n, w, y)
    worst = 0.0  # the constraint residual left: the largest |l - t . e| / L
    for m in range((n - 1) * nl):
        e0 = y0[m + nl] - y0[m]
        e1 = y1[m + nl] - y1[m]
        e2 = y2[m + nl] - y2[m]
        worst = max(worst, abs(math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) - target[m]) / rest[m])
    for k in range(3):
        for m in range(n * nl):
            x[X_VEL + k, m] += (y[X_POS + k, m] - x[X_POS + k, m]) * inv_h
            x[X_POS + k, m] = y[X_POS + k, m]
    return worst


@njit(cache=True, nogil=True, error_model="numpy")
def _ci(base, row, lane):
    """Index of a slot's row for one lane (base: the slot's first index, unsigned)."""
    return base + np.uint64(row * SWEEP_LANES) + lane


@njit(cache=True, nogil=True, error_model="numpy")
def _slot(s):
    return np.uint64(s * C_ROWS * SWEEP_LANES)


@njit(cache=True, nogil=True, error_model="numpy")
def lane_segment_terms(q, h, nl, n, w, x, with_v):  # outputs: w rows W_S, W_Y, W_P2 (0 .. n-1)
    """Per segment j: S_j (g = max(0, 1 - L/l)), y_j = S_j (v~_{j+1} - v~_j) (zero
    unless ``with_v``: a system linearised where the vertices are, pbd's) and
    P_j / l_j^2 (lengths floored at 1e-30); row n-1 zero."""
    stretch_k = q[Q_STRETCH]
    rest = q[Q_REST]
    length = w[W_LEN]
    tx = w[W_T]
    ty = w[W_T + 1]
    tz = w[W_T + 2]
    v0 = x[X_VEL]
    v1 = x[X_VEL + 1]
    v2 = x[X_VEL + 2]
    u0 = v0[nl:]
    u1 = v1[nl:]
    u2 = v2[nl:]
    s00, s10, s11 = w[W_S], w[W_S + 1], w[W_S + 2]
    s20, s21, s22 = w[W_S + 3], w[W_S + 4], w[W_S + 5]
    y0, y1, y2 = w[W_Y], w[W_Y + 1], w[W_Y + 2]
    for m in range((n - 1) * nl):
        t0, t1, t2 = tx[m], ty[m], tz[m]
        l = length[m]
        k = stretch_k[m]
        g = 1.0 - rest[m] / l if l > rest[m] else 0.0
        kg = k * g
        # k g (I - t t^T) + k t t^T
        s00[m] = (1.0 - t0 * t0) * kg + k * t0 * t0
        s10[m] = -t0 * t1 * kg + k * t0 * t1
        s11[m] = (1.0 - t1 * t1) * kg + k * t1 * t1
        s20[m] = -t0 * t2 * kg + k * t0 * t2
        s21[m] = -t1 * t2 * kg + k * t1 * t2
        s22[m] = (1.0 - t2 * t2) * kg + k * t2 * t2
        d0 = u0[m] - v0[m]
        d1 = u1[m] - v1[m]
        d2 = u2[m] - v2[m]
        td = t0 * d0 + t1 * d1 + t2 * d2
        y0[m] = k * (td * t0 + g * (d0 - td * t0))
        y1[m] = k * (td * t1 + g * (d1 - td * t1))
        y2[m] = k * (td * t2 + g * (d2 - td * t2))
    if not with_v:  # a separate pass: the loop above stays one vector loop
        for m in range((n - 1) * nl):
            y0[m] = y1[m] = y2[m] = 0.0
    p00, p10, p11 = w[W_P2], w[W_P2 + 1], w[W_P2 + 2]
    p20, p21, p22 = w[W_P2 + 3], w[W_P2 + 4], w[W_P2 + 5]
    for m in range((n - 1) * nl):
        t0, t1, t2 = tx[m], ty[m], tz[m]
        il = 1.0 / max(length[m], 1e-30)
        il2 = il * il
        p00[m] = (1.0 - t0 * t0) * il2
        p10[m] = -t0 * t1 * il2
        p11[m] = (1.0 - t1 * t1) * il2
        p20[m] = -t0 * t2 * il2
        p21[m] = -t1 * t2 * il2
        p22[m] = (1.0 - t2 * t2) * il2
    for m in range((n - 1) * nl, n * nl):
        for r in range(6):
            w[W_S + r, m] = 0.0
            w[W_P2 + r, m] = 0.0
        for r in range(3):
            w[W_Y + r, m] = 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def _project(t0, t1, t2, inv_l, x0, x1, x2):
    """(I - t t^T) x / l."""
    d = t0 * x0 + t1 * x1 + t2 * x2
    return (x0 - d * t0) * inv_l, (x1 - d * t1) * inv_l, (x2 - d * t2) * inv_l


@njit(cache=True, nogil=True, error_model="numpy")
def lane_bend_terms(nl, n, w, x, with_v):  # outputs: w rows W_AB, W_BW, W_AW (0 .. n)
    """Per bending vertex i (Gauss-Newton c J^T J with J_{i-1} = A = P_{i-1} / l_{i-1},
    J_{i+1} = B = P_i / l_i, J_i = -(A + B); A A = P_{i-1} / l_{i-1}^2 as P is a
    projector, so the only product is A B): AB, and B w, A w with w = J v~ = B (v~_{i+1} -
    v~_i) + A (v~_{i-1} - v~_i) (zero unless ``with_v``). The root (vertex 0) has A = 0:
    AB = 0, A w = 0."""
    length = w[W_LEN]
    tx = w[W_T]
    ty = w[W_T + 1]
    tz = w[W_T + 2]
    v0 = x[X_VEL]
    v1 = x[X_VEL + 1]
    v2 = x[X_VEL + 2]
    for r in range(9):
        for m in range(nl):
            w[W_AB + r, m] = 0.0
    for r in range(3):
        for m in range(nl):
            w[W_AW + r, m] = 0.0
    for lane in range(nl):  # vertex 0: w = B e only
        if not with_v:
            w[W_BW, lane] = w[W_BW + 1, lane] = w[W_BW + 2, lane] = 0.0
            continue
        il = 1.0 / max(length[lane], 1e-30)
        e0 = v0[nl + lane] - v0[lane]
        e1 = v1[nl + lane] - v1[lane]
        e2 = v2[nl + lane] - v2[lane]
        t0, t1, t2 = tx[lane], ty[lane], tz[lane]
        g0, g1, g2 = _project(t0, t1, t2, il, e0, e1, e2)
        w[W_BW, lane], w[W_BW + 1, lane], w[W_BW + 2, lane] = _project(t0, t1, t2, il, g0, g1, g2)
    for m in range((n - 1) * nl, (n + 1) * nl):
        for r in range(9):
            w[W_AB + r, m] = 0.0
        for r in range(3):
            w[W_BW + r, m] = 0.0
            w[W_AW + r, m] = 0.0
    if n < 3:
        return
    # vertices 1 .. n-2 at m + nl: segment i at m + nl, segment i-1 at m
    for ra in range(3):  # AB row ra: sum_g AA[ra, g] BB[g, cb], times l_{i-1} l_i
        for cb in range(3):
            out = w[W_AB + 3 * ra + cb, nl:]
            a0 = w[W_P2 + _lo(ra, 0)]
            a1 = w[W_P2 + _lo(ra, 1)]
            a2 = w[W_P2 + _lo(ra, 2)]
            b0 = w[W_P2 + _lo(0, cb), nl:]
            b1 = w[W_P2 + _lo(1, cb), nl:]
            b2 = w[W_P2 + _lo(2, cb), nl:]
            lc = length[nl:]
            for m in range((n - 2) * nl):
                lab = max(length[m], 1e-30) * max(lc[m], 1e-30)
                out[m] = (a0[m] * b0[m] + a1[m] * b1[m] + a2[m] * b2[m]) * lab
    if not with_v:
        for r in range(3):
            for m in range(nl, (n - 1) * nl):
                w[W_BW + r, m] = 0.0
                w[W_AW + r, m] = 0.0
        return
    tcx = tx[nl:]
    tcy = ty[nl:]
    tcz = tz[nl:]
    lc = length[nl:]
    c0 = v0[nl:]
    c1 = v1[nl:]
    c2 = v2[nl:]
    n0 = v0[2 * nl :]
    n1 = v1[2 * nl :]
    n2 = v2[2 * nl :]
    bw0, bw1, bw2 = w[W_BW, nl:], w[W_BW + 1, nl:], w[W_BW + 2, nl:]
    aw0, aw1, aw2 = w[W_AW, nl:], w[W_AW + 1, nl:], w[W_AW + 2, nl:]
    for m in range((n - 2) * nl):
        tb0, tb1, tb2 = tcx[m], tcy[m], tcz[m]
        ta0, ta1, ta2 = tx[m], ty[m], tz[m]
        ilb = 1.0 / max(lc[m], 1e-30)
        ila = 1.0 / max(length[m], 1e-30)
        g0, g1, g2 = _project(tb0, tb1, tb2, ilb, n0[m] - c0[m], n1[m] - c1[m], n2[m] - c2[m])
        u0, u1, u2 = _project(ta0, ta1, ta2, ila, v0[m] - c0[m], v1[m] - c1[m], v2[m] - c2[m])
        g0 += u0
        g1 += u1
        g2 += u2
        bw0[m], bw1[m], bw2[m] = _project(tb0, tb1, tb2, ilb, g0, g1, g2)
        aw0[m], aw1[m], aw2[m] = _project(ta0, ta1, ta2, ila, g0, g1, g2)


@njit(cache=True, nogil=True, error_model="numpy")
def _lo(r, c):
    """Row of entry (r, c) of a symmetric 3x3 stored as its lower triangle row by row."""
    if r < c:
        r, c = c, r
    return r * (r + 1) // 2 + c


@njit(cache=True, nogil=True, error_model="numpy")
def lane_assemble(q, h, nl, n, w, chol):  # outputs: chol (vertex slots 2 .. n)
    """The blocks of A = M + h C + h^2 K to the free vertices i = 1 .. n-1 (blocks to the
    kinematic root left out) and the right-hand side h f - h^2 K v~, gathered per vertex:

        A_ii     = (m + h (c_d + c_m)) I + h^2 (S_{i-1} + S_i) + c_{i-1} B_{i-1}B_{i-1}
                   + c_i (A_iA_i + A_iB_i + B_iA_i + B_iB_i) + c_{i+1} A_{i+1}A_{i+1}
        A_i,i-1  = -h^2 S_{i-1} - c_{i-1} (B_{i-1}A_{i-1} + B_{i-1}B_{i-1}) - c_i (A_iA_i + B_iA_i)
        A_i,i-2  = c_{i-1} B_{i-1}A_{i-1}
        r_i      = h f_i - h^2 (y_{i-1} - y_i) - c_{i-1} B_{i-1}w_{i-1} + c_i (B_iw_i + A_iw_i)
                   - c_{i+1} A_{i+1}w_{i+1}

    with c = h^2 x bending stiffness x angle factor, B_jB_j = P_j / l_j^2,
    A_jA_j = P_{j-1} / l_{j-1}^2 and B_jA_j = (A_jB_j)^T."""
    mass = q[Q_MASS]
    drag = q[Q_DRAG]
    damping = q[Q_DAMPING]
    ceff = w[W_BEND_EFF]
    h2 = h * h
    unl = np.uint64(nl)  # unsigned lane indices: no wraparound select in the inner loops
    for i in range(1, n):
        base = _slot(i + 1)
        c0 = np.uint64(i) * unl
        far = i > 2  # A_i,i-2 reaches a free vertex
        near = i > 1  # A_i,i-1 reaches a free vertex
        for lane in range(unl):
            c = c0 + lane
            p = c - unl
            cp = ceff[p] * h2
            cc = ceff[c] * h2
            cn = ceff[c + unl] * h2
            dg = mass[c] + h * (drag[c] + damping[c])
            for r in range(6):
                ra = 0 if r == 0 else (1 if r < 3 else 2)
                cb = r - ra * (ra + 1) // 2
                sp = w[W_S + r, p]
                sc = w[W_S + r, c]
                pp = w[W_P2 + r, p]
                pc = w[W_P2 + r, c]
                ab = w[W_AB + 3 * ra + cb, c] + w[W_AB + 3 * cb + ra, c]
                v = h2 * (sp + sc) + cp * pp + cc * (pp + ab + pc) + cn * pc
                chol[_ci(base, C_D + r, lane)] = v + dg if ra == cb else v
            for ra in range(3):
                for cb in range(3):
                    pp = w[W_P2 + _lo(ra, cb), p]
                    bap = w[W_AB + 3 * cb + ra, p]  # (A_{i-1}B_{i-1})^T
                    bac = w[W_AB + 3 * cb + ra, c]
                    e = -h2 * w[W_S + _lo(ra, cb), p] - cp * (bap + pp) - cc * (pp + bac)
                    chol[_ci(base, C_E + 3 * ra + cb, lane)] = e if near else 0.0
                    chol[_ci(base, C_F + 3 * ra + cb, lane)] = cp * bap if far else 0.0
            for k in range(3):
                r = h * w[W_F + k, c] - h2 * (w[W_Y + k, p] - w[W_Y + k, c])
                r += cc * (w[W_BW + k, c] + w[W_AW + k, c])
                r -= cp * w[W_BW + k, p] + cn * w[W_AW + k, c + unl]
                chol[_ci(base, C_R + k, lane)] = r


@njit(cache=True, nogil=True, error_model="numpy")
def _lower_solve(l00, l10, l11, l20, l21, l22, i00, i11, i22, b0, b1, b2):
    """x with L x = b for lower-triangular L (inverse diagonal given)."""
    x0 = b0 * i00
    x1 = (b1 - l10 * x0) * i11
    x2 = (b2 - l20 * x0 - l21 * x1) * i22
    return x0, x1, x2


@njit(cache=True, nogil=True, error_model="numpy")
def _upper_solve(l00, l10, l11, l20, l21, l22, i00, i11, i22, b0, b1, b2):
    """x with L^T x = b for lower-triangular L (inverse diagonal given)."""
    x2 = b2 * i22
    x1 = (b1 - l21 * x2) * i11
    x0 = (b0 - l10 * x1 - l20 * x2) * i00
    return x0, x1, x2


@njit(cache=True, nogil=True, error_model="numpy")
def _factor(chol, base, lane):
    """The lower triangle, inverse diagonal of a vertex's diagonal factor."""
    return (
        chol[_ci(base, C_D, lane)], chol[_ci(base, C_D + 1, lane)],
        chol[_ci(base, C_D + 2, lane)], chol[_ci(base, C_D + 3, lane)],
        chol[_ci(base, C_D + 4, lane)], chol[_ci(base, C_D + 5, lane)],
        chol[_ci(base, C_INV, lane)], chol[_ci(base, C_INV + 1, lane)],
        chol[_ci(base, C_INV + 2, lane)],
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def lane_block_cholesky(nl, n, chol, ok):  # outputs: chol (factors, solution), ok (nl,)
    """Solve the block-pentadiagonal system of every lane in place (lane_assemble's
    layout, slots 2 .. n; this sets the padding slots): block Cholesky L L^T row by row
    with the forward substitution, then the backward substitution; the solution replaces
    the right-hand side. ok[lane] = 0 where a pivot was not positive and finite (the
    system is not positive definite)."""
    unl = np.uint64(nl)
    for s in (0, 1, n + 1, n + 2):  # padding: identity factors, zero blocks and solution
        base = _slot(s)
        for lane in range(SWEEP_LANES):
            ul = np.uint64(lane)
            for r in range(C_ROWS):
                chol[_ci(base, r, ul)] = 0.0
            for r in (C_D, C_D + 2, C_D + 5, C_INV, C_INV + 1, C_INV + 2):
                chol[_ci(base, r, ul)] = 1.0
    for lane in range(unl):
        ok[lane] = 1
    for i in range(1, n):
        base = _slot(i + 1)
        b1 = _slot(i)  # vertex i-1
        b2 = _slot(i - 1)  # vertex i-2
        for lane in range(unl):
            f1 = _factor(chol, b1, lane)
            f2 = _factor(chol, b2, lane)
            # L_i,i-2 = A_i,i-2 L_{i-2}^-T and L_i,i-1 = (A_i,i-1 - L_i,i-2 L_{i-1,i-2}^T)
            # L_{i-1}^-T, row by row
            l2 = _rows3(chol, base, C_F, lane)
            r20 = _lower_solve(
                f2[0], f2[1], f2[2], f2[3], f2[4], f2[5], f2[6], f2[7], f2[8], l2[0], l2[1], l2[2]
            )
            r21 = _lower_solve(
                f2[0], f2[1], f2[2], f2[3], f2[4], f2[5], f2[6], f2[7], f2[8], l2[3], l2[4], l2[5]
            )
            r22 = _lower_solve(
                f2[0], f2[1], f2[2], f2[3], f2[4], f2[5], f2[6], f2[7], f2[8], l2[6], l2[7], l2[8]
            )
            e = _rows3(chol, base, C_E, lane)
            m1 = _rows3(chol, b1, C_E, lane)  # L_{i-1,i-2}
            r10 = _lower_solve(
                f1[0],
                f1[1],
                f1[2],
                f1[3],
                f1[4],
                f1[5],
                f1[6],
                f1[7],
                f1[8],
                e[0] - (r20[0] * m1[0] + r20[1] * m1[1] + r20[2] * m1[2]),
                e[1] - (r20[0] * m1[3] + r20[1] * m1[4] + r20[2] * m1[5]),
                e[2] - (r20[0] * m1[6] + r20[1] * m1[7] + r20[2] * m1[8]),
            )
            r11 = _lower_solve(
                f1[0],
                f1[1],
                f1[2],
                f1[3],
                f1[4],
                f1[5],
                f1[6],
                f1[7],
                f1[8],
                e[3] - (r21[0] * m1[0] + r21[1] * m1[1] + r21[2] * m1[2]),
                e[4] - (r21[0] * m1[3] + r21[1] * m1[4] + r21[2] * m1[5]),
                e[5] - (r21[0] * m1[6] + r21[1] * m1[7] + r21[2] * m1[8]),
            )
            r12 = _lower_solve(
                f1[0],
                f1[1],
                f1[2],
                f1[3],
                f1[4],
                f1[5],
                f1[6],
                f1[7],
                f1[8],
                e[6] - (r22[0] * m1[0] + r22[1] * m1[1] + r22[2] * m1[2]),
                e[7] - (r22[0] * m1[3] + r22[1] * m1[4] + r22[2] * m1[5]),
                e[8] - (r22[0] * m1[6] + r22[1] * m1[7] + r22[2] * m1[8]),
            )
            # A_ii - L_i,i-2 L_i,i-2^T - L_i,i-1 L_i,i-1^T, then its Cholesky factor
            g00 = chol[_ci(base, C_D, lane)] - _dot3(r20, r20) - _dot3(r10, r10)
            g10 = chol[_ci(base, C_D + 1, lane)] - _dot3(r21, r20) - _dot3(r11, r10)
            g11 = chol[_ci(base, C_D + 2, lane)] - _dot3(r21, r21) - _dot3(r11, r11)
            g20 = chol[_ci(base, C_D + 3, lane)] - _dot3(r22, r20) - _dot3(r12, r10)
            g21 = chol[_ci(base, C_D + 4, lane)] - _dot3(r22, r21) - _dot3(r12, r11)
            g22 = chol[_ci(base, C_D + 5, lane)] - _dot3(r22, r22) - _dot3(r12, r12)
            l00 = math.sqrt(g00)
            i00 = 1.0 / l00
            l10 = g10 * i00
            l20 = g20 * i00
            d11 = g11 - l10 * l10
            l11 = math.sqrt(d11)
            i11 = 1.0 / l11
            l21 = (g21 - l20 * l10) * i11
            d22 = g22 - l20 * l20 - l21 * l21
            l22 = math.sqrt(d22)
            i22 = 1.0 / l22
            # a pivot that is not positive and finite (nan compares false): not definite
            ok[lane] &= (g00 > 0.0) & (g00 < math.inf) & (d11 > 0.0) & (d11 < math.inf)
            ok[lane] &= (d22 > 0.0) & (d22 < math.inf)
            # forward substitution: z_i = L_ii^-1 (r_i - L_i,i-2 z_{i-2} - L_i,i-1 z_{i-1})
            z2 = _rows1(chol, b2, C_R, lane)
            z1 = _rows1(chol, b1, C_R, lane)
            y0 = chol[_ci(base, C_R, lane)] - _dot3(r20, z2) - _dot3(r10, z1)
            y1 = chol[_ci(base, C_R + 1, lane)] - _dot3(r21, z2) - _dot3(r11, z1)
            y2 = chol[_ci(base, C_R + 2, lane)] - _dot3(r22, z2) - _dot3(r12, z1)
            z = _lower_solve(l00, l10, l11, l20, l21, l22, i00, i11, i22, y0, y1, y2)
            chol[_ci(base, C_D, lane)] = l00
            chol[_ci(base, C_D + 1, lane)] = l10
            chol[_ci(base, C_D + 2, lane)] = l11
            chol[_ci(base, C_D + 3, lane)] = l20
            chol[_ci(base, C_D + 4, lane)] = l21
            chol[_ci(base, C_D + 5, lane)] = l22
            chol[_ci(base, C_INV, lane)] = i00
            chol[_ci(base, C_INV + 1, lane)] = i11
            chol[_ci(base, C_INV + 2, lane)] = i22
            _put3(chol, base, C_F, lane, r20)
            _put3(chol, base, C_F + 3, lane, r21)
            _put3(chol, base, C_F + 6, lane, r22)
            _put3(chol, base, C_E, lane, r10)
            _put3(chol, base, C_E + 3, lane, r11)
            _put3(chol, base, C_E + 6, lane, r12)
            _put3(chol, base, C_R, lane, z)
    # backward substitution: x_i = L_ii^-T (z_i - L_{i+1,i}^T x_{i+1} - L_{i+2,i}^T x_{i+2})
    for i in range(n - 1, 0, -1):
        base = _slot(i + 1)
        n1 = _slot(i + 2)
        n2 = _slot(i + 3)
        for lane in range(unl):
            e1 = _rows3(chol, n1, C_E, lane)  # L_{i+1,i}
            f2 = _rows3(chol, n2, C_F, lane)  # L_{i+2,i}
            x1 = _rows1(chol, n1, C_R, lane)
            x2 = _rows1(chol, n2, C_R, lane)
            b0 = chol[_ci(base, C_R, lane)]
            b0 -= e1[0] * x1[0] + e1[3] * x1[1] + e1[6] * x1[2]
            b0 -= f2[0] * x2[0] + f2[3] * x2[1] + f2[6] * x2[2]
            b1 = chol[_ci(base, C_R + 1, lane)]
            b1 -= e1[1] * x1[0] + e1[4] * x1[1] + e1[7] * x1[2]
            b1 -= f2[1] * x2[0] + f2[4] * x2[1] + f2[7] * x2[2]
            b2 = chol[_ci(base, C_R + 2, lane)]
            b2 -= e1[2] * x1[0] + e1[5] * x1[1] + e1[8] * x1[2]
            b2 -= f2[2] * x2[0] + f2[5] * x2[1] + f2[8] * x2[2]
            f = _factor(chol, base, lane)
            _put3(
                chol, base, C_R, lane,
                _upper_solve(f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8], b0, b1, b2),
            )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, nogil=True, error_model="numpy")
def _rows1(chol, base, row, lane):
    return (
        chol[_ci(base, row, lane)], chol[_ci(base, row + 1, lane)],
        chol[_ci(base, row + 2, lane)],
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def _rows3(chol, base, row, lane):
    return (
        chol[_ci(base, row, lane)], chol[_ci(base, row + 1, lane)],
        chol[_ci(base, row + 2, lane)], chol[_ci(base, row + 3, lane)],
        chol[_ci(base, row + 4, lane)], chol[_ci(base, row + 5, lane)],
        chol[_ci(base, row + 6, lane)], chol[_ci(base, row + 7, lane)],
        chol[_ci(base, row + 8, lane)],
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def _put3(chol, base, row, lane, v):  # outputs: chol
    chol[_ci(base, row, lane)] = v[0]
    chol[_ci(base, row + 1, lane)] = v[1]
    chol[_ci(base, row + 2, lane)] = v[2]


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _implicit_lanes(params, p, q, w, x, s0, nl, n, step):  # outputs: w, x, chol[p], solved[p]
    """One linearly implicit step of a lane group (make_lane_stepper's step_lanes): see
    step_implicit."""
    (h, gravity, root_pos, root_frame, root_dir, clamped, curved, iterations, order,
     history, chol, solved, residual) = params  # fmt: skip
    ch = chol[p]
    ok = solved[p]
    bdf = order == 2 and (history or step > 0)
    b = 2.0 * h / 3.0 if bdf else h
    inv_b = 1.0 / b
    if order == 2:  # xh, vh; the history moves on one step
        for k in range(3):
            for m in range(n * nl):
                xn = x[X_POS + k, m]
                vn = x[X_VEL + k, m]
                xh, vh = xn, vn
                if bdf:
                    xh = (4.0 * xn - x[X_PREV + k, m]) / 3.0
                    vh = (4.0 * vn - x[X_VPREV + k, m]) / 3.0
                x[X_HAT + k, m] = xh
                x[X_VHAT + k, m] = vh
                x[X_PREV + k, m] = xn
                x[X_VPREV + k, m] = vn
                x[X_VEL + k, m] = vh
    lane_edges(q, x, nl, n, w)
    if curved:
        lane_bend_targets(q, w, root_frame, clamped, s0, nl, n)
    lane_bend_gradients(q, w, root_dir, curved, clamped, s0, nl, n)
    lane_forces(q, w, gravity, nl, n, x)
    if bdf:  # v~ of the free vertices
        for k in range(3):
            for m in range(nl, n * nl):
                x[X_VEL + k, m] += (x[X_HAT + k, m] - x[X_POS + k, m]) * inv_b
    for lane in range(nl):  # v~: the root moves to its end-of-step pose
        for k in range(3):
            x[X_VEL + k, lane] = (root_pos[s0 + lane, k] - x[X_POS + k, lane]) * inv_b
    lane_segment_terms(q, b, nl, n, w, x, True)
    lane_bend_terms(nl, n, w, x, True)
    lane_assemble(q, b, nl, n, w, ch)
    lane_block_cholesky(nl, n, ch, ok)
    if order == 2:  # the free vertices start from xh, vh (backward Euler's: x, v)
        for k in range(3):
            for m in range(nl, n * nl):
                x[X_VEL + k, m] = x[X_VHAT + k, m]
                x[X_POS + k, m] = x[X_HAT + k, m]
    unl = np.uint64(nl)
    for i in range(1, n):  # v+ = vh + dv, x+ = xh + b v+
        sb = _slot(i + 1)
        c0 = np.uint64(i) * unl
        for lane in range(unl):
            c = c0 + lane
            for k in range(3):
                if ok[lane]:
                    x[X_VEL + k, c] += ch[_ci(sb, C_R + k, lane)]
                x[X_POS + k, c] += b * x[X_VEL + k, c]
    failed = 0
    for lane in range(nl):
        failed += 1 - ok[lane]
        for k in range(3):
            x[X_POS + k, lane] = root_pos[s0 + lane, k]
            if bdf:  # the root's velocity as BDF2 has it (its move / h at rest)
                x[X_VEL + k, lane] = (root_pos[s0 + lane, k] - x[X_HAT + k, lane]) * inv_b
    left = lane_project_stretch(q, inv_b, iterations, nl, n, w, x)
    residual[p] = max(residual[p], left)
    return inv_b, failed


_step_implicit = make_lane_stepper(_implicit_lanes)


@njit(cache=True, nogil=True, error_model="numpy")
def step_implicit(
    strand_offsets, groups, partition_group_offsets, lane_param, clamped, curved, gravity,
    air_vel, root_pos, root_frame, h, steps, iterations, length_tolerance, finish, work,
    lane_state, flags, chol, solved, failures, residual, pos, vel, exact_pos, bad, order,
    history, prev_pos, prev_vel,
):  # fmt: skip  # outputs: work .. failures (scratch, failures (P,) per partition); pos, vel, exact_pos; bad; prev_*
    """Linearly implicit steps of every strand, in lane groups: backward Euler
    (``order`` 1) or BDF2 (``order`` 2, from the second step on; ``history``: prev_pos,
    prev_vel hold the state one step of h before pos, vel, so the first step is BDF2 too;
    they are left holding the state before the last step). A strand whose system is not
    positive definite keeps vh (counted in failures).
    ``iterations``: Newton steps of the stretch projection per step (0: none);
    residual[p] becomes the largest stretch residual they leave in partition p (at most
    what it was: the caller zeroes it). ``steps``, ``finish``: as
    integrate.step_explicit. Returns (failures, flagged strands).

    Both schemes are x+ = xh + b v+, M (v+ - vh) = b f(x+, v+), linearised at the step's
    start x: backward Euler xh = x, vh = v, b = h; BDF2 xh = (4 x - x-) / 3,
    vh = (4 v - v-) / 3, b = 2 h / 3. With v~ = (xh + b vh - x) / b (the predicted move
    over b; the kinematic root's is its end-of-step move) the system is the one
    lane_assemble builds with b for h, (M + b C + b^2 K) (v+ - vh) = b f(x, vh) - b^2 K v~."""
    params = (
        h, gravity, root_pos, root_frame, root_frame[:, 0], clamped, curved, iterations,
        order, history, chol, solved, residual,
    )  # fmt: skip
    flagged = _step_implicit(
        params, strand_offsets, groups, partition_group_offsets, lane_param, steps,
        length_tolerance, finish, work, lane_state, flags, air_vel, pos, vel, exact_pos,
        order == 2 and history, order == 2, prev_pos, prev_vel, bad, failures,
    )  # fmt: skip
    return failures.sum(), flagged
