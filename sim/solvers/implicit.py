"""Linearly implicit backward Euler with a per-strand banded Cholesky solve."""

from __future__ import annotations

import numpy as np

from sim.kernels.implicit import BAND, step_implicit
from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.state import State

__all__ = ["SolverImplicit"]


class SolverImplicit(Solver):
    name = "implicit"

    def __init__(self, model: Model) -> None:
        super().__init__(model)
        V, P = model.vertex_count, model.partition_count
        rows = 3 * max(model.max_strand_vertices - 1, 1)
        self.force = np.zeros((V, 3), dtype=model.dtype)
        self.vel_tilde = np.zeros((V, 3), dtype=model.dtype)
        self.band = np.zeros((P, rows, BAND + 1))
        self.rhs = np.zeros((P, rows))
        self.blocks = np.zeros((P, 6, 3, 3))
        self.failures = 0  # strands whose system was not positive definite (kept explicit)

    def step(
        self,
        state: State,
        inputs: StepInputs,
        dt: float,
        *,
        length_tolerance: float = 0.0,
        bad: np.ndarray | None = None,
    ) -> int:
        failures, flagged = step_implicit(
            **self._common(),
            gravity=inputs.gravity,
            air_vel=inputs.air_vel,
            root_pos=inputs.root_pos,
            root_frame=inputs.root_frame,
            h=float(dt),
            length_tolerance=float(length_tolerance),
            finish=bad is not None,
            tangent=self.tangent,
            length=self.length,
            bend_target=self.bend_target,
            force=self.force,
            vel_tilde=self.vel_tilde,
            band=self.band,
            rhs=self.rhs,
            blocks=self.blocks,
            pos=state.vertex_pos,
            vel=state.vertex_vel,
            bad=self._no_flags if bad is None else bad,
        )
        self.failures += failures
        return flagged
