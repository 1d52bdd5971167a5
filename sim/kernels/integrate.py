"""Symplectic Euler: the explicit step.

Every stepper loops ``prange`` over partitions and serially over the strands of a
partition, so results do not depend on the thread count. Roots (vertex a of each strand)
are kinematic: they are placed at ``root_pos`` (the pose at the end of the step) with the
matching velocity.
"""

from __future__ import annotations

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
    X_POS,
    X_VEL,
    lane_edges,
    make_lane_stepper,
)

__all__ = ["step_explicit"]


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
