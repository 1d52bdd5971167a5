"""NumPy twin of sim.followers.interpolate_followers (slow, float64, written apart).

The guide's frame is carried along the strand by rotating it with an explicit 3 x 3
matrix (the axis-angle rotation taking one tangent into the next, built with arccos and
the Rodrigues matrix formula), not with the kernel's vector form, and each follower's
offset is the linear blend of its root and tip offsets."""

from __future__ import annotations

import numpy as np

__all__ = ["interpolate_followers_ref"]


def _rotation(a: np.ndarray, b: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """The 3 x 3 rotation about a x b taking unit a to unit b (a reversal: half a turn
    about u2)."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.clip(np.dot(a, b), -1.0, 1.0))
    if c < -0.999999:
        return 2.0 * np.outer(u2, u2) - np.eye(3)
    if s < 1e-15:
        return np.eye(3)
    k = axis / s
    angle = np.arctan2(s, c)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def interpolate_followers_ref(
    guide_pos: np.ndarray,
    guide_offsets: np.ndarray,
    guide_frame: np.ndarray,
    base_rot: np.ndarray,
    guide_follower_offsets: np.ndarray,
    root_offset: np.ndarray,
    tip_offset: np.ndarray,
) -> np.ndarray:
    """Follower vertices [m] (V_f, 3), float64, in follower order (by guide)."""
    out = []
    x = np.asarray(guide_pos, dtype=np.float64)
    for g in range(len(guide_offsets) - 1):
        a, b = guide_offsets[g], guide_offsets[g + 1]
        n = b - a
        frame = (base_rot @ guide_frame[g].T).T  # rows d, u1, u2 in the world
        frames = [frame.copy()]
        for i in range(1, n):
            t = x[a + i] - x[a + i - 1]
            if np.linalg.norm(t) > 0:
                t = t / np.linalg.norm(t)
                frame = (_rotation(frame[0], t, frame[2]) @ frame.T).T
                frame[0] = t
            frames.append(frame.copy())
        s = np.arange(n) / max(n - 1, 1)
        for f in range(guide_follower_offsets[g], guide_follower_offsets[g + 1]):
            o = (1 - s)[:, None] * root_offset[f] + s[:, None] * tip_offset[f]  # (n, 3)
            out.append(x[a:b] + np.einsum("ik,ikj->ij", o, np.asarray(frames)))
    return np.concatenate(out) if out else np.zeros((0, 3))
