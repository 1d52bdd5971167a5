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
    ) -> int:
        m = self.model
        return step_pbd(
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
            iterations=int(self.iterations),
            length_tolerance=float(length_tolerance),
            finish=bad is not None,
            work=self.lane_work,
            lane_state=self.lane_state,
            flags=self.lane_flags,
            bend_scratch=self.bend_scratch,
            pos=state.vertex_pos,
            vel=state.vertex_vel,
            bad=self._no_flags if bad is None else bad,
        )
