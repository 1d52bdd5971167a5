"""uint16 quantisation of frame positions against their bounding box (sim/frame.py)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["bounding_box", "quantise_codes"]


@njit(cache=True, nogil=True, error_model="numpy")
def bounding_box(pos, lo, hi):  # outputs: lo (3,), hi (3,) as pos's dtype
    """Per-axis min and max of pos (N, 3), N >= 1, in one pass; NaN propagates (any NaN
    in an axis makes that axis's min and max NaN)."""
    for a in range(3):
        lo[a] = pos[0, a]
        hi[a] = pos[0, a]
    nan = False
    for i in range(pos.shape[0]):
        for a in range(3):
            v = pos[i, a]
            nan |= v != v
            lo[a] = min(lo[a], v)
            hi[a] = max(hi[a], v)
    if nan:
        for a in range(3):
            lo[a] = np.nan
            hi[a] = np.nan


@njit(cache=True, nogil=True, error_model="numpy")
def quantise_codes(pos, lo, scale, levels, codes):  # outputs: codes (N, 3) uint16
    """codes = clip(rint((pos - lo) * scale), 0, levels), the arithmetic in float64 (as
    NumPy does it on float64 arrays: the same codes bit for bit)."""
    for i in range(pos.shape[0]):
        for a in range(3):
            c = np.rint((np.float64(pos[i, a]) - lo[a]) * scale[a])
            codes[i, a] = min(max(c, 0.0), levels)
