"""Linearly implicit backward Euler with a per-strand block-pentadiagonal Cholesky solve,
then a fast projection of the stretch constraints."""

from __future__ import annotations

import numpy as np

from sim.kernels.implicit import C_ROWS, W_IMPLICIT_ROWS, step_implicit
from sim.kernels.lanes import SWEEP_LANES, X_ROWS
from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.state import State

__all__ = ["SolverImplicit"]


class SolverImplicit(Solver):
    name = "implicit"

    def __init__(self, model: Model, *, iterations: int = 4) -> None:
        super().__init__(model)
        self.iterations = iterations
        self._lanes(work_rows=W_IMPLICIT_ROWS, state_rows=X_ROWS, lanes=SWEEP_LANES)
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
        )
        self.failures += failures
        return flagged
