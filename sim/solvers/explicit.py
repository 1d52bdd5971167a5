"""The seed's explicit scheme: symplectic Euler."""

from __future__ import annotations

import numpy as np

from sim.kernels.integrate import step_explicit
from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.state import State

__all__ = ["SolverExplicit"]


class SolverExplicit(Solver):
    name = "explicit"

    def __init__(self, model: Model) -> None:
        super().__init__(model)
        self.force = np.zeros((model.vertex_count, 3), dtype=model.dtype)

    def step(self, state: State, inputs: StepInputs, dt: float) -> None:
        step_explicit(
            **self._common(),
            gravity=inputs.gravity,
            air_vel=inputs.air_vel,
            root_pos=inputs.root_pos,
            root_frame=inputs.root_frame,
            h=float(dt),
            tangent=self.tangent,
            length=self.length,
            bend_target=self.bend_target,
            force=self.force,
            pos=state.vertex_pos,
            vel=state.vertex_vel,
        )
