"""Linearly implicit backward Euler (order 1) or BDF2 (order 2) with a per-strand
block-pentadiagonal Cholesky solve, then a fast projection of the stretch constraints.
BDF2 keeps the state one step back (its history) in the State it advances
(State.history_*; State.forget() drops it), and a call whose dt is not the history's
starts with a backward Euler step."""

from __future__ import annotations

import numpy as np

from sim.kernels.implicit import C_ROWS, W_IMPLICIT_ROWS, X_IMPLICIT_ROWS, step_implicit
from sim.kernels.lanes import SWEEP_LANES
from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.state import State

__all__ = ["SolverImplicit"]


class SolverImplicit(Solver):
    name = "implicit"

    def __init__(self, model: Model, *, iterations: int = 4, order: int = 1) -> None:
        super().__init__(model)
        if order not in (1, 2):
            raise ValueError(f"implicit order must be 1 (backward Euler) or 2 (BDF2), got {order}")
        self.iterations = iterations
        self.order = order
        self._lanes(work_rows=W_IMPLICIT_ROWS, state_rows=X_IMPLICIT_ROWS, lanes=SWEEP_LANES)
        P = model.partition_count
        slots = model.max_strand_vertices + 3
        self.chol = np.zeros((P, slots * C_ROWS * SWEEP_LANES))
        self.solved = np.zeros((P, SWEEP_LANES), dtype=np.uint8)
        self.partition_residual = np.zeros(P)

    def step(
        self,
        state: State,
        inputs: StepInputs,
        dt: float,
        *,
        length_tolerance: float = 0.0,
        bad: np.ndarray | None = None,
        steps: int = 1,
    ) -> int:
        if self.order == 2 and state.history_pos.shape != state.vertex_pos.shape:
            state.history_pos = np.zeros((len(state.vertex_pos), 3))
            state.history_vel = np.zeros((len(state.vertex_pos), 3))
            state.history_dt = 0.0
        self.partition_residual[:] = 0.0
        failures, flagged = step_implicit(
            **self._lane_args(state, inputs, dt, length_tolerance, bad, steps),
            iterations=int(self.iterations),
            chol=self.chol,
            solved=self.solved,
            residual=self.partition_residual,
            order=self.order,
            history=state.history_dt == dt,
            prev_pos=state.history_pos,
            prev_vel=state.history_vel,
        )
        self.failures += failures
        if self.iterations > 0:
            self.residual = float(self.partition_residual.max(initial=0.0))
        state.history_dt = dt if self.order == 2 else 0.0
        return flagged
