"""Linearly implicit backward Euler (order 1) or BDF2 (order 2) with a per-strand
block-pentadiagonal Cholesky solve, then a fast projection of the stretch constraints.
BDF2 keeps the state one step back (its history): reset() forgets it, and a call whose
dt is not the history's starts with a backward Euler step."""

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
        V = model.vertex_count if order == 2 else 0
        self.prev_pos = np.zeros((V, 3))  # BDF2's history: the state one step before
        self.prev_vel = np.zeros((V, 3))
        self._history_dt = 0.0  # the step the history is for (0: none)
        P = model.partition_count
        slots = model.max_strand_vertices + 3
        self.chol = np.zeros((P, slots * C_ROWS * SWEEP_LANES))
        self.solved = np.zeros((P, SWEEP_LANES), dtype=np.uint8)
        self.partition_failures = np.zeros(P, dtype=np.int64)
        self.failures = 0  # strands whose system was not positive definite (kept explicit)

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
        failures, flagged = step_implicit(
            **self._lane_args(state, inputs, dt, length_tolerance, bad, steps),
            iterations=int(self.iterations),
            chol=self.chol,
            solved=self.solved,
            failures=self.partition_failures,
            order=self.order,
            history=self._history_dt == dt,
            prev_pos=self.prev_pos,
            prev_vel=self.prev_vel,
        )
        self.failures += failures
        self._history_dt = dt if self.order == 2 else 0.0
        return flagged

    def reset(self) -> None:
        super().reset()
        self._history_dt = 0.0

    def history(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        if not self._history_dt:
            return None
        return self._history_dt, self.prev_pos, self.prev_vel

    def set_history(self, dt: float, pos: np.ndarray, vel: np.ndarray, a: int, b: int) -> None:
        if self.order != 2:
            raise ValueError("implicit with order 1 keeps no history between steps")
        self.prev_pos[a:b] = pos
        self.prev_vel[a:b] = vel
        self._history_dt = float(dt)
