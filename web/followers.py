"""The followers a view draws: rebuilt from `info` and each frame's guides, after them.

`sim.followers.followers_from_info` gives the same `Followers` the simulation has (the
binding of `info`, the collider of its scene), so the view's followers of a frame are the
simulation's bits. The view draws the guides and then the first `count` followers of each
guide (None: all) as one strand layout; `layout` makes its offsets and colours (a
follower takes its guide's colour) and `positions` each frame's vertices in it.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from sim.followers import Followers, followers_from_info
from sim.frame import Frame

__all__ = ["DrawnFollowers"]

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])  # a frame without its base pose (wire version 1)


class DrawnFollowers:
    """The followers of one `info` object as a view draws them.

    Attributes:
        followers: the rebuilt followers, or None (none in the scene, or `note`).
        note: why a scene's followers are not drawn (missing or damaged data), or None.
        count: followers drawn per guide (None: all).
        seconds: [s] the last frame's rebuild.
    """

    def __init__(self, info: dict[str, Any], count: int | None = None) -> None:
        self.followers: Followers | None
        self.followers, self.note = followers_from_info(info)
        self.count = count
        self.seconds = 0.0
        self._guide_vertices = 0
        self._index: np.ndarray | None = None  # drawn follower vertices (a subset)
        self._out = np.zeros((0, 3), dtype=np.float32)
        self._key: Any = None  # what `_out` holds

    @property
    def per_guide(self) -> int:
        """Followers per guide in the binding (0 without)."""
        return 0 if self.followers is None else self.followers.binding.per_guide

    def layout(
        self, guide_offsets: np.ndarray, guide_colors: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(strand offsets, colours) of the guides (S+1 offsets, S x 3 colours) followed
        by the followers drawn."""
        self._guide_vertices = int(guide_offsets[-1])
        self._index = None
        self._key = None
        f = self.followers
        if f is None:
            offsets, colors = guide_offsets, guide_colors
        else:
            b = f.binding
            keep = np.ones(b.follower_count, dtype=bool)
            if self.count is not None:
                keep = np.arange(b.follower_count) - b.guide_follower_offsets[b.guide] < self.count
            counts = np.diff(b.strand_offsets)[keep]
            offsets = np.concatenate([guide_offsets, guide_offsets[-1] + np.cumsum(counts)])
            colors = np.concatenate([guide_colors, guide_colors[b.guide[keep]]])
            if not keep.all():
                starts = b.strand_offsets[:-1][keep]
                slot = np.repeat(np.arange(len(counts)), counts)
                first = np.concatenate([[0], np.cumsum(counts)[:-1]])
                self._index = starts[slot] + (np.arange(int(counts.sum())) - first[slot])
        self._out = np.zeros((int(offsets[-1]), 3), dtype=np.float32)
        return offsets, colors

    def positions(self, guides: np.ndarray, frame: Frame | None, key: Any) -> np.ndarray:
        """[m] (V_drawn, 3) `guides` (a frame's, or rest positions with `frame` None) and
        after them the followers drawn, rebuilt from them once per `key`."""
        f = self.followers
        if f is None:
            return guides
        if key == self._key:
            return self._out
        t0 = time.perf_counter()
        base_pos = None if frame is None else frame.base_pos
        base_quat = None if frame is None else frame.base_quat
        pos = f.compute(
            guides,
            np.zeros(3) if base_pos is None else base_pos,
            IDENTITY if base_quat is None else base_quat,
        )
        out, n = self._out, self._guide_vertices
        out[:n] = guides
        if self._index is None:
            out[n:] = pos
        else:
            np.take(pos, self._index, axis=0, out=out[n:])
        self._key = key
        self.seconds = time.perf_counter() - t0
        return out
