"""State: the dynamic data, advanced by the solvers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["State"]


@dataclass(eq=False)
class State:
    vertex_pos: np.ndarray  # [m] (V, 3) world frame
    vertex_vel: np.ndarray  # [m/s] (V, 3)
    time: float = 0.0  # [s] simulated
    base_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [m] (3,)
    base_quat: np.ndarray = field(  # (4,) w, x, y, z, world-from-base
        default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0])
    )

    def copy(self) -> State:
        return State(
            self.vertex_pos.copy(),
            self.vertex_vel.copy(),
            self.time,
            self.base_pos.copy(),
            self.base_quat.copy(),
        )
