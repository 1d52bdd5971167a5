"""What every solver shares: the per-step inputs and the scratch it owns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.model import Model
from sim.state import State

__all__ = ["Solver", "StepInputs"]


@dataclass(eq=False)
class StepInputs:
    """Inputs of one solver step, derived from Control by the Simulation."""

    gravity: np.ndarray  # [m/s^2] (3,) float64
    air_vel: np.ndarray  # [m/s] (V, 3) model dtype
    root_pos: np.ndarray  # [m] (S, 3) float64, roots at the end of the step
    root_frame: np.ndarray  # (S, 3, 3) float64, rows: direction, u1, u2


class Solver:
    """A solver is bound to one model (and owns its scratch); step() advances a State."""

    name = "base"

    def __init__(self, model: Model) -> None:
        self.model = model
        V = model.vertex_count
        dt = model.dtype
        self.tangent = np.zeros((V, 3), dtype=dt)
        self.length = np.zeros(V, dtype=dt)
        self.bend_target = np.zeros((V, 3), dtype=dt)

    def step(self, state: State, inputs: StepInputs, dt: float) -> None:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget solver memory carried between steps (after a reset of the state)."""

    def _common(self) -> dict:
        m = self.model
        return dict(
            strand_offsets=m.strand_offsets,
            partition_strand_offsets=m.partition_strand_offsets,
            mass=m.vertex_mass,
            inv_mass=m.vertex_inv_mass,
            rest_length=m.segment_rest_length,
            stretch_k=m.segment_stretch_k,
            bend_k=m.vertex_bend_k,
            bend_rest=m.vertex_bend_rest,
            damping=m.vertex_damping,
            drag=m.vertex_drag,
            clamped=m.clamped,
            curved=m.has_rest_curvature,
        )
