"""Position-based dynamics: XPBD with stretch and bending constraints."""

from __future__ import annotations

import numpy as np

from sim.kernels.integrate import T_ROWS, W_PBD_ROWS, step_pbd
from sim.kernels.lanes import SWEEP_LANES, X_ROWS
from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.state import State

__all__ = ["SolverPbd"]


class SolverPbd(Solver):
    name = "pbd"

    def __init__(self, model: Model, *, iterations: int = 4) -> None:
        super().__init__(model)
        self.iterations = iterations
        self._lanes(work_rows=W_PBD_ROWS, state_rows=X_ROWS, lanes=SWEEP_LANES)
        self.bend_scratch = np.zeros((model.partition_count, T_ROWS * SWEEP_LANES))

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
        return step_pbd(
            **self._lane_args(state, inputs, dt, length_tolerance, bad, steps),
            iterations=int(self.iterations),
            bend_scratch=self.bend_scratch,
        )
