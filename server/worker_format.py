"""Worker messages: a part (one worker's share of a frame) and a blob (a checkpoint or a
resume), the bytes the coordinator and its workers exchange (server/worker.py has the
protocol). Their layouts are described once, beside the frame wire format, in docs/WIRE.md
(*Worker messages*)."""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from typing import Any, Protocol

import numpy as np

from sim.frame import Frame
from sim.model import Model
from sim.simulation import StepStats

__all__ = [
    "BLOB_MAGIC",
    "PART_MAGIC",
    "Part",
    "decode_part",
    "encode_part",
    "pack_blob",
    "unpack_blob",
]

PART_MAGIC = b"HSP3"
# magic, header length, coordinator session (16 ASCII bytes), seq, frame index, time, first
# partition, end partition (exclusive), partition count, itemsize, vertex start, vertex count,
# model vertex count, resets, steps, base position (3), base quaternion (4), max_stretch,
# max_speed, max_penetration, solver_residual
_PART = struct.Struct("<4sI16sQQdHHHHIIIIQ3d4d4d")
_ITEM_DTYPES = {4: np.dtype("<f4"), 8: np.dtype("<f8")}
BLOB_MAGIC = b"HSK1"  # checkpoint and resume messages: magic, u32 n, n bytes JSON, arrays


class PartSource(Protocol):
    """What `encode_part` reads of a `server.worker.SimulationPartial`."""

    partition_range: tuple[int, int]
    full_model: Model
    stats: StepStats

    @property
    def vertex_range(self) -> tuple[int, int]: ...


def pack_blob(header: dict[str, Any], arrays: list[np.ndarray]) -> bytes:
    """A checkpoint or resume message: magic ``HSK1``, u32 length, a JSON header (with the
    arrays' dtypes and shapes), then the arrays' bytes, little-endian float32/float64."""
    arrays = [np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")) for a in arrays]
    for a in arrays:
        if a.dtype not in _ITEM_DTYPES.values():
            raise ValueError(f"pack_blob: dtype {a.dtype} is not float32 or float64")
    meta = dict(header, arrays=[{"dtype": a.dtype.str, "shape": list(a.shape)} for a in arrays])
    text = json.dumps(meta, separators=(",", ":")).encode()
    return b"".join(
        [BLOB_MAGIC, struct.pack("<I", len(text)), text, *(a.tobytes() for a in arrays)]
    )


def unpack_blob(data: bytes) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Inverse of `pack_blob`; ValueError for anything malformed."""
    if len(data) < 8 or data[:4] != BLOB_MAGIC:
        raise ValueError(f"not a checkpoint message ({len(data)} bytes, magic {data[:4]!r})")
    (n,) = struct.unpack_from("<I", data, 4)
    try:
        header = json.loads(data[8 : 8 + n])
        specs = header.pop("arrays")
        at, arrays = 8 + n, []
        for spec in specs:
            dtype = np.dtype(spec["dtype"])
            shape = tuple(int(v) for v in spec["shape"])
            if dtype not in _ITEM_DTYPES.values() or any(v < 0 for v in shape):
                raise ValueError(f"checkpoint message: array {spec}")
            size = math.prod(shape) * dtype.itemsize
            if at + size > len(data):
                raise ValueError("checkpoint message: arrays run past the end")
            arrays.append(np.frombuffer(data, dtype, math.prod(shape), at).reshape(shape).copy())
            at += size
    except (KeyError, TypeError, AttributeError, RecursionError, UnicodeDecodeError) as exc:
        raise ValueError(f"checkpoint message: {exc!r}") from exc
    if at != len(data) or not isinstance(header, dict):
        raise ValueError(f"checkpoint message: {len(data) - at} bytes left over")
    return header, arrays


@dataclasses.dataclass(frozen=True)
class Part:
    """One worker's share of one frame (see `encode_part`)."""

    seq: int
    index: int
    time: float  # [s]
    first: int  # first partition
    end: int  # one past the last partition
    partition_count: int
    vertex_start: int
    model_vertex_count: int
    resets: int
    steps: int
    base_pos: np.ndarray  # [m] (3,)
    base_quat: np.ndarray  # (4,) w, x, y, z
    # max_stretch, max_speed, max_penetration, solver_residual (NaN: not measured, or a
    # solver that does not iterate)
    measures: tuple[float, float, float, float]
    positions: np.ndarray  # [m] (vertex_count, 3), model dtype
    session: str = ""  # the coordinator session whose tick this answers


def encode_part(
    sim: PartSource,
    frame: Frame,
    *,
    seq: int,
    measures: tuple[float, float, float, float] | None = None,
    session: str = "",
) -> bytes:
    """The part message of `frame` (a frame of `sim`) for tick `seq` of coordinator
    `session`: header, then its vertices raw."""
    a, b = sim.vertex_range
    first, end = sim.partition_range
    positions = np.ascontiguousarray(frame.positions[a:b])
    itemsize = positions.dtype.itemsize
    if itemsize not in _ITEM_DTYPES:
        raise ValueError(f"positions dtype {positions.dtype} not float32 or float64")
    stretch, speed, depth, residual = measures if measures is not None else (math.nan,) * 4
    header = _PART.pack(
        PART_MAGIC,
        _PART.size,
        session.encode("ascii", "replace")[:16].ljust(16, b"\0"),
        int(seq),
        int(frame.index),
        float(frame.time),
        first,
        end,
        sim.full_model.partition_count,
        itemsize,
        a,
        b - a,
        sim.full_model.vertex_count,
        int(sim.stats.nonfinite_resets + sim.stats.runaway_resets),  # guard resets, both kinds
        int(sim.stats.steps),
        *np.asarray(frame.base_pos, dtype=np.float64).tolist(),
        *np.asarray(frame.base_quat, dtype=np.float64).tolist(),
        stretch,
        speed,
        depth,
        residual,
    )
    return header + positions.astype(positions.dtype.newbyteorder("<"), copy=False).tobytes()


def decode_part(data: bytes) -> Part:
    """Read a part message; raises ValueError for anything malformed."""
    if len(data) < _PART.size or data[:4] != PART_MAGIC:
        raise ValueError(f"not a part message ({len(data)} bytes, magic {data[:4]!r})")
    fields = _PART.unpack_from(data, 0)
    (_, header_len, raw_session, seq, index, t, first, end, pcount, itemsize, start, count,
     vtotal) = fields[:13]  # fmt: skip
    resets, steps = fields[13], fields[14]
    base_pos = np.array(fields[15:18])
    base_quat = np.array(fields[18:22])
    measures = (float(fields[22]), float(fields[23]), float(fields[24]), float(fields[25]))
    session = raw_session.rstrip(b"\0").decode("ascii", "replace")
    dtype = _ITEM_DTYPES.get(itemsize)
    if dtype is None or header_len < _PART.size:
        raise ValueError(f"part: bad itemsize {itemsize} or header length {header_len}")
    if len(data) - header_len != count * 3 * itemsize or start + count > vtotal:
        raise ValueError(f"part: {len(data) - header_len} bytes for {count} vertices")
    positions = np.frombuffer(data, dtype=dtype, count=count * 3, offset=header_len)
    return Part(
        seq=seq,
        index=index,
        time=t,
        first=first,
        end=end,
        partition_count=pcount,
        vertex_start=start,
        model_vertex_count=vtotal,
        resets=resets,
        steps=steps,
        base_pos=base_pos,
        base_quat=base_quat,
        measures=measures,
        positions=positions.reshape(count, 3),
        session=session,
    )
