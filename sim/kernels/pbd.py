"""Position-based steps solved directly: XPBD's implicit problem by Newton iterations,
each one a block-pentadiagonal solve of the whole strand.

XPBD (Macklin, Mueller, Chentanez 2016) takes the positions that minimise
1/2 |x - x~|^2_M + h^2 U(x), U the rod's stretch and bending energy with compliances
L/EA and l_vor/EI, x~ the prediction; it iterates Gauss-Seidel sweeps over the
constraints, which pass a bending moment along a strand about one segment an iteration,
so a stiff rod needs as many iterations as it has segments (docs/ACCURACY.md, "pbd's
direct solve"). Deul, Kugelstadt, Weiler & Bender ("Direct Position-Based Solver for
Stiff Rods", 2018) solve a rod's constraints together instead, as one banded system per
iteration in linear time. Every constraint here has a compliance, so the same Newton
step is taken in the vertices (the primal form, 3 unknowns a vertex where the dual has
4): an iteration is

    (M + h C + h^2 K) dv = h f(x_k, v_k) - M (v_k - v_n),   v_k += dv,  x_k += h dv

from the prediction x_0 = x_n + h v_n, v_0 = v_n, with K the Gauss-Newton stiffness of
sim.kernels.implicit (stretch with its transverse term where stretched, bending c J^T J)
and C drag and damping; f has gravity, so the fixed point is backward Euler's,
M (v - v_n) = h f(x_n + h v, v), and at rest the rod's equilibrium whatever the
iteration count. The system is the implicit step's (lane_assemble), linearised where the
vertices are rather than at the step's start.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sim.kernels.forces import lane_bend_gradients, lane_bend_targets, lane_forces
from sim.kernels.implicit import (
    C_R,
    W_IMPLICIT_ROWS,
    _ci,
    _slot,
    lane_assemble,
    lane_bend_terms,
    lane_block_cholesky,
    lane_segment_terms,
)
from sim.kernels.lanes import Q_MASS, Q_REST, X_POS, X_VEL, lane_edges, make_lane_stepper

__all__ = ["W_PBD_ROWS", "step_pbd"]

# the velocity at the step's start (3 rows), past the implicit step's rows
W_VN = W_IMPLICIT_ROWS
W_PBD_ROWS = W_IMPLICIT_ROWS + 3


@njit(cache=True, nogil=True, error_model="numpy")
def lane_pbd_start(root_pos, h, s0, nl, n, w, x):  # outputs: w (W_VN), x
    """Keep v_n; the roots to their end-of-step pose with its velocity, the free vertices
    to the prediction x_n + h v_n (gravity is in the force)."""
    for k in range(3):
        vk = x[X_VEL + k]
        xk = x[X_POS + k]
        vn = w[W_VN + k]
        for lane in range(nl):
            vk[lane] = (root_pos[s0 + lane, k] - xk[lane]) / h
            xk[lane] = root_pos[s0 + lane, k]
        for m in range(n * nl):
            vn[m] = vk[m]
        for m in range(nl, n * nl):
            xk[m] += h * vk[m]


@njit(cache=True, nogil=True, error_model="numpy")
def lane_pbd_update(q, h, nl, n, w, x, chol, ok):  # outputs: x; returns the largest move / L
    """Add M (v_n - v_k) to the right-hand side, solve, and take the Newton step
    (lanes whose system is not positive definite keep their iterate). Returns the
    largest move of a vertex, h |dv|, over its segment's rest length."""
    mass = q[Q_MASS]
    rest = q[Q_REST]
    unl = np.uint64(nl)
    for i in range(1, n):
        base = _slot(i + 1)
        c0 = np.uint64(i) * unl
        for lane in range(unl):
            c = c0 + lane
            for k in range(3):
                chol[_ci(base, C_R + k, lane)] += mass[c] * (w[W_VN + k, c] - x[X_VEL + k, c])
    lane_block_cholesky(nl, n, chol, ok)
    worst = 0.0
    for i in range(1, n):
        base = _slot(i + 1)
        c0 = np.uint64(i) * unl
        for lane in range(unl):
            c = c0 + lane
            if not ok[lane]:
                continue
            d0 = chol[_ci(base, C_R, lane)]
            d1 = chol[_ci(base, C_R + 1, lane)]
            d2 = chol[_ci(base, C_R + 2, lane)]
            x[X_VEL, c] += d0
            x[X_VEL + 1, c] += d1
            x[X_VEL + 2, c] += d2
            x[X_POS, c] += h * d0
            x[X_POS + 1, c] += h * d1
            x[X_POS + 2, c] += h * d2
            move = h * np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / rest[c - unl]
            worst = max(worst, move)
    return worst


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _pbd_lanes(
    params, p, q, w, x, s0, nl, n, step
):  # outputs: w, x, chol[p], solved[p], residual[p]
    """One position-based step of a lane group (make_lane_stepper's step_lanes)."""
    (h, gravity, root_pos, root_frame, root_dir, clamped, curved, iterations, chol, solved,
     residual) = params  # fmt: skip
    ch = chol[p]
    ok = solved[p]
    if curved:  # rest targets in frames of the step's start, held during the step
        lane_edges(q, x, nl, n, w)
        lane_bend_targets(q, w, root_frame, clamped, s0, nl, n)
    lane_pbd_start(root_pos, h, s0, nl, n, w, x)
    worst = 0.0
    for _ in range(iterations):
        lane_edges(q, x, nl, n, w)
        lane_bend_gradients(q, w, root_dir, curved, clamped, s0, nl, n)
        lane_forces(q, w, gravity, nl, n, x)
        lane_segment_terms(q, h, nl, n, w, x, False)
        lane_bend_terms(nl, n, w, x, False)
        lane_assemble(q, h, nl, n, w, ch)
        worst = lane_pbd_update(q, h, nl, n, w, x, ch, ok)
    residual[p] = max(residual[p], worst)
    failed = 0
    for lane in range(nl):
        failed += 1 - ok[lane]
    return 1.0 / h, failed


_step_pbd = make_lane_stepper(_pbd_lanes)


@njit(cache=True, nogil=True, error_model="numpy")
def step_pbd(
    strand_offsets, groups, partition_group_offsets, lane_param, clamped, curved, gravity,
    air_vel, root_pos, root_frame, h, steps, iterations, length_tolerance, finish, work,
    lane_state, flags, failures, chol, solved, residual, pos, vel, exact_pos, bad,
):  # fmt: skip  # outputs: work .. failures, chol, solved (scratch); residual (P,); pos, vel, exact_pos (state); bad
    """``iterations`` Newton iterations a step of XPBD's implicit problem (the module's
    docstring), each solved directly per strand, strands in lane groups
    (sim.kernels.lanes); ``steps``, ``finish``: as integrate.step_explicit. residual[p]
    becomes the largest move of a vertex in the last iteration of a step, over its
    segment's rest length, in partition p (at most what it was: the caller zeroes it).
    Returns the strands flagged; failures[p]: lanes of p whose system was not positive
    definite in the last iteration of their last step."""
    params = (
        h, gravity, root_pos, root_frame, root_frame[:, 0], clamped, curved, iterations,
        chol, solved, residual,
    )  # fmt: skip
    return _step_pbd(
        params, strand_offsets, groups, partition_group_offsets, lane_param, steps,
        length_tolerance, finish, work, lane_state, flags, air_vel, pos, vel, exact_pos,
        False, False, np.empty((0, 3)), np.empty((0, 3)), bad, failures,  # no history
    )  # fmt: skip
