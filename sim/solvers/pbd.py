"""Position-based dynamics: XPBD's implicit problem, each iteration a direct solve of
every strand's stretch and bending together (sim.kernels.pbd)."""

from __future__ import annotations

import numpy as np

from sim.kernels.implicit import C_ROWS
from sim.kernels.lanes import SWEEP_LANES, X_ROWS
from sim.kernels.pbd import W_PBD_ROWS, step_pbd
from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.state import State

__all__ = ["SolverPbd"]


class SolverPbd(Solver):
    name = "pbd"

    def __init__(self, model: Model, *, iterations: int = 2) -> None:
        super().__init__(model)
        self.iterations = iterations
        self._lanes(work_rows=W_PBD_ROWS, state_rows=X_ROWS, lanes=SWEEP_LANES)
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
        self.partition_residual[:] = 0.0
        flagged = step_pbd(
            **self._lane_args(state, inputs, dt, length_tolerance, bad, steps),
            iterations=int(self.iterations),
            chol=self.chol,
            solved=self.solved,
            residual=self.partition_residual,
        )
        self.residual = float(self.partition_residual.max(initial=0.0))
        self.failures += int(self.partition_failures.sum())  # they keep their iterate
        return flagged
