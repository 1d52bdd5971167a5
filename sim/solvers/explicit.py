"""The seed's explicit scheme: symplectic Euler."""

from __future__ import annotations

import numpy as np

from sim.kernels.forces import W_FORCE_ROWS
from sim.kernels.integrate import step_explicit
from sim.kernels.lanes import X_ROWS
from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.state import State

__all__ = ["SolverExplicit"]


class SolverExplicit(Solver):
    name = "explicit"

    def __init__(self, model: Model) -> None:
        super().__init__(model)
        self._lanes(work_rows=W_FORCE_ROWS, state_rows=X_ROWS)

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
        return step_explicit(
            **self._lane_args(state, inputs, dt, length_tolerance, bad, steps),
        )
