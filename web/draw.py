"""Frame -> spline samples -> a few large line-segment nodes with Kajiya-Kay colours.

The hair is drawn as the cubic splines through the simulated masses
(`sim.kernels.spline`: the sampling matrix for a vertex count is built once and
cached, so sampling is one batched matrix product per frame). The samples are
joined into line segments and split into a few large viser nodes (never one
node per strand: DESIGN §6, viser issue #314).

Colour is per vertex, from a Kajiya-Kay-like hair model (Kajiya & Kay 1989,
"Rendering fur with three dimensional textures", eq. for a thin cylinder):
for a unit tangent T, light direction L, eye direction E and half vector
H = normalize(L + E),

    diffuse  = sin(T, L) = sqrt(1 - (T.L)^2)
    specular = sin(T, H)^p = (1 - (T.H)^2)^(p/2)
    colour   = occlusion(u) * (base * (ambient + kd * diffuse) + ks * specular)

with u in [0, 1] from root to tip and a root darkening that fakes the
self-shadowing of a dense groom. Colours are computed in linear RGB and sent
as linear bytes: the page (three.js) treats vertex colours as linear and
encodes its output to sRGB, so sending sRGB bytes would brighten them twice. They depend on the tangents, so they change as the
hair moves, but slowly: the view recomputes them a few times per second and
sends positions every frame (`HairGeometry.shade` is a handful of NumPy passes).

Geometry depends only on the strand layout; a rebuild (length, segments)
makes a new `HairGeometry`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.kernels.spline import sample_strands

__all__ = ["DetailLevel", "HairGeometry", "HairLevels", "Shading", "linear_to_bytes"]


@dataclass(frozen=True)
class Shading:
    """Parameters of the Kajiya-Kay-like hair shading (all unitless).

    Attributes:
        light_dir: direction towards the light, world frame (normalised on use).
        ambient: constant term, fraction of the base colour.
        diffuse: weight of sin(T, L).
        specular: weight of the highlight (added, white).
        shininess: highlight exponent p.
        root_occlusion: brightness at the root (1 at the tip), faking self-shadowing.
    """

    light_dir: tuple[float, float, float] = (0.35, 0.55, 0.75)
    ambient: float = 0.25
    diffuse: float = 0.70
    specular: float = 0.15
    shininess: float = 48.0
    root_occlusion: float = 0.45


def linear_to_bytes(rgb: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] (any shape) -> uint8 0..255, still linear (vertex colours)."""
    c = np.clip(np.asarray(rgb, dtype=np.float32), 0.0, 1.0)
    return (c * 255.0 + 0.5).astype(np.uint8)


def _unit(v: np.ndarray | tuple[float, ...]) -> np.ndarray:
    a = np.asarray(v, dtype=np.float32).reshape(3)
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"direction must be a finite non-zero 3-vector, got {v!r}")
    return a / n


class HairGeometry:
    """Precomputed indices for one strand layout; turns positions into drawable segments.

    Args:
        strand_offsets: shape (strand_count + 1,), the model's vertex offsets.
        strand_color: linear RGB in [0, 1], shape (strand_count, 3).
        spline_factor: spline samples per simulated segment, >= 1 (1 draws the
            masses joined by straight lines).
        max_segments_per_node: segments per viser node at most; strands are never
            split between nodes.

    Attributes:
        sample_count: spline samples per frame.
        segment_count: line segments per frame, shape of `segments` is (segment_count, 2, 3).
        node_slices: one slice into the segments per viser node.
    """

    def __init__(
        self,
        strand_offsets: np.ndarray,
        strand_color: np.ndarray,
        *,
        spline_factor: int = 2,
        max_segments_per_node: int = 40_000,
    ) -> None:
        if spline_factor < 1:
            raise ValueError(f"spline_factor must be >= 1, got {spline_factor}")
        offsets = np.asarray(strand_offsets, dtype=np.int64).reshape(-1)
        if offsets.shape[0] < 1 or offsets[0] != 0 or np.any(np.diff(offsets) < 0):
            raise ValueError("strand_offsets must rise from 0, shape (strand_count + 1,)")
        strand_count = offsets.shape[0] - 1
        colors = np.asarray(strand_color, dtype=np.float32).reshape(-1, 3)
        if colors.shape[0] == 1 and strand_count != 1:
            colors = np.repeat(colors, strand_count, axis=0)
        if colors.shape[0] != strand_count:
            raise ValueError(
                f"strand_color must have shape ({strand_count}, 3), got {colors.shape}"
            )
        self.strand_offsets = offsets
        self.strand_count = strand_count
        self.vertex_count = int(offsets[-1])
        self.spline_factor = int(spline_factor)
        counts = np.diff(offsets)
        sample_counts = np.where(counts > 0, (counts - 1) * spline_factor + 1, 0)
        so = np.zeros(strand_count + 1, dtype=np.int64)
        np.cumsum(sample_counts, out=so[1:])
        self.sample_offsets = so
        self.sample_count = int(so[-1])
        m = self.sample_count
        strand_of_sample = np.repeat(np.arange(strand_count), sample_counts)
        start = so[:-1][strand_of_sample]
        end = so[1:][strand_of_sample] - 1  # last sample of the strand
        idx = np.arange(m)
        # Neighbours for central-difference tangents, one-sided at the ends.
        self._prev = np.maximum(idx - 1, start)
        self._next = np.minimum(idx + 1, end)
        span = np.maximum(end - start, 1)
        self._sqrt_u = np.sqrt((idx - start) / span).astype(np.float32)  # u: 0 root .. 1 tip
        self._base_color = colors[strand_of_sample]  # (m, 3) linear
        # One vertex count for every strand (the usual groom): segments are two strided
        # copies of the samples seen as (strands, samples per strand, 3), no index arrays.
        uniform = strand_count > 0 and bool(np.all(sample_counts == sample_counts[0]))
        self._uniform_samples = int(sample_counts[0]) if uniform and sample_counts[0] > 1 else 0
        # A segment starts at every sample but each strand's last one.
        is_start = np.ones(m, dtype=bool)
        is_start[end[sample_counts[strand_of_sample] > 0]] = False
        self._first = np.flatnonzero(is_start)
        self.segment_count = int(self._first.shape[0])
        # Segments per strand, then node slices on strand boundaries.
        seg_per_strand = np.maximum(sample_counts - 1, 0)
        seg_offsets = np.zeros(strand_count + 1, dtype=np.int64)
        np.cumsum(seg_per_strand, out=seg_offsets[1:])
        self.node_slices = _node_slices(seg_offsets, max_segments_per_node)

    # -- per frame ----------------------------------------------------------------------
    def sample(self, positions: np.ndarray) -> np.ndarray:
        """Spline samples [m], shape (sample_count, 3), float32, of vertex positions (V, 3)."""
        pos = np.asarray(positions, dtype=np.float32)
        if pos.shape != (self.vertex_count, 3):
            raise ValueError(
                f"positions must have shape ({self.vertex_count}, 3) for this layout, "
                f"got {pos.shape}"
            )
        samples, _ = sample_strands(pos, self.strand_offsets, self.spline_factor)
        return samples

    def segments(self, samples: np.ndarray) -> np.ndarray:
        """Line segments [m], shape (segment_count, 2, 3), float32, C-contiguous."""
        return self._pairs(np.asarray(samples, dtype=np.float32), np.float32)

    def _pairs(self, per_sample: np.ndarray, dtype: type) -> np.ndarray:
        """(sample_count, 3) values -> (segment_count, 2, 3): each segment's two ends."""
        out = np.empty((self.segment_count, 2, 3), dtype=dtype)
        m = self._uniform_samples
        if m:
            strands = per_sample.reshape(self.strand_count, m, 3)
            pairs = out.reshape(self.strand_count, m - 1, 2, 3)
            pairs[:, :, 0] = strands[:, :-1]
            pairs[:, :, 1] = strands[:, 1:]
        else:
            np.take(per_sample, self._first, axis=0, out=out[:, 0])
            np.take(per_sample, self._first + 1, axis=0, out=out[:, 1])
        return out

    def shade(
        self,
        samples: np.ndarray,
        *,
        shading: Shading | None = None,
        eye_dir: np.ndarray | tuple[float, float, float] = (0.6, 0.8, 0.2),
    ) -> np.ndarray:
        """Per-vertex colours (linear bytes), shape (segment_count, 2, 3), uint8.

        Args:
            samples: from `sample`, shape (sample_count, 3).
            shading: parameters (default `Shading()`).
            eye_dir: direction towards the eye (the camera), world frame.
        """
        sh = shading or Shading()
        L = _unit(sh.light_dir)
        H = L + _unit(eye_dir)
        nh = float(np.linalg.norm(H))
        H = H / nh if nh > 1e-6 else L
        # Unnormalised central differences: T.L / |T| needs only |T|^2.
        T = np.take(samples, self._next, axis=0)
        T -= np.take(samples, self._prev, axis=0)
        inv_len2 = np.einsum("ij,ij->i", T, T)
        np.maximum(inv_len2, 1e-24, out=inv_len2)
        np.reciprocal(inv_len2, out=inv_len2)
        tl = T @ L
        th = T @ H
        # sin^2 of the angles to L and H
        tl *= tl
        tl *= inv_len2
        np.subtract(1.0, tl, out=tl)
        np.clip(tl, 0.0, 1.0, out=tl)
        th *= th
        th *= inv_len2
        np.subtract(1.0, th, out=th)
        np.clip(th, 0.0, 1.0, out=th)
        diffuse = np.sqrt(tl, out=tl)
        spec = _power(th, sh.shininess * 0.5)
        occ = sh.root_occlusion + (1.0 - sh.root_occlusion) * self._sqrt_u
        lit = self._base_color * (sh.ambient + sh.diffuse * diffuse)[:, None]
        lit += (sh.specular * spec)[:, None]
        lit *= occ[:, None]
        return self._pairs(linear_to_bytes(lit), np.uint8)

    def flat_colors(self) -> np.ndarray:
        """Unshaded per-vertex colours (linear bytes), shape (segment_count, 2, 3), uint8."""
        return self._pairs(linear_to_bytes(self._base_color), np.uint8)


def _power(x: np.ndarray, p: float) -> np.ndarray:
    """x**p for x >= 0; an integer p by repeated squaring (a float pow is ~10x slower)."""
    n = round(p)
    if abs(p - n) > 1e-9 or n < 1 or n > 1024:
        return np.power(x, p)
    result: np.ndarray | None = None
    base = x.copy()
    while n:
        if n & 1:
            result = base.copy() if result is None else np.multiply(result, base, out=result)
        n >>= 1
        if n:
            np.multiply(base, base, out=base)
    assert result is not None
    return result


def _node_slices(seg_offsets: np.ndarray, max_segments: int) -> list[slice]:
    """Split segments into runs of whole strands with at most max_segments each
    (a single longer strand gets a node of its own)."""
    total = int(seg_offsets[-1])
    if total == 0:
        return []
    slices: list[slice] = []
    start = 0
    while start < total:
        # Last strand boundary not past start + max_segments, and past start.
        limit = start + max(1, max_segments)
        j = int(np.searchsorted(seg_offsets, limit, side="right")) - 1
        stop = int(seg_offsets[j])
        if stop <= start:  # one strand longer than the limit
            stop = int(seg_offsets[np.searchsorted(seg_offsets, start, side="right")])
        slices.append(slice(start, min(stop, total)))
        start = stop
    return slices


# -- levels of detail ---------------------------------------------------------------------
# Each level has about half the segments of the one before it; the coarsest keeps at least
# this many strands (fewer stops looking like a head of hair).
MIN_LEVEL_STRANDS = 100
# Line thickness grows as strands are left out, so a coarse level still covers the scalp
# (at most this factor: wider lines cost a software renderer fill).
MAX_THICKEN = 3.0


class DetailLevel:
    """One level of detail: a subset of the strands, sampled at one spline factor.

    Args:
        strand_offsets: the full layout's vertex offsets, shape (strand_count + 1,).
        strand_color: linear RGB of every strand, shape (strand_count, 3).
        strands: the strands drawn at this level (indices into the full layout, rising).
        spline_factor: spline samples per simulated segment, >= 1.
        max_segments_per_node: as for `HairGeometry`.

    Attributes:
        strands: as given, shape (drawn strands,).
        geometry: the `HairGeometry` of the drawn strands.
        thickness_scale: line thickness relative to the full level (>= 1).
    """

    def __init__(
        self,
        strand_offsets: np.ndarray,
        strand_color: np.ndarray,
        strands: np.ndarray,
        *,
        spline_factor: int,
        max_segments_per_node: int = 40_000,
    ) -> None:
        offsets = np.asarray(strand_offsets, dtype=np.int64).reshape(-1)
        strand_count = offsets.shape[0] - 1
        self.strands = np.asarray(strands, dtype=np.int64).reshape(-1)
        self.spline_factor = int(spline_factor)
        counts = np.diff(offsets)[self.strands]
        sub = np.zeros(self.strands.shape[0] + 1, dtype=np.int64)
        np.cumsum(counts, out=sub[1:])
        # Vertex k of the subset is vertex offsets[strand] + (k - sub[strand's slot]).
        self._vertex_index: np.ndarray | None = None
        if self.strands.shape[0] != strand_count:
            slot = np.repeat(np.arange(self.strands.shape[0]), counts)
            self._vertex_index = offsets[self.strands][slot] + (np.arange(sub[-1]) - sub[slot])
        self.vertex_count = int(offsets[-1])
        colors = np.asarray(strand_color, dtype=np.float32).reshape(-1, 3)
        if colors.shape[0] == 1:
            colors = np.repeat(colors, strand_count, axis=0)
        self.geometry = HairGeometry(
            sub, colors[self.strands], spline_factor=self.spline_factor,
            max_segments_per_node=max_segments_per_node,
        )  # fmt: skip
        shown = max(1, self.strands.shape[0])
        self.thickness_scale = float(min(MAX_THICKEN, np.sqrt(max(1, strand_count) / shown)))

    @property
    def strand_count(self) -> int:
        """Strands drawn at this level."""
        return int(self.strands.shape[0])

    def sample(self, positions: np.ndarray) -> np.ndarray:
        """Spline samples [m] of this level's strands, from the full layout's positions
        (vertex_count, 3)."""
        pos = np.asarray(positions, dtype=np.float32)
        if pos.shape != (self.vertex_count, 3):
            raise ValueError(
                f"positions must have shape ({self.vertex_count}, 3) for this layout, "
                f"got {pos.shape}"
            )
        if self._vertex_index is not None:
            pos = pos[self._vertex_index]
        return self.geometry.sample(pos)


class HairLevels:
    """The levels of detail of one strand layout, built on first use.

    Level 0 draws every strand at `spline_factor`; each next level has about half the
    segments of the one before: first one sample per mass (spline factor 1, when
    `spline_factor` > 1), then half the strands, down to `min_strands`. The strands of a
    level are the first ones of a fixed seeded shuffle, so they are spread over the base
    and every level's strands are also drawn at each finer level.

    Args:
        strand_offsets: shape (strand_count + 1,), the model's vertex offsets.
        strand_color: linear RGB in [0, 1], shape (strand_count, 3) or (1, 3).
        spline_factor: spline samples per simulated segment at level 0, >= 1.
        min_strands: the coarsest level keeps at least this many strands (or all).
        seed: of the shuffle that picks the strands.
        keep_first: the strands [0, keep_first) come first in the shuffle (each group
            shuffled alone), so the levels leave the others out first: the simulated guides
            ahead of their followers (0: one shuffle of all).

    Attributes:
        strand_count: strands in the full layout.
        count: number of levels.
    """

    def __init__(
        self,
        strand_offsets: np.ndarray,
        strand_color: np.ndarray,
        *,
        spline_factor: int = 2,
        min_strands: int = MIN_LEVEL_STRANDS,
        seed: int = 0,
        keep_first: int = 0,
    ) -> None:
        if spline_factor < 1:
            raise ValueError(f"spline_factor must be >= 1, got {spline_factor}")
        offsets = np.asarray(strand_offsets, dtype=np.int64).reshape(-1)
        if offsets.shape[0] < 1 or offsets[0] != 0 or np.any(np.diff(offsets) < 0):
            raise ValueError("strand_offsets must rise from 0, shape (strand_count + 1,)")
        self.strand_offsets = offsets
        self.strand_color = np.asarray(strand_color, dtype=np.float32).reshape(-1, 3)
        self.strand_count = offsets.shape[0] - 1
        self.vertex_count = int(offsets[-1])
        rng = np.random.default_rng(seed)
        first = min(max(int(keep_first), 0), self.strand_count)
        if first:
            self._order = np.concatenate(
                [rng.permutation(first), first + rng.permutation(self.strand_count - first)]
            )
        else:
            self._order = rng.permutation(self.strand_count)
        plan = [(self.strand_count, int(spline_factor))]
        if spline_factor > 1:
            plan.append((self.strand_count, 1))
        floor = min(self.strand_count, max(1, int(min_strands)))
        while (n := (plan[-1][0] + 1) // 2) >= floor and n < plan[-1][0]:
            plan.append((n, 1))
        self._plan = plan
        self.count = len(plan)
        self._levels: dict[int, DetailLevel] = {}
        segments = np.maximum(np.diff(offsets) - 1, 0)[self._order]
        prefix = np.concatenate([[0], np.cumsum(segments)])
        self._segments = [int(prefix[n]) * k for n, k in plan]

    def segment_count(self, level: int) -> int:
        """Line segments of one update at `level` (without building it)."""
        return self._segments[level]

    def strands_at(self, level: int) -> int:
        """Strands drawn at `level`."""
        return self._plan[level][0]

    def finest_within(self, max_segments: int) -> int:
        """The finest level with at most `max_segments` segments (else the coarsest)."""
        for i, n in enumerate(self._segments):
            if n <= max_segments:
                return i
        return self.count - 1

    def level(self, i: int) -> DetailLevel:
        """Level `i` (0: full detail), built on first use."""
        if not 0 <= i < self.count:
            raise ValueError(f"level must be in [0, {self.count - 1}], got {i}")
        built = self._levels.get(i)
        if built is None:
            n, k = self._plan[i]
            built = DetailLevel(
                self.strand_offsets, self.strand_color, np.sort(self._order[:n]), spline_factor=k
            )
            self._levels[i] = built
        return built
