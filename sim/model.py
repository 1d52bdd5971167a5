"""Model: the static description of every strand, made only by sim.builder."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Model", "partition_strands"]


@dataclass(frozen=True, eq=False)
class Model:
    """Static strand data in flat structure-of-arrays.

    V vertices in S strands; strand s owns vertices strand_offsets[s]:strand_offsets[s+1],
    its root first. Segment j joins vertex j to j+1 (the last vertex of a strand has none).
    Strands are split into P contiguous partitions balanced by vertex count.
    Arrays with a vertex axis use ``dtype``; offsets are int64.
    """

    dtype: np.dtype
    strand_offsets: np.ndarray  # (S+1,) int64
    partition_strand_offsets: np.ndarray  # (P+1,) int64
    partition_vertex_offsets: np.ndarray  # (P+1,) int64
    vertex_mass: np.ndarray  # [kg] (V,) lumped mass mu * Voronoi length
    vertex_inv_mass: np.ndarray  # [1/kg] (V,), 0 for kinematic roots
    segment_rest_length: np.ndarray  # [m] (V,), 0 at each strand's last vertex
    segment_stretch_k: np.ndarray  # [N/m] (V,) EA / l0
    vertex_bend_k: np.ndarray  # [N m] (V,) EI / l_voronoi; the clamp's is 2 EI / l0
    vertex_bend_rest: np.ndarray  # (V, 3) rest (t_i - t_{i-1}) in the transported frame
    vertex_damping: np.ndarray  # [kg/s] (V,) damping * m
    vertex_drag: np.ndarray  # [N s/m] (V,) drag * l_voronoi
    vertex_rest_local: np.ndarray  # [m] (V, 3) rest shape in the base frame
    strand_root_local: np.ndarray  # [m] (S, 3) root position in the base frame
    strand_frame_local: np.ndarray  # (S, 3, 3) rows: root direction, u1, u2 (base frame)
    strand_color: np.ndarray  # (S, 3) float32 linear RGB
    strand_length: np.ndarray  # [m] (S,) float64 rest length
    has_rest_curvature: bool
    clamped: bool  # roots hold position and direction ("clamped") or position only

    @property
    def strand_count(self) -> int:
        return len(self.strand_offsets) - 1

    @property
    def vertex_count(self) -> int:
        return int(self.strand_offsets[-1])

    @property
    def partition_count(self) -> int:
        return len(self.partition_strand_offsets) - 1

    @property
    def max_strand_vertices(self) -> int:
        return int(np.max(np.diff(self.strand_offsets)))


def partition_strands(strand_offsets: np.ndarray, partition_count: int) -> np.ndarray:
    """Contiguous strand ranges (P+1 offsets) with about V/P vertices each."""
    vertex_count = int(strand_offsets[-1])
    targets = np.arange(1, partition_count) * (vertex_count / partition_count)
    # strand boundary whose starting vertex is closest to each target
    cuts = np.searchsorted(strand_offsets, targets)
    cuts = np.clip(cuts, 0, len(strand_offsets) - 1)
    lower = np.clip(cuts - 1, 0, None)
    pick_lower = np.abs(strand_offsets[lower] - targets) <= np.abs(strand_offsets[cuts] - targets)
    cuts = np.where(pick_lower, lower, cuts)
    out = np.concatenate(([0], np.maximum.accumulate(cuts), [len(strand_offsets) - 1]))
    return out.astype(np.int64)
