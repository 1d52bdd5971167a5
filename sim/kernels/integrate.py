"""Symplectic Euler, and the stretch projection of the implicit step.

Every stepper loops ``prange`` over partitions and serially over the strands of a
partition, so results do not depend on the thread count. Roots (vertex a of each strand)
are kinematic: they are placed at ``root_pos`` (the pose at the end of the step) with the
matching velocity.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim.kernels.forces import (
    W_F,
    lane_bend_gradients,
    lane_bend_targets,
    lane_forces,
)
from sim.kernels.lanes import (
    Q_INV_MASS,
    Q_REST,
    W_COMMON,
    W_LEN,
    W_T,
    X_POS,
    X_VEL,
    lane_edges,
    make_lane_stepper,
)

__all__ = ["W_PROJ", "lane_project_stretch", "lane_solve_stretch", "step_explicit"]


@njit(cache=True, nogil=True, error_model="numpy")
def lane_kick_drift(q, w, h, nl, n, x):  # outputs: x (vertices 1 .. n-1)
    """v += h f / m; x += h v (with v as stored)."""
    wc = q[Q_INV_MASS, nl:]
    for k in range(3):
        fc = w[W_F + k, nl:]
        xc = x[X_POS + k, nl:]
        vc = x[X_VEL + k, nl:]
        for m in range((n - 1) * nl):
            vc[m] = vc[m] + h * wc[m] * fc[m]
            xc[m] += h * vc[m]


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _explicit_lanes(params, p, q, w, x, s0, nl, n, step):  # outputs: w, x
    """One symplectic Euler step of a lane group (make_lane_stepper's step_lanes)."""
    h, inv_h, gravity, root_pos, root_frame, root_dir, clamped, curved = params
    lane_edges(q, x, nl, n, w)
    if curved:
        lane_bend_targets(q, w, root_frame, clamped, s0, nl, n)
    lane_bend_gradients(q, w, root_dir, curved, clamped, s0, nl, n)
    lane_forces(q, w, gravity, nl, n, x)
    lane_kick_drift(q, w, h, nl, n, x)
    for lane in range(nl):  # roots: kinematic, at the end-of-step pose
        for k in range(3):
            x[X_VEL + k, lane] = (root_pos[s0 + lane, k] - x[X_POS + k, lane]) / h
            x[X_POS + k, lane] = root_pos[s0 + lane, k]
    return inv_h, 0


_step_explicit = make_lane_stepper(_explicit_lanes)


@njit(cache=True, nogil=True, error_model="numpy")
def step_explicit(
    strand_offsets, groups, partition_group_offsets, lane_param, clamped, curved, gravity,
    air_vel, root_pos, root_frame, h, steps, length_tolerance, finish, work, lane_state,
    flags, failures, pos, vel, exact_pos, bad,
):  # fmt: skip  # outputs: work, lane_state, flags, failures (scratch); pos, vel, exact_pos (state); bad
    """Symplectic Euler: v += h M^-1 f(x, v); x += h v (the seed's scheme), strands in lane
    groups (sim.kernels.lanes; lane_param: the static rows Q_*).

    ``steps`` steps of h run on each group while it is in cache, the roots held at
    root_pos (a resting base; steps > 1 only with ``finish``). With ``finish`` each strand
    also gets the post-step stages of every step in the same pass: length projection within
    length_tolerance (0: none) with the velocity taking the move / h, and the non-finite
    guard (bad[s] = 1 if any step flagged it). Returns the number flagged."""
    params = (h, 1.0 / h, gravity, root_pos, root_frame, root_frame[:, 0], clamped, curved)
    return _step_explicit(
        params, strand_offsets, groups, partition_group_offsets, lane_param, steps,
        length_tolerance, finish, work, lane_state, flags, air_vel, pos, vel, exact_pos,
        False, False, np.empty((0, 3)), np.empty((0, 3)), bad, failures,  # no history
    )  # fmt: skip


# the stretch solve's float64 work rows (lane_solve_stretch): the tridiagonal system
# (diagonal, upper, right-hand side); the implicit step's projection: targets (1 row) and
# float64 positions (3); the implicit work rows reach past them
W_DIAG, W_UPPER, W_RHS = W_COMMON, W_COMMON + 1, W_COMMON + 2
W_TARGET, W_PROJ = W_COMMON + 3, W_COMMON + 4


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
