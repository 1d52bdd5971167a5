"""Control: the inputs of a step, changed only between steps through Simulation's queue."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Control", "quat_slerp", "quat_to_matrix"]


@dataclass(eq=False)
class Control:
    gravity: np.ndarray  # [m/s^2] (3,)
    wind_velocity: np.ndarray  # [m/s] (3,)
    turbulence: float = 0.0  # [0..1]
    base_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [m] target pose
    base_quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    base_scripted: bool = False  # the scene's motion script drives the base pose
    paused: bool = False


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """World-from-local rotation (3, 3) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions, u in [0, 1] (shortest arc)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    a = np.arccos(d)
    return (np.sin((1 - u) * a) * q0 + np.sin(u * a) * q1) / np.sin(a)
