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
    ) -> int:
        m = self.model
        return step_explicit(
            strand_offsets=m.strand_offsets,
            groups=self.groups,
            partition_group_offsets=self.partition_groups,
            lane_param=self.lane_param,
            clamped=m.clamped,
            curved=m.has_rest_curvature,
            gravity=inputs.gravity,
            air_vel=inputs.air_vel,
            root_pos=inputs.root_pos,
            root_frame=inputs.root_frame,
            h=float(dt),
            length_tolerance=float(length_tolerance),
            finish=bad is not None,
            work=self.lane_work,
            lane_state=self.lane_state,
            flags=self.lane_flags,
            pos=state.vertex_pos,
            vel=state.vertex_vel,
            bad=self._no_flags if bad is None else bad,
        )
