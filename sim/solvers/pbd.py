"""Position-based dynamics: XPBD with stretch and bending constraints."""

from __future__ import annotations

import numpy as np

from sim.kernels.integrate import step_pbd
from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.state import State

__all__ = ["SolverPbd"]


class SolverPbd(Solver):
    name = "pbd"

    def __init__(self, model: Model, *, iterations: int = 4) -> None:
        super().__init__(model)
        V = model.vertex_count
        self.iterations = iterations
        self.pos_prev = np.zeros((V, 3), dtype=model.dtype)
        self.lam_stretch = np.zeros(V)
        self.lam_bend = np.zeros((V, 3))
        self.diag = np.zeros(V)
        self.upper = np.zeros(V)
        self.rhs = np.zeros(V)

    def step(
        self,
        state: State,
        inputs: StepInputs,
        dt: float,
        *,
        length_tolerance: float = 0.0,
        bad: np.ndarray | None = None,
    ) -> int:
        return step_pbd(
            **self._common(),
            gravity=inputs.gravity,
            air_vel=inputs.air_vel,
            root_pos=inputs.root_pos,
            root_frame=inputs.root_frame,
            h=float(dt),
            length_tolerance=float(length_tolerance),
            finish=bad is not None,
            iterations=int(self.iterations),
            tangent=self.tangent,
            length=self.length,
            bend_target=self.bend_target,
            pos_prev=self.pos_prev,
            lam_stretch=self.lam_stretch,
            lam_bend=self.lam_bend,
            diag=self.diag,
            upper=self.upper,
            rhs=self.rhs,
            pos=state.vertex_pos,
            vel=state.vertex_vel,
            bad=self._no_flags if bad is None else bad,
        )
