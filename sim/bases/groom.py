"""Strands from groom files: AMD TressFX 4 ``.tfx`` and Cem Yuksel's ``.hair``.

Both formats are little-endian binary; the layouts follow TressFX's
``TressFXFileFormat.h`` (GPUOpen-Effects/TressFX) and Cem Yuksel's ``cyHairFile.h``
(cyCodeBase). A :class:`Groom` is the flat structure-of-arrays the
engine uses: every point of every strand in one array plus strand offsets.
Files keep their own units and up axis; :func:`to_z_up` and :func:`scale`
convert (TressFX scenes are Y-up, in centimetres: ``scale(to_z_up(p), 0.01)``).
"""

from __future__ import annotations

import logging
import math
import os
import struct
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numba import njit

__all__ = [
    "Groom",
    "GroomError",
    "read_hair",
    "read_tfx",
    "resample_groom",
    "resample_strands",
    "scale",
    "strand_lengths",
    "to_z_up",
    "write_hair",
]

_log = logging.getLogger(__name__)

_TFX_HEADER = struct.Struct("<fII5I32I")  # 160 bytes
_HAIR_HEADER = struct.Struct("<4sIIII f f 3f 88s")  # 128 bytes
_HAIR_SEGMENTS, _HAIR_POINTS, _HAIR_THICKNESS, _HAIR_TRANSPARENCY, _HAIR_COLORS = (
    1 << 0,
    1 << 1,
    1 << 2,
    1 << 3,
    1 << 4,
)
_HAIR_MAX_SEGMENTS = 0xFFFF


class GroomError(ValueError):
    """A groom file or groom array is malformed; the message says what and where."""


@dataclass(frozen=True)
class Groom:
    """Strands as flat arrays.

    Attributes:
        points: float64, shape (point_count, 3), the file's units and axes;
            strands one after another, root first.
        strand_offsets: int64, shape (strand_count + 1,); strand s is
            ``points[strand_offsets[s]:strand_offsets[s + 1]]`` (>= 1 point).
        colors: float64 RGB per strand, shape (strand_count, 3), or None.
    """

    points: np.ndarray
    strand_offsets: np.ndarray
    colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64)
        offsets = np.asarray(self.strand_offsets, dtype=np.int64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise GroomError(f"points must have shape (P, 3), got {points.shape}")
        _check_offsets(offsets, points.shape[0])
        bad = ~np.isfinite(points).all(axis=1)
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            s = int(np.searchsorted(offsets, k, side="right") - 1)
            raise GroomError(f"point {k} (strand {s}) is not finite: {points[k]!r}")
        colors = self.colors
        if colors is not None:
            colors = np.asarray(colors, dtype=np.float64)
            if colors.shape != (offsets.size - 1, 3):
                raise GroomError(
                    f"colors must have shape ({offsets.size - 1}, 3), got {colors.shape}"
                )
            if not np.all(np.isfinite(colors)):
                s = int(np.flatnonzero(~np.isfinite(colors).all(axis=1))[0])
                raise GroomError(f"colour of strand {s} is not finite: {colors[s]!r}")
        for name, value in (("points", points), ("strand_offsets", offsets), ("colors", colors)):
            object.__setattr__(self, name, value)

    @property
    def strand_count(self) -> int:
        """Number of strands."""
        return int(self.strand_offsets.shape[0] - 1)

    @property
    def point_count(self) -> int:
        """Number of points over all strands."""
        return int(self.points.shape[0])


def _check_offsets(offsets: np.ndarray, point_count: int) -> None:
    if offsets.ndim != 1 or offsets.size < 1:
        raise GroomError(f"strand_offsets must have shape (S + 1,), got {offsets.shape}")
    if offsets[0] != 0 or offsets[-1] != point_count:
        raise GroomError(
            f"strand_offsets must run from 0 to the point count {point_count}, "
            f"got {offsets[0]}..{offsets[-1]}"
        )
    steps = np.diff(offsets)
    if np.any(steps < 1):
        s = int(np.flatnonzero(steps < 1)[0])
        raise GroomError(f"strand {s} has {steps[s]} points; every strand needs at least 1")


def _read_bytes(path: str | os.PathLike[str]) -> bytes:
    with open(path, "rb") as fh:
        return fh.read()


def _first_nonfinite(values: np.ndarray) -> int | None:
    bad = ~np.isfinite(values).reshape(values.shape[0], -1).all(axis=1)
    return int(np.flatnonzero(bad)[0]) if np.any(bad) else None


# --------------------------------------------------------------------- TressFX


def read_tfx(path: str | os.PathLike[str]) -> Groom:
    """Read an AMD TressFX 4 ``.tfx`` file (guide strands).

    Layout: a 160-byte header (float32 version, uint32 strand count, uint32
    vertices per strand, five uint32 byte offsets, 32 reserved uint32), then
    float4 (x, y, z, w) positions strand after strand. ``w`` (0 = fixed) is not
    kept. Per-vertex colours (float4 RGBA), if present, are averaged per strand.

    Args:
        path: the file.

    Returns:
        :class:`Groom` in the file's units and axes (usually cm, Y-up).

    Raises:
        GroomError: wrong version, a header that does not fit the file, a
            truncated array (with the byte offsets), or a non-finite position
            (with the strand and vertex index).
    """
    data = _read_bytes(path)
    name = os.fspath(path)
    if len(data) < _TFX_HEADER.size:
        raise GroomError(
            f"{name}: {len(data)} bytes is shorter than the {_TFX_HEADER.size}-byte TressFX header"
        )
    version, strand_count, vps, off_pos, _off_suv, _off_vuv, _off_thick, off_color, *_ = (
        _TFX_HEADER.unpack_from(data, 0)
    )
    if not (math.isfinite(version) and 4.0 <= version < 5.0):
        raise GroomError(
            f"{name}: TressFX version at byte 0 is {version!r}; expected 4.x (is this a .tfx file?)"
        )
    if strand_count == 0:
        raise GroomError(f"{name}: strand count at byte 4 is 0")
    if vps < 2:
        raise GroomError(f"{name}: vertices per strand at byte 8 is {vps}; need >= 2")
    point_count = strand_count * vps
    if off_pos == 0:
        raise GroomError(f"{name}: no vertex positions (offset at byte 12 is 0)")
    _check_span(name, "vertex positions", off_pos, point_count * 16, len(data), _TFX_HEADER.size)
    raw = np.frombuffer(data, dtype="<f4", count=point_count * 4, offset=off_pos)
    raw = raw.reshape(point_count, 4)
    points = raw[:, :3].astype(np.float64)
    k = _first_nonfinite(raw)
    if k is not None:
        raise GroomError(
            f"{name}: vertex {k % vps} of strand {k // vps} (byte {off_pos + 16 * k}) "
            f"is not finite: {raw[k].tolist()}"
        )
    colors = None
    if off_color != 0:
        _check_span(name, "vertex colours", off_color, point_count * 16, len(data), 160)
        rgba = np.frombuffer(data, dtype="<f4", count=point_count * 4, offset=off_color)
        rgb = rgba.reshape(strand_count, vps, 4)[:, :, :3].astype(np.float64)
        k = _first_nonfinite(rgb)
        if k is not None:
            raise GroomError(f"{name}: colour of strand {k} is not finite")
        colors = rgb.mean(axis=1)
    offsets = np.arange(strand_count + 1, dtype=np.int64) * vps
    return Groom(points=points, strand_offsets=offsets, colors=colors)


def _check_span(name: str, what: str, offset: int, size: int, file_size: int, header: int) -> None:
    if offset < header:
        raise GroomError(f"{name}: {what} offset {offset} lies inside the {header}-byte header")
    if offset + size > file_size:
        raise GroomError(
            f"{name}: file truncated: {what} need bytes {offset}..{offset + size} "
            f"but the file has {file_size} bytes"
        )


# ------------------------------------------------------------------- cyHair


def read_hair(path: str | os.PathLike[str]) -> Groom:
    """Read a Cem Yuksel ``.hair`` file.

    Thickness and transparency arrays are skipped. Per-point colours become
    per-strand colours (the mean over the strand's points, which is exact for
    a strand of one colour); without a colour array ``colors`` is None.

    Args:
        path: the file.

    Returns:
        :class:`Groom` in the file's units and axes.

    Raises:
        GroomError: wrong magic, no points array, a size that does not match the
            header (truncated or trailing bytes), segment counts that do not add
            up to the point count (the first strand that disagrees named), or a
            non-finite point (strand index given).
    """
    data = _read_bytes(path)
    name = os.fspath(path)
    if len(data) < _HAIR_HEADER.size:
        raise GroomError(
            f"{name}: {len(data)} bytes is shorter than the {_HAIR_HEADER.size}-byte HAIR header"
        )
    magic, strand_count, point_count, flags, default_segments, *_ = _HAIR_HEADER.unpack_from(
        data, 0
    )
    if magic != b"HAIR":
        raise GroomError(f"{name}: magic at byte 0 is {magic!r}, expected b'HAIR'")
    if not flags & _HAIR_POINTS:
        raise GroomError(f"{name}: flags {flags:#x} at byte 12 have no points array (bit 1)")
    if strand_count == 0:
        raise GroomError(f"{name}: strand count at byte 4 is 0")
    # Segment counts first: a header point count that disagrees with them is
    # the more useful message than the file size that follows from it.
    if flags & _HAIR_SEGMENTS:
        if _HAIR_HEADER.size + 2 * strand_count > len(data):
            raise GroomError(
                f"{name}: file truncated: segments array needs bytes {_HAIR_HEADER.size}.."
                f"{_HAIR_HEADER.size + 2 * strand_count} but the file has {len(data)} bytes"
            )
        segments = np.frombuffer(data, dtype="<u2", count=strand_count, offset=_HAIR_HEADER.size)
        counts = segments.astype(np.int64) + 1
    else:
        counts = np.full(strand_count, int(default_segments) + 1, dtype=np.int64)
    offsets = np.zeros(strand_count + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    if offsets[-1] != point_count:
        where = "segments array" if flags & _HAIR_SEGMENTS else "default segment count at byte 16"
        raise GroomError(
            f"{name}: the {where} gives {offsets[-1]} points but the header at byte 8 says "
            f"{point_count}: {_first_disagreeing_strand(offsets, point_count)}"
        )
    sizes = [
        ("segments", _HAIR_SEGMENTS, 2 * strand_count),
        ("points", _HAIR_POINTS, 12 * point_count),
        ("thickness", _HAIR_THICKNESS, 4 * point_count),
        ("transparency", _HAIR_TRANSPARENCY, 4 * point_count),
        ("colours", _HAIR_COLORS, 12 * point_count),
    ]
    starts: dict[str, int] = {}
    cursor = _HAIR_HEADER.size
    for what, bit, size in sizes:
        if flags & bit:
            starts[what] = cursor
            if cursor + size > len(data):
                raise GroomError(
                    f"{name}: file truncated: {what} array needs bytes {cursor}..{cursor + size} "
                    f"but the file has {len(data)} bytes"
                )
            cursor += size
    if cursor != len(data):
        raise GroomError(
            f"{name}: file has {len(data)} bytes but the header (flags {flags:#x}, "
            f"{strand_count} strands, {point_count} points) describes {cursor}"
        )
    raw = np.frombuffer(data, dtype="<f4", count=3 * point_count, offset=starts["points"])
    raw = raw.reshape(point_count, 3)
    k = _first_nonfinite(raw)
    if k is not None:
        s = int(np.searchsorted(offsets, k, side="right") - 1)
        raise GroomError(
            f"{name}: point {k - offsets[s]} of strand {s} (byte {starts['points'] + 12 * k}) "
            f"is not finite: {raw[k].tolist()}"
        )
    colors = None
    if flags & _HAIR_COLORS:
        rgb = np.frombuffer(data, dtype="<f4", count=3 * point_count, offset=starts["colours"])
        rgb = rgb.reshape(point_count, 3).astype(np.float64)
        k = _first_nonfinite(rgb)
        if k is not None:
            s = int(np.searchsorted(offsets, k, side="right") - 1)
            raise GroomError(f"{name}: colour of point {k} (strand {s}) is not finite")
        colors = np.add.reduceat(rgb, offsets[:-1], axis=0) / counts[:, None]
    return Groom(points=raw.astype(np.float64), strand_offsets=offsets, colors=colors)


def _first_disagreeing_strand(offsets: np.ndarray, point_count: int) -> str:
    """Where segment counts (as ``offsets``) and a point count part: the first strand that
    runs past the points, or the last one where points are left over."""
    past = np.flatnonzero(offsets[1:] > point_count)
    if past.size:
        s = int(past[0])
        return (
            f"strand {s} ({offsets[s + 1] - offsets[s] - 1} segments) needs points "
            f"{offsets[s]}..{offsets[s + 1] - 1}, past the last point {point_count - 1}"
        )
    s = offsets.size - 2
    return f"{point_count - offsets[-1]} points are left over after strand {s}, the last"


def write_hair(
    path: str | os.PathLike[str],
    groom: Groom,
    *,
    segments_array: bool | None = None,
    info: str = "hairsim",
) -> None:
    """Write a Cem Yuksel ``.hair`` file (points as float32, colours per point).

    Args:
        path: the file (overwritten).
        groom: the strands; points and colours must fit float32.
        segments_array: write the per-strand segments array (True), rely on the
            header's default segment count (False; every strand must have the
            same count), or decide (None: omit it when all strands agree).
        info: free ASCII text for the header (at most 88 bytes).

    Raises:
        GroomError: a strand with more than 65535 segments, unequal strands with
            ``segments_array=False``, values that overflow float32, or bad info.
    """
    if groom.strand_count == 0:
        raise GroomError("a .hair file needs at least one strand")
    counts = np.diff(groom.strand_offsets)
    uniform = bool(np.all(counts == counts[0]))
    if segments_array is None:
        segments_array = not uniform
    if not segments_array and not uniform:
        raise GroomError("strands differ in point count: a segments array is needed")
    if counts.max() - 1 > _HAIR_MAX_SEGMENTS:
        s = int(np.argmax(counts))
        raise GroomError(f"strand {s} has {counts[s] - 1} segments; .hair allows at most 65535")
    try:
        text = info.encode("ascii")
    except UnicodeEncodeError:
        raise GroomError(f"info must be ASCII, got {info!r}") from None
    if len(text) > 88:
        raise GroomError(f"info is {len(text)} bytes; at most 88 fit in the header")
    points = groom.points.astype("<f4")
    if not np.all(np.isfinite(points)):
        k = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise GroomError(f"point {k} overflows float32: {groom.points[k]!r}")
    flags = _HAIR_POINTS | (_HAIR_SEGMENTS if segments_array else 0)
    colors = None
    if groom.colors is not None:
        flags |= _HAIR_COLORS
        colors = np.repeat(groom.colors, counts, axis=0).astype("<f4")
        if not np.all(np.isfinite(colors)):
            raise GroomError("colours overflow float32")
    header = _HAIR_HEADER.pack(
        b"HAIR",
        groom.strand_count,
        groom.point_count,
        flags,
        0 if segments_array else int(counts[0] - 1),
        1.0,  # default thickness
        0.0,  # default transparency
        1.0,
        1.0,
        1.0,  # default colour
        text,
    )
    with open(path, "wb") as fh:
        fh.write(header)
        if segments_array:
            fh.write((counts - 1).astype("<u2").tobytes())
        fh.write(points.tobytes())
        if colors is not None:
            fh.write(colors.tobytes())


# ------------------------------------------------------------- processing

_T = TypeVar("_T", np.ndarray, Groom)


def to_z_up(points: _T) -> _T:
    """Rotate Y-up to Z-up: (x, y, z) -> (x, -z, y) (+90 degrees about x).

    Args:
        points: shape (P, 3), or a :class:`Groom` (its points are converted).

    Returns:
        A new array (float64) or Groom.
    """
    if isinstance(points, Groom):
        return Groom(
            points=to_z_up(points.points),
            strand_offsets=points.strand_offsets,
            colors=points.colors,
        )
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {p.shape}")
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)


def scale(points: _T, factor: float) -> _T:
    """Multiply coordinates by ``factor`` (e.g. 0.01 for cm -> m).

    Args:
        points: shape (P, 3), or a :class:`Groom`.
        factor: finite and > 0.

    Returns:
        A new array (float64) or Groom.
    """
    if not (math.isfinite(factor) and factor > 0.0):
        raise ValueError(f"scale factor must be finite and > 0, got {factor!r}")
    if isinstance(points, Groom):
        return Groom(
            points=points.points * factor,
            strand_offsets=points.strand_offsets,
            colors=points.colors,
        )
    return np.asarray(points, dtype=np.float64) * factor


def strand_lengths(points: np.ndarray, strand_offsets: np.ndarray) -> np.ndarray:
    """Polyline length of each strand, shape (S,), in the units of ``points``."""
    p = np.asarray(points, dtype=np.float64)
    offsets = np.asarray(strand_offsets, dtype=np.int64)
    _check_offsets(offsets, p.shape[0])
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    # Zero the "segments" that join one strand's tip to the next strand's root.
    seg[offsets[1:-1] - 1] = 0.0
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return cum[offsets[1:] - 1] - cum[offsets[:-1]]


@njit(cache=True, nogil=True, error_model="numpy")
def _resample_kernel(points, strand_offsets, keep, segments, out_points):
    # Serial: one strand after another, a linear merge of the old arc-length
    # stations with the new, evenly spaced ones.
    out = 0
    for s in range(strand_offsets.shape[0] - 1):
        if not keep[s]:
            continue
        b = strand_offsets[s]
        e = strand_offsets[s + 1]
        total = 0.0
        for i in range(b, e - 1):
            dx = points[i + 1, 0] - points[i, 0]
            dy = points[i + 1, 1] - points[i, 1]
            dz = points[i + 1, 2] - points[i, 2]
            total += math.sqrt(dx * dx + dy * dy + dz * dz)
        base = out * (segments + 1)
        for c in range(3):
            out_points[base, c] = points[b, c]
            out_points[base + segments, c] = points[e - 1, c]
        i = b  # current old segment i..i+1
        s0 = 0.0  # arc length at old point i
        seg_len = 0.0
        if e - b > 1:
            dx = points[b + 1, 0] - points[b, 0]
            dy = points[b + 1, 1] - points[b, 1]
            dz = points[b + 1, 2] - points[b, 2]
            seg_len = math.sqrt(dx * dx + dy * dy + dz * dz)
        for k in range(1, segments):
            target = total * k / segments
            while s0 + seg_len < target and i < e - 2:
                s0 += seg_len
                i += 1
                dx = points[i + 1, 0] - points[i, 0]
                dy = points[i + 1, 1] - points[i, 1]
                dz = points[i + 1, 2] - points[i, 2]
                seg_len = math.sqrt(dx * dx + dy * dy + dz * dz)
            w = (target - s0) / seg_len if seg_len > 0.0 else 0.0
            w = min(max(w, 0.0), 1.0)
            for c in range(3):
                out_points[base + k, c] = points[i, c] + w * (points[i + 1, c] - points[i, c])
        out += 1


def resample_strands(
    points: np.ndarray,
    strand_offsets: np.ndarray,
    segments: int,
    *,
    min_length: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Resample every strand by arc length to ``segments`` equal segments.

    The new points lie on the old polyline at equal arc-length spacing; the root
    and the tip are kept exactly. Strands shorter than ``min_length``, and
    strands of zero length (which cannot carry a rest length), are dropped and
    their number is logged: the kept strands are exactly those with
    ``strand_lengths(points, strand_offsets) >= min_length`` and length > 0.

    Args:
        points: shape (P, 3), any units.
        strand_offsets: int, shape (S + 1,).
        segments: segments per output strand (>= 1); each gets segments + 1 points.
        min_length: in the units of ``points``.

    Returns:
        (points float64 (S_kept * (segments + 1), 3), strand_offsets int64 (S_kept + 1,)).
    """
    if isinstance(segments, bool) or not isinstance(segments, int | np.integer) or segments < 1:
        raise ValueError(f"segments must be an int >= 1, got {segments!r}")
    if not (math.isfinite(min_length) and min_length >= 0.0):
        raise ValueError(f"min_length must be finite and >= 0, got {min_length!r}")
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {p.shape}")
    offsets = np.ascontiguousarray(strand_offsets, dtype=np.int64)
    lengths = strand_lengths(p, offsets)
    keep = (lengths >= min_length) & (lengths > 0.0)
    kept = int(keep.sum())
    dropped = keep.size - kept
    if dropped:
        _log.info(
            "resample_strands: dropped %d of %d strands shorter than min_length=%g "
            "(or of zero length)",
            dropped,
            keep.size,
            min_length,
        )
    out = np.empty((kept * (int(segments) + 1), 3))
    _resample_kernel(p, offsets, keep, int(segments), out)
    return out, np.arange(kept + 1, dtype=np.int64) * (int(segments) + 1)


def resample_groom(groom: Groom, *, segments: int, min_length: float = 0.0) -> tuple[Groom, int]:
    """:func:`resample_strands` for a :class:`Groom`, keeping the colours of kept strands.

    Returns:
        (the resampled Groom, the number of strands dropped).
    """
    lengths = strand_lengths(groom.points, groom.strand_offsets)
    keep = (lengths >= min_length) & (lengths > 0.0)
    points, offsets = resample_strands(
        groom.points, groom.strand_offsets, segments, min_length=min_length
    )
    colors = None if groom.colors is None else groom.colors[keep]
    return Groom(points=points, strand_offsets=offsets, colors=colors), int((~keep).sum())
