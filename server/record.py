"""MCAP recording: an in-process recorder sink, `hairsim record`, and the serve hooks.

A recording is an MCAP file (https://mcap.dev) with zstd-compressed chunks and these
records (docs/RECORDING.md describes them for readers in other languages):

    topic /hairsim/frame    schema "hairsim.Frame" (encoding "hairsim-wire", the layout as
                            text), message encoding "hairsim-frame-v1": one frame in the
                            wire format of docs/WIRE.md (sim.frame.encode_frame)
    topic /hairsim/control  schema "hairsim.Control" (jsonschema), message encoding "json":
                            {"frame": k, "time": t, "edits": [...]}, the edits that
                            Simulation applied before computing frame k
    topic /hairsim/stats    schema "hairsim.Stats" (jsonschema), message encoding "json"
    topic /hairsim/points   (optional, --foxglove) schema "foxglove.PointCloud"
                            (jsonschema), message encoding "json": the vertices as points
                            coloured per strand, so the file opens in Foxglove
    attachment scene.toml   the scene file's text
    metadata "hairsim"      the info object (scene, strand_offsets, colors, wire_version,
                            frame_dt, ...), each value JSON-encoded (MCAP metadata values
                            are strings)
    metadata "hairsim.end"  written by a clean finish: frames written and dropped, error

Log time (and publish time) is the simulated time in ns. The chunk size is one second of
frames (frame bytes x frame rate) or CHUNK_SIZE_MAX (4 MiB), whichever is smaller, and a
chunk is also closed after a second of wall time without messages, so at most about one
second of data is ever in an unfinished chunk:
a recorder killed with SIGKILL loses that chunk and nothing before it (server.replay reads
every complete chunk of such a file).

`SinkMcap` never blocks the loop (a full queue drops frames and counts them) unless it is
made with when_full="block" (headless `hairsim record`, which must be lossless). I/O
errors (a full disk, no permission) are logged, stop the recording and never reach the
caller: the simulation runs on.
"""

from __future__ import annotations

import argparse
import base64
import collections
import contextlib
import ctypes
import errno
import json
import logging
import math
import os
import re
import stat
import struct
import sys
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

from sim.frame import DTYPE_CODES, WIRE_VERSION, Frame, encode_frame

__all__ = [
    "ATTACHMENT_SCENE",
    "CHUNK_SIZE_MAX",
    "FOXGLOVE_POINTCLOUD_SCHEMA",
    "FRAME_MESSAGE_ENCODING",
    "FRAME_SCHEMA_NAME",
    "METADATA_END",
    "METADATA_INFO",
    "TOPIC_CONTROL",
    "TOPIC_FOXGLOVE",
    "TOPIC_FRAME",
    "TOPIC_STATS",
    "ZSTD_LEVELS",
    "RecordControl",
    "SinkMcap",
    "WriterMcap",
    "build_info",
    "decode_metadata",
    "encode_metadata",
    "foxglove_point_cloud",
    "mcap_writer",
    "register",
    "start_recording",
]

log = logging.getLogger("hairsim.record")

WireDtype = Literal["float32", "float16", "uint16"]

TOPIC_FRAME = "/hairsim/frame"
TOPIC_CONTROL = "/hairsim/control"
TOPIC_STATS = "/hairsim/stats"
TOPIC_FOXGLOVE = "/hairsim/points"
FRAME_SCHEMA_NAME = "hairsim.Frame"
FRAME_SCHEMA_ENCODING = "hairsim-wire"
FRAME_MESSAGE_ENCODING = "hairsim-frame-v1"
"""Message encoding of /hairsim/frame: the `HSF1` wire format, any header version."""
ATTACHMENT_SCENE = "scene.toml"
METADATA_INFO = "hairsim"
METADATA_END = "hairsim.end"
RECORDING_FORMAT = 1
"""Version of this file layout (topics, metadata keys); stored in the info object."""

ZSTD_LEVELS: dict[WireDtype, int] = {"float32": -1, "float16": 1, "uint16": -1}
"""zstd level of a recording's chunks, by its frames' dtype. Measured on head frames
(docs/RECORDING.md, *Cost and pace*): zstd shrinks float16 positions by 15 % at level 1
(~1 GB/s here), float32 ones by 9 % for 1.2 ms more CPU a frame than level -1 (which
stores them, at ~4 GB/s: what recording float32 under 10 % of the loop's time takes),
uint16 ones by 0.7 %. Level 3, the `mcap` package Writer's, is 2-4x slower than 1 for
1-3 % more."""
_OP_MESSAGE, _OP_CHUNK = 0x05, 0x06  # MCAP opcodes
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MESSAGE_OVERHEAD = _MESSAGE_HEADER.size  # 31 bytes of a message record besides its data
_CHUNK_HEADER = struct.Struct("<BQQQQII4sQ")  # ..., size, crc 0, "zstd", compressed length
_FOOTER_HEAD = struct.Struct("<BQQQ")  # opcode, length, summary start, offsets start
_MCAP_MAGIC = b"\x89MCAP0\r\n"
CHUNK_SIZE_MAX = 4 * 2**20
"""[bytes] Largest chunk (uncompressed). A reader decompresses a chunk whole (replaying
the head with one-second chunks, 90 MB, drifted 21 ms instead of 5 ms) and the writer
holds one in memory; zstd's window at these levels is at most a few MB, so bigger
chunks would not compress better anyway."""
_IDLE_FLUSH_S = 1.0  # [s] wall time without messages after which an open chunk is closed

FRAME_SCHEMA_TEXT = """hairsim.Frame: one frame in the hairsim wire format (docs/WIRE.md).
Little-endian. 0 magic "HSF1"; 4 u32 header length H; 8 u16 version; 10 u16 dtype
(1 float32, 2 float16, 3 uint16 quantised in the bounding box); 12 u64 frame index;
20 f64 simulated time [s]; 28 u32 vertex count V; 32 u32 strand count S;
36 f32x3 bbox min, 48 f32x3 bbox max (dtype 3 only); fields a reader does not know
may follow; positions (V x 3, row-major, the given dtype) start at byte H [m].
Strands: metadata "hairsim", key strand_offsets (S + 1 vertex offsets, root first).
"""

CONTROL_SCHEMA: dict[str, Any] = {
    "title": "hairsim.Control",
    "description": "Control edits applied by the simulation before computing frame `frame` "
    "(see server/commands.py for the vocabulary).",
    "type": "object",
    "properties": {
        "frame": {"type": "integer", "minimum": 0, "description": "frame index"},
        "time": {"type": "number", "description": "simulated time of that frame [s]"},
        "edits": {"type": "array", "items": {"type": "object"}},
    },
    "required": ["frame", "time", "edits"],
}

STATS_SCHEMA: dict[str, Any] = {
    "title": "hairsim.Stats",
    "description": "Loop statistics at a frame (SI units; wall_s [s], max_speed [m/s], ...).",
    "type": "object",
    "properties": {
        "frame": {"type": "integer", "minimum": 0},
        "time": {"type": "number", "description": "simulated time [s]"},
    },
    "required": ["frame", "time"],
}

_NUMERIC_FLOAT32 = 7  # foxglove.NumericType
_NUMERIC_UINT8 = 1


def _vector3_schema(title: str, keys: str) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": {k: {"type": "number"} for k in keys},
    }


# Foxglove's well-known schema "foxglove.PointCloud" in its JSON-schema form (the JSON
# message encoding: bytes are base64 strings). Foxglove recognises the schema by its exact
# name; the JSON encoding needs no protobuf dependency.
FOXGLOVE_POINTCLOUD_SCHEMA: dict[str, Any] = {
    "title": "foxglove.PointCloud",
    "description": "A collection of N-dimensional points, which may contain additional "
    "fields with information like normals, intensity, etc.",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "frame_id": {"type": "string"},
        "pose": {
            "title": "foxglove.Pose",
            "type": "object",
            "properties": {
                "position": _vector3_schema("foxglove.Vector3", "xyz"),
                "orientation": _vector3_schema("foxglove.Quaternion", "xyzw"),
            },
        },
        "point_stride": {"type": "integer", "minimum": 0},
        "fields": {
            "type": "array",
            "items": {
                "title": "foxglove.PackedElementField",
                "type": "object",
                "properties": {
                    "name": {"type": "string"},
                    "offset": {"type": "integer", "minimum": 0},
                    "type": {
                        "title": "foxglove.NumericType",
                        "oneOf": [
                            {"title": name, "const": code}
                            for code, name in enumerate(
                                (
                                    "UNKNOWN",
                                    "UINT8",
                                    "INT8",
                                    "UINT16",
                                    "INT16",
                                    "UINT32",
                                    "INT32",
                                    "FLOAT32",
                                    "FLOAT64",
                                )
                            )
                        ],
                    },
                },
            },
        },
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}

_POINT_DTYPE = np.dtype([("xyz", "<f4", (3,)), ("rgba", "u1", (4,))])  # 16 bytes a point
_POINT_FIELDS = [
    {"name": "x", "offset": 0, "type": _NUMERIC_FLOAT32},
    {"name": "y", "offset": 4, "type": _NUMERIC_FLOAT32},
    {"name": "z", "offset": 8, "type": _NUMERIC_FLOAT32},
    {"name": "red", "offset": 12, "type": _NUMERIC_UINT8},
    {"name": "green", "offset": 13, "type": _NUMERIC_UINT8},
    {"name": "blue", "offset": 14, "type": _NUMERIC_UINT8},
    {"name": "alpha", "offset": 15, "type": _NUMERIC_UINT8},
]


def foxglove_point_cloud(frame: Frame, vertex_rgba: np.ndarray | None) -> bytes:
    """A `foxglove.PointCloud` JSON message of a frame's vertices.

    Args:
        frame: positions [m], shape (vertex_count, 3).
        vertex_rgba: uint8 colours, shape (vertex_count, 4); None (or a different vertex
            count) draws every point in one hair colour.

    Returns:
        UTF-8 JSON: timestamp = simulated time, frame_id "world", identity pose,
        point_stride 16 (x, y, z float32 then red, green, blue, alpha uint8), data base64.
    """
    n = frame.vertex_count
    points = np.empty(n, dtype=_POINT_DTYPE)
    points["xyz"] = frame.positions
    if vertex_rgba is not None and vertex_rgba.shape == (n, 4):
        points["rgba"] = vertex_rgba
    else:
        points["rgba"] = (89, 56, 31, 255)
    ns = max(0, round(frame.time * 1e9))
    message = {
        "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
        "frame_id": "world",
        "pose": {
            "position": {"x": 0.0, "y": 0.0, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
        "point_stride": _POINT_DTYPE.itemsize,
        "fields": _POINT_FIELDS,
        "data": base64.b64encode(points.tobytes()).decode("ascii"),
    }
    return json.dumps(message, separators=(",", ":")).encode()


def _vertex_rgba(info: dict[str, Any]) -> np.ndarray | None:
    """Per-vertex uint8 RGBA from the info object's strand colours and offsets."""
    try:
        offsets = np.asarray(info["strand_offsets"], dtype=np.int64)
        colors = np.asarray(info["colors"], dtype=np.float64).reshape(-1, 3)
        counts = np.diff(offsets)
        if len(counts) != len(colors) or np.any(counts < 0):
            return None
        rgb = np.clip(np.rint(colors * 255.0), 0, 255).astype(np.uint8)
        rgba = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
        return np.repeat(rgba, counts, axis=0)
    except (KeyError, TypeError, ValueError):
        return None


# -- metadata -------------------------------------------------------------------------


def encode_metadata(info: dict[str, Any]) -> dict[str, str]:
    """The info object as MCAP metadata: every value JSON-encoded (values must be strings)."""
    return {str(k): json.dumps(v, separators=(",", ":")) for k, v in info.items()}


def decode_metadata(data: dict[str, str]) -> dict[str, Any]:
    """Inverse of `encode_metadata`; a value that is not JSON is kept as the string."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        try:
            out[k] = json.loads(v)
        except (TypeError, ValueError):
            out[k] = v
    return out


def build_info(
    sim: Any,
    *,
    dtype: WireDtype = "float32",
    base: dict[str, Any] | None = None,
    name: str | None = None,
) -> dict[str, Any]:
    """The info object of a recording: the service's `info` object plus recording keys.

    Args:
        sim: a `sim.simulation.Simulation` (its spec, model and frame index are read).
        dtype: the wire dtype the frames are recorded in.
        base: the service's info object (Loop.info()); when None it is made with
            `server.loop.info_json` (the same object a live service serves), so a
            replay's `info` queryable looks like a live one.
        name: the service name for a made info object (default: the scene's name).

    Returns:
        JSON-able dict with at least scene_name, strand_offsets (S + 1), colors (S x 3
        linear RGB 0..1), wire_version (and the service's keys, such as "scene", the
        parsed scene), plus dtype (= wire_dtype), frame_dt [s], frame_rate [Hz],
        vertex_count, strand_count, simulation (the effective solver settings, which
        `--verify` applies over the attached scene text), scene_source, start_frame,
        recording_format and format (the frame message encoding).
    """
    spec, model = sim.spec, sim.model
    s = spec.simulation
    if base is None:
        try:
            from server.loop import info_json
        except ImportError:  # the service module is optional for recording
            base = {}
        else:
            base = info_json(sim, name=name or spec.name, wire_dtype=dtype)
    info = dict(base)
    info.setdefault("scene", spec.name)
    info.update(
        {
            "scene_name": spec.name,
            "strand_offsets": [int(v) for v in model.strand_offsets],
            "colors": np.round(np.asarray(model.strand_color, dtype=np.float64), 5).tolist(),
            "wire_version": WIRE_VERSION,
            "wire_dtype": dtype,
            "dtype": dtype,
            "format": FRAME_MESSAGE_ENCODING,
            "recording_format": RECORDING_FORMAT,
            "frame_dt": float(sim.frame_dt),
            "frame_rate": 1.0 / float(sim.frame_dt),
            "vertex_count": int(model.vertex_count),
            "strand_count": int(model.strand_count),
            "simulation": {
                "integrator": s.integrator,
                "dt": s.dt,
                "substeps": s.substeps,
                "dtype": s.dtype,
                "partitions": s.partitions,
                "iterations": s.iterations,
                "order": s.order,
                "length_tolerance": s.length_tolerance,
                "collision_iterations": s.collision_iterations,
            },
            "scene_source": str(spec.source) if spec.source is not None else None,
            "start_frame": int(getattr(sim, "frame_index", 0)),
        }
    )
    return info


# -- the writer -----------------------------------------------------------------------


_WRITE_BEHIND_BYTES = 4 * 2**20
"""[bytes] Written data past which the OS is asked to write it to disk, and the range asked
before is waited for and dropped from the page cache. A recording streams GBs a minute
that nothing reads back soon; filling fresh page-cache pages instead cost the writer
thread ~3 ms per MB here (a 10 s head recording: 4.1 ms CPU a frame, 2.6 with this)."""
_SYNC_WAIT_BEFORE, _SYNC_WRITE, _SYNC_WAIT_AFTER = 1, 2, 4  # sync_file_range(2) flags
_SYNC_UNSUPPORTED = (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ESPIPE)


def _sync_file_range() -> Callable[[int, int, int, int], int] | None:
    """Linux's sync_file_range(2) through ctypes (the os module lacks it), or None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        function = ctypes.CDLL(None, use_errno=True).sync_file_range
    except (OSError, AttributeError):
        return None
    function.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    function.restype = ctypes.c_int
    return function


class _WriteBehind:
    """Keeps the page cache of a file written as a stream small: every
    `_WRITE_BEHIND_BYTES` the new data's writeback is started, and the range started the
    time before is waited for (written by then, at any disk speed that keeps up with the
    recording) and dropped from the cache, whose pages the next writes reuse."""

    def __init__(self, fd: int, sync_file_range: Callable[[int, int, int, int], int]) -> None:
        self._fd = fd
        self._sync_file_range = sync_file_range
        self._base = os.lseek(fd, 0, os.SEEK_CUR)  # file offset of output position 0
        self._started = 0  # [bytes] output position up to which writeback was started
        self._dropped = 0  # [bytes] output position up to which the pages were dropped

    @classmethod
    def of(cls, raw: Any) -> _WriteBehind | None:
        """For a regular file on Linux, else None."""
        sync_file_range = _sync_file_range()
        try:
            fd = raw.fileno()
            regular = stat.S_ISREG(os.fstat(fd).st_mode)
        except (AttributeError, OSError, ValueError):  # no file descriptor
            return None
        return cls(fd, sync_file_range) if sync_file_range is not None and regular else None

    def advance(self, position: int) -> bool:
        """Data was written up to output `position` [bytes]; False if the file system
        does not support writeback ranges (then stop calling). Raises OSError for an
        I/O error."""
        start, dropped = self._started, self._dropped
        if position - start < _WRITE_BEHIND_BYTES:
            return True
        if not self._sync(start, position - start, _SYNC_WRITE):
            return False
        if dropped < start:
            flags = _SYNC_WAIT_BEFORE | _SYNC_WRITE | _SYNC_WAIT_AFTER
            if not self._sync(dropped, start - dropped, flags):
                return False
            os.posix_fadvise(
                self._fd, self._base + dropped, start - dropped, os.POSIX_FADV_DONTNEED
            )
            self._dropped = start
        self._started = position
        return True

    def _sync(self, start: int, length: int, flags: int) -> bool:
        if self._sync_file_range(self._fd, self._base + start, length, flags) == 0:
            return True
        code = ctypes.get_errno()
        if code in _SYNC_UNSUPPORTED:
            return False
        raise OSError(code, f"sync_file_range: {os.strerror(code)}")


class _Output:
    """Unbuffered binary output with a position: each write reaches the OS at once.

    The MCAP writer writes only when it closes a chunk (or adds an attachment or
    metadata), so writing through at once costs a few system calls a second and
    leaves every finished chunk on disk if the process is killed. A regular file is
    written behind (`_WriteBehind`).
    """

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw
        self.position = 0  # [bytes] written so far
        self._behind = _WriteBehind.of(raw)

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data).cast("B")
        while view.nbytes:
            n = self._raw.write(view)
            if n is None:  # a non-blocking raw stream that took nothing
                n = 0
            if n == 0:
                time.sleep(0.001)
            view = view[n:]
            self.position += n
        if self._behind is not None and not self._behind.advance(self.position):
            self._behind = None
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        self._raw.flush()

    def close(self) -> None:
        self._raw.close()


class WriterMcap:
    """A chunked MCAP writer (https://mcap.dev/spec) with zstd chunks at a given level.

    The `mcap` package's Writer fixes zstd level 3 and copies each message three times
    on its way to the file; this one copies a message once, into a chunk buffer reused
    from chunk to chunk, and writes the compressed chunk straight to the output (zstd
    runs without the GIL). The file has what that Writer writes (schemas and channels in
    the first chunk, message and chunk indexes, the summary), so any MCAP reader opens
    it; records other than messages and chunks are made with the `mcap` package's record
    classes. One difference: a chunk's integrity check is zstd's content checksum
    (XXH64 of the chunk's records, which libzstd checks as it decompresses) instead of MCAP's
    CRC-32, whose field is 0 ("not computed", as the MCAP spec allows): zlib's CRC-32
    took a quarter of the writer's CPU (2.2 ms a head frame with it, 1.75 without).

    Args:
        output: a binary stream with write() and tell().
        chunk_size: [bytes] uncompressed size past which a chunk is closed.
        zstd_level: the chunks' zstd level (`ZSTD_LEVELS`; negative: faster, larger).
    """

    def __init__(self, output: Any, *, chunk_size: int, zstd_level: int) -> None:
        import zstandard

        self._output = output
        self._chunk_size = int(chunk_size)
        self._zstd = zstandard.ZstdCompressor(level=zstd_level, write_checksum=True)
        self._chunk = bytearray(self._chunk_size)  # grows once to the largest chunk
        self._used = 0  # [bytes] of `_chunk` holding the open chunk's records
        self._chunk_times: tuple[int, int] | None = None  # [ns] its first, last log time
        self._message_index: dict[int, list[tuple[int, int]]] = {}  # channel: (time, offset)
        self._times: tuple[int, int] | None = None  # [ns] the file's first, last log time
        self._message_counts: collections.Counter[int] = collections.Counter()
        self._schemas: list[Any] = []
        self._channels: list[Any] = []
        self._chunk_indexes: list[Any] = []
        self._attachment_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []

    def start(self, *, library: str) -> None:
        """The magic and the header record."""
        from mcap.records import Header

        self._output.write(_MCAP_MAGIC)
        self._write(Header(profile="", library=library))

    def add_attachment(
        self, *, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        """An attachment record (times [ns]), after the chunk in progress."""
        from mcap.records import Attachment, AttachmentIndex

        self.flush()
        offset = self._output.tell()
        self._write(
            Attachment(
                create_time=create_time,
                log_time=log_time,
                name=name,
                media_type=media_type,
                data=data,
            )
        )
        index = AttachmentIndex(
            offset=offset,
            length=self._output.tell() - offset,
            create_time=create_time,
            log_time=log_time,
            data_size=len(data),
            name=name,
            media_type=media_type,
        )
        self._attachment_indexes.append(index)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, after the chunk in progress."""
        from mcap.records import Metadata, MetadataIndex

        self.flush()
        offset = self._output.tell()
        self._write(Metadata(name=name, metadata=data))
        length = self._output.tell() - offset
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema record in the chunk in progress; returns its id (1, 2, ...)."""
        from mcap.records import Schema

        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._add_to_chunk(schema)
        return schema.id

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        """A channel record in the chunk in progress; returns its id (1, 2, ...)."""
        from mcap.records import Channel

        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=metadata or {},
        )
        self._channels.append(channel)
        self._add_to_chunk(channel)
        return channel.id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        """A message record in the chunk (log and publish time [ns]); the chunk is closed
        once it holds more than `chunk_size` bytes."""
        at = self._reserve(_MESSAGE_OVERHEAD + len(data))
        _MESSAGE_HEADER.pack_into(
            self._chunk, at, _OP_MESSAGE, self._used - at - 9, channel_id, sequence,
            log_time, publish_time,
        )  # fmt: skip
        self._chunk[at + _MESSAGE_OVERHEAD : self._used] = data
        self._message_index.setdefault(channel_id, []).append((log_time, at))
        self._message_counts[channel_id] += 1
        self._chunk_times = _span(self._chunk_times, log_time)
        self._times = _span(self._times, log_time)
        if self._used > self._chunk_size:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress if it has a message: compress it, write it and its
        message indexes."""
        if self._chunk_times is None:
            return
        from mcap.records import ChunkIndex, MessageIndex

        with memoryview(self._chunk)[: self._used] as records:
            compressed = self._zstd.compress(records)
        start, end = self._chunk_times
        offset = self._output.tell()
        header = _CHUNK_HEADER.pack(
            _OP_CHUNK, _CHUNK_HEADER.size - 9 + len(compressed), start, end, self._used, 0,
            len(b"zstd"), b"zstd", len(compressed),
        )  # fmt: skip
        self._output.write(header)
        self._output.write(compressed)
        index_start = self._output.tell()
        index_offsets = {}
        for channel_id, entries in self._message_index.items():
            index_offsets[channel_id] = self._output.tell()
            self._write(MessageIndex(channel_id=channel_id, records=entries))
        chunk_index = ChunkIndex(
            message_start_time=start,
            message_end_time=end,
            chunk_start_offset=offset,
            chunk_length=index_start - offset,
            message_index_offsets=index_offsets,
            message_index_length=self._output.tell() - index_start,
            compression="zstd",
            compressed_size=len(compressed),
            uncompressed_size=self._used,
        )
        self._chunk_indexes.append(chunk_index)
        self._used = 0
        self._chunk_times = None
        self._message_index = {}

    def finish(self) -> None:
        """Close the chunk; write the data end, the summary, the footer and the magic.
        The stream stays open."""
        from mcap.data_stream import RecordBuilder
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self.flush()
        self._write(DataEnd(data_section_crc=0))
        first, last = self._times or (0, 0)
        statistics = Statistics(
            attachment_count=len(self._attachment_indexes),
            channel_count=len(self._channels),
            channel_message_counts=dict(self._message_counts),
            chunk_count=len(self._chunk_indexes),
            message_count=sum(self._message_counts.values()),
            message_end_time=last,
            message_start_time=first,
            metadata_count=len(self._metadata_indexes),
            schema_count=len(self._schemas),
        )
        groups = {
            Opcode.SCHEMA: self._schemas,
            Opcode.CHANNEL: self._channels,
            Opcode.STATISTICS: [statistics],
            Opcode.CHUNK_INDEX: self._chunk_indexes,
            Opcode.ATTACHMENT_INDEX: self._attachment_indexes,
            Opcode.METADATA_INDEX: self._metadata_indexes,
        }
        summary_start = self._output.tell()
        summary = RecordBuilder()
        offsets = []
        for opcode, records in groups.items():
            group_start = summary.count
            for record in records:
                record.write(summary)
            length = summary.count - group_start
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + group_start,
                    group_length=length,
                )
            )
        offsets_start = summary_start + summary.count
        for summary_offset in offsets:
            summary_offset.write(summary)
        data = summary.end()
        # the footer's CRC covers the summary and the footer up to the CRC itself
        footer_head = _FOOTER_HEAD.pack(Opcode.FOOTER, 20, summary_start, offsets_start)
        crc = zlib.crc32(footer_head, zlib.crc32(data))
        self._output.write(data)
        self._write(
            Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc)
        )
        self._output.write(_MCAP_MAGIC)

    def _reserve(self, size: int) -> int:
        """Room for `size` bytes at the end of the open chunk; returns their offset."""
        at, self._used = self._used, self._used + size
        if self._used > len(self._chunk):
            self._chunk.extend(bytes(self._used - len(self._chunk)))
        return at

    def _add_to_chunk(self, record: Any) -> None:
        from mcap.data_stream import RecordBuilder

        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        at = self._reserve(len(data))
        self._chunk[at : self._used] = data

    def _write(self, record: Any) -> None:
        from mcap.data_stream import RecordBuilder

        builder = RecordBuilder()
        record.write(builder)
        self._output.write(builder.end())


def _span(span: tuple[int, int] | None, t: int) -> tuple[int, int]:
    """(first, last) widened to include t."""
    return (t, t) if span is None else (min(span[0], t), max(span[1], t))


@contextlib.contextmanager
def mcap_writer(
    output: Any, *, chunk_size: int, zstd_level: int, library: str = "hairsim"
) -> Iterator[WriterMcap]:
    """A `WriterMcap` that is always finished: `start()` on entry, `finish()` on exit,
    also when the body raised (a second error from finish after a failed write is
    logged, not raised over the first).

    Args:
        output: a binary stream with write() and tell().
        chunk_size: [bytes] uncompressed size at which a chunk is closed.
        zstd_level: the chunks' zstd level.
        library: the writer string in the MCAP header.
    """
    writer = WriterMcap(output, chunk_size=chunk_size, zstd_level=zstd_level)
    writer.start(library=library)
    try:
        yield writer
    except BaseException:
        try:
            writer.finish()
        except Exception as exc:  # the stream that failed the body fails finish too
            log.debug("finish after a failed recording: %s", exc)
        raise
    writer.finish()


@dataclass
class _Item:
    kind: Literal["frame", "control", "stats", "stop"]
    index: int = 0
    time: float = 0.0  # [s] simulated
    frame: Frame | None = None
    payload: bytes | None = None
    data: Any = None


class SinkMcap:
    """An in-process MCAP recorder: a sink with its own writer thread and a bounded queue.

    `offer(frame, payload)` queues the frame and returns at once; the writer thread
    encodes (when the payload is not in the recording's dtype), compresses and writes.
    With when_full="drop" (the default, for the real-time loop) a full queue drops the
    frame and counts it (`frames_dropped`); with "block" offer waits for room (headless
    recording, lossless). Control edits and stats are never dropped.

    An I/O error (ENOSPC, EACCES, ...) at open or while writing is logged and stored in
    `error`; the recording stops (later offers are ignored) and nothing is raised.

    Args:
        output: the file path, or an open binary stream (write/flush/close; closed by
            `close()`).
        info: the info object (see `build_info`): needs strand_offsets and colors for the
            Foxglove colours, vertex_count for the chunk size.
        scene_text: the scene file's text (attachment scene.toml).
        frame_dt: [s] simulated time between frames (sets the chunk size).
        dtype: wire dtype of the recorded frames.
        foxglove: add the /hairsim/points channel (foxglove.PointCloud, JSON).
        foxglove_rate: [Hz] simulated-time rate of the Foxglove channel (at most one
            point cloud per frame); 0 or less: every frame.
        queue_frames: frames the queue holds before it drops (or blocks); default two
            seconds of frames, at most `queue_bytes` of them.
        queue_bytes: [bytes] memory bound of the default queue length.
        when_full: "drop" or "block".
        controls_source: called in offer() (on the loop's thread) for the edits applied
            in the frame being offered (e.g. `lambda: sim.last_applied`); alternatively
            the producer calls `offer_control` before `offer`.
        stats_source: called in offer() once per `stats_period` of simulated time for a
            stats object (e.g. Loop.stats).
        stats_period: [s] simulated time between stats messages.
    """

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        info: dict[str, Any],
        scene_text: str,
        frame_dt: float,
        dtype: WireDtype = "float32",
        foxglove: bool = False,
        foxglove_rate: float = 10.0,
        queue_frames: int | None = None,
        queue_bytes: int = 256 * 2**20,
        when_full: Literal["drop", "block"] = "drop",
        controls_source: Callable[[], list[dict[str, Any]]] | None = None,
        stats_source: Callable[[], dict[str, Any]] | None = None,
        stats_period: float = 1.0,
    ) -> None:
        if dtype not in DTYPE_CODES:
            raise ValueError(f"dtype must be one of {sorted(DTYPE_CODES)}, got {dtype!r}")
        if not frame_dt > 0:
            raise ValueError(f"frame_dt must be > 0 s, got {frame_dt}")
        if when_full not in ("drop", "block"):
            raise ValueError(f"when_full must be 'drop' or 'block', got {when_full!r}")
        self.path = None if hasattr(output, "write") else Path(output)  # type: ignore[arg-type]
        self.info = dict(info, dtype=dtype)
        self.dtype: WireDtype = dtype
        self.frame_dt = float(frame_dt)
        self.foxglove = foxglove
        self.foxglove_rate = float(foxglove_rate)
        self.when_full = when_full
        self.controls_source = controls_source
        self.stats_source = stats_source
        self.stats_period = float(stats_period)
        self.error: str | None = None
        self.frames_offered = 0
        self.frames_written = 0
        self.frames_dropped = 0
        self.frames_repeated = 0  # same frame index offered again with no control: skipped
        self.bytes_written = 0  # [bytes] in the file so far
        self.chunks_written = 0
        self.writer_cpu_s = 0.0  # [s] CPU time of the writer thread
        self.end_info: dict[str, Any] = {}  # more counters for `hairsim.end` (the producer's)
        self._scene_text = scene_text
        self._items: collections.deque[_Item] = collections.deque()
        self._pending_frames = 0
        self._cond = threading.Condition()
        self._closed = False
        self._last_index: int | None = None
        self._controlled = False  # offer_control was called since the last offer
        self._next_stats_time = -math.inf
        self._next_foxglove_time = -math.inf
        self._rgba = _vertex_rgba(self.info) if foxglove else None
        self.chunk_size = self._chunk_size()
        if queue_frames is None:
            per_frame = self.chunk_size / max(1.0, round(1.0 / self.frame_dt))
            queue_frames = min(round(2.0 / self.frame_dt), int(queue_bytes // per_frame))
        self.queue_frames = max(4, int(queue_frames))
        self._output: _Output | None = None
        try:
            raw = open(output, "wb", buffering=0) if self.path is not None else output
            self._output = _Output(raw)  # type: ignore[arg-type]
        except OSError as exc:
            self._fail(f"cannot open {output}: {exc}")
            self._thread: threading.Thread | None = None
            return
        self._thread = threading.Thread(target=self._run, name="hairsim-mcap", daemon=True)
        self._thread.start()

    # -- producer side (the loop's thread) ---------------------------------------------
    def _chunk_size(self) -> int:
        """[bytes] one second of messages (frame bytes x frame rate, plus Foxglove), at
        most `CHUNK_SIZE_MAX`."""
        v = int(self.info.get("vertex_count", 0) or 0)
        item = 2 if self.dtype != "float32" else 4
        empty = Frame(index=0, time=0.0, positions=np.zeros((0, 3), np.float32))
        header = len(encode_frame(empty, dtype=self.dtype))  # this wire version's header
        per_frame = header + v * 3 * item + _MESSAGE_OVERHEAD
        fps = 1.0 / self.frame_dt
        if self.foxglove:
            cloud = 4 * (v * 16 + 2) // 3 + 600
            share = 1.0 if self.foxglove_rate <= 0 else min(1.0, self.foxglove_rate / fps)
            per_frame += int(cloud * share)
        frames = max(1.0, round(fps) - 0.5)  # close the chunk at the second's last frame
        return max(4096, min(CHUNK_SIZE_MAX, int(per_frame * frames)))

    name = "mcap"

    @property
    def offered(self) -> int:
        """Frames offered (FanOut.describe)."""
        return self.frames_offered

    @property
    def dropped(self) -> int:
        """Frames dropped because the queue was full (FanOut.dropped)."""
        return self.frames_dropped

    @property
    def running(self) -> bool:
        """True while the recording accepts frames (not closed, no error)."""
        return not self._closed and self.error is None

    def offer(self, frame: Frame, payload: bytes | None = None) -> None:
        """Queue a frame (and its wire bytes, if the caller has them); never raises.

        A frame with the index of the last one and no control edits (a paused loop
        offering the same instant again) is skipped: it would repeat the same data.
        """
        if not self.running:
            return
        try:
            edits = self.controls_source() if self.controls_source is not None else []
        except Exception as exc:
            log.warning("recorder: controls_source failed: %s", exc)
            edits = []
        edits = [e for e in edits if "record" not in e]
        if edits:
            self.offer_control(frame.index, frame.time, edits)
        self.frames_offered += 1
        controlled, self._controlled = self._controlled, False
        if frame.index == self._last_index and not edits and not controlled:
            self.frames_repeated += 1
            return
        self._last_index = frame.index
        if payload is not None and not self.foxglove and self._payload_fits(payload):
            frame_kept = None  # the bytes are all the writer needs: half the memory queued
        else:
            frame_kept = frame
        item = _Item("frame", index=frame.index, time=frame.time, frame=frame_kept, payload=payload)
        with self._cond:
            while self._pending_frames >= self.queue_frames:
                if self.when_full == "drop" or not self.running:
                    self.frames_dropped += 1
                    return
                self._cond.wait(0.1)
            self._items.append(item)
            self._pending_frames += 1
            self._cond.notify_all()
        if self.stats_source is not None and frame.time >= self._next_stats_time:
            self._next_stats_time = frame.time + self.stats_period
            try:
                self.offer_stats(frame.index, frame.time, self.stats_source())
            except Exception as exc:
                log.warning("recorder: stats_source failed: %s", exc)

    def _payload_fits(self, payload: bytes) -> bool:
        """The payload is a frame in this recording's dtype (byte 10 holds the dtype code)."""
        return len(payload) >= 12 and payload[10] == DTYPE_CODES[self.dtype]

    def offer_control(self, index: int, time_s: float, edits: list[dict[str, Any]]) -> None:
        """Record control edits applied before frame `index` (simulated time `time_s` [s])."""
        edits = [e for e in edits if "record" not in e]
        if edits and self.running:
            self._controlled = True  # the next offer records its frame even if repeated
            self._put(_Item("control", index=index, time=time_s, data=list(edits)))

    def offer_stats(self, index: int, time_s: float, stats: dict[str, Any]) -> None:
        """Record a stats object at frame `index` (simulated time `time_s` [s])."""
        if self.running:
            self._put(_Item("stats", index=index, time=time_s, data=dict(stats)))

    def _put(self, item: _Item) -> None:
        with self._cond:
            self._items.append(item)
            self._cond.notify_all()

    def close(self, timeout: float | None = 60.0) -> None:
        """Write what is queued, finish the file (summary, indexes) and close it.

        Idempotent. Waits at most `timeout` [s] for the writer thread.
        """
        with self._cond:
            if not self._closed:
                self._closed = True
                self._items.append(_Item("stop"))
                self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> SinkMcap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def summary(self) -> dict[str, Any]:
        """Counters: frames offered/written/dropped/repeated, bytes, chunks, error."""
        return {
            "path": str(self.path) if self.path is not None else None,
            "dtype": self.dtype,
            "frames_offered": self.frames_offered,
            "frames_written": self.frames_written,
            "frames_dropped": self.frames_dropped,
            "frames_repeated": self.frames_repeated,
            "bytes_written": self.bytes_written,
            "chunks_written": self.chunks_written,
            "chunk_size": self.chunk_size,
            "writer_cpu_s": self.writer_cpu_s,
            "error": self.error,
        }

    # -- writer thread ------------------------------------------------------------------
    def _fail(self, message: str) -> None:
        if self.error is None:
            self.error = message
            log.error("recording stopped: %s (the simulation runs on)", message)
        with self._cond:
            self._items.clear()
            self._pending_frames = 0
            self._cond.notify_all()

    def _next_item(self) -> _Item | None:
        with self._cond:
            if not self._items:
                self._cond.wait(_IDLE_FLUSH_S)
            if not self._items:
                return None
            item = self._items.popleft()
            if item.kind == "frame":
                self._pending_frames -= 1
                self._cond.notify_all()
            return item

    def _run(self) -> None:
        cpu0 = time.thread_time()
        output = self._output
        assert output is not None
        try:
            level = ZSTD_LEVELS[self.dtype]
            with mcap_writer(output, chunk_size=self.chunk_size, zstd_level=level) as writer:
                channels = self._start_file(writer)
                self.writer_cpu_s = time.thread_time() - cpu0
                self.bytes_written = output.position  # > 0: the file is started
                chunk_open = False
                seq: collections.Counter[str] = collections.Counter()
                while True:
                    item = self._next_item()
                    if item is None:  # a second of wall time with nothing: close the chunk
                        if chunk_open:
                            writer.flush()
                            chunk_open = False
                            self._count_chunk(output)
                        continue
                    if item.kind == "stop":
                        break
                    if self.error is not None:
                        break
                    before = output.position
                    self._write_item(writer, channels, item, seq)
                    chunk_open = True
                    if output.position != before:  # the writer closed a chunk
                        self._count_chunk(output)
                        chunk_open = False
                    self.writer_cpu_s = time.thread_time() - cpu0
                if self.error is None:
                    writer.add_metadata(
                        METADATA_END,
                        encode_metadata(
                            {
                                "frames_written": self.frames_written,
                                "frames_dropped": self.frames_dropped,
                                "frames_repeated": self.frames_repeated,
                                **self.end_info,
                            }
                        ),
                    )
            self._count_chunk(output)
        except OSError as exc:
            self._fail(f"write failed after {output.position} bytes: {exc}")
        except Exception as exc:  # never let the recorder take the loop down
            log.exception("recorder crashed")
            self._fail(f"recorder failed: {exc!r}")
        finally:
            self.writer_cpu_s = time.thread_time() - cpu0
            self.bytes_written = output.position
            try:
                output.close()
            except OSError as exc:
                self._fail(f"close failed: {exc}")

    def _count_chunk(self, output: _Output) -> None:
        self.bytes_written = output.position
        self.chunks_written += 1

    def _start_file(self, writer: Any) -> dict[str, int]:
        """Attachment, metadata, schemas and channels (written before any message)."""
        writer.add_attachment(
            create_time=time.time_ns(),
            log_time=0,
            name=ATTACHMENT_SCENE,
            media_type="application/toml",
            data=self._scene_text.encode("utf-8"),
        )
        writer.add_metadata(METADATA_INFO, encode_metadata(self.info))
        frame_schema = writer.register_schema(
            FRAME_SCHEMA_NAME, FRAME_SCHEMA_ENCODING, FRAME_SCHEMA_TEXT.encode()
        )
        control_schema = writer.register_schema(
            "hairsim.Control", "jsonschema", json.dumps(CONTROL_SCHEMA).encode()
        )
        stats_schema = writer.register_schema(
            "hairsim.Stats", "jsonschema", json.dumps(STATS_SCHEMA).encode()
        )
        channels = {
            "frame": writer.register_channel(
                TOPIC_FRAME,
                FRAME_MESSAGE_ENCODING,
                frame_schema,
                {"dtype": self.dtype, "wire_version": str(WIRE_VERSION)},
            ),
            "control": writer.register_channel(TOPIC_CONTROL, "json", control_schema),
            "stats": writer.register_channel(TOPIC_STATS, "json", stats_schema),
        }
        if self.foxglove:
            fox_schema = writer.register_schema(
                "foxglove.PointCloud",
                "jsonschema",
                json.dumps(FOXGLOVE_POINTCLOUD_SCHEMA).encode(),
            )
            channels["foxglove"] = writer.register_channel(TOPIC_FOXGLOVE, "json", fox_schema)
        return channels

    def _write_item(
        self,
        writer: Any,
        channels: dict[str, int],
        item: _Item,
        seq: collections.Counter[str],
    ) -> None:
        t_ns = max(0, round(item.time * 1e9))
        if item.kind == "frame":
            frame = item.frame
            payload = item.payload
            if payload is None or not self._payload_fits(payload):
                assert frame is not None
                payload = encode_frame(frame, dtype=self.dtype)
            writer.add_message(
                channels["frame"], t_ns, payload, t_ns, sequence=item.index & 0xFFFFFFFF
            )
            self.frames_written += 1
            if self.foxglove and frame is not None and item.time >= self._next_foxglove_time:
                if self.foxglove_rate > 0:
                    # fixed grid of sim times, so the rate holds whatever the frame rate
                    step = 1.0 / self.foxglove_rate
                    self._next_foxglove_time = (math.floor(item.time / step + 1e-9) + 1) * step
                cloud = foxglove_point_cloud(frame, self._rgba)
                writer.add_message(
                    channels["foxglove"], t_ns, cloud, t_ns, sequence=seq["foxglove"]
                )
                seq["foxglove"] += 1
        else:
            body = {"frame": int(item.index), "time": float(item.time)}
            if item.kind == "control":
                body["edits"] = item.data
            else:
                body.update(item.data)
            writer.add_message(
                channels[item.kind],
                t_ns,
                json.dumps(body, separators=(",", ":"), default=_json_default).encode(),
                t_ns,
                sequence=seq[item.kind],
            )
            seq[item.kind] += 1


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# -- serve hooks ----------------------------------------------------------------------


def _loop_simulation(loop: Any) -> Any:
    for name in ("sim", "simulation"):
        sim = getattr(loop, name, None)
        if sim is not None:
            return sim
    return None


def start_recording(
    loop: Any,
    path: str | Path,
    *,
    dtype: WireDtype = "float32",
    foxglove: bool = False,
    foxglove_rate: float = 10.0,
) -> SinkMcap:
    """Start recording a running `server.loop.Loop` to `path` (`hairsim serve --record`).

    Adds a `SinkMcap` (when_full="drop": it never slows the loop) to `loop.sinks`. The
    edits applied in each frame are read from the loop's simulation (`last_applied`) when
    the frame is offered, and `loop.stats()` is recorded once per simulated second.

    Returns:
        The sink; `sink.error` is set (and logged) when the file cannot be opened, in
        which case it was not added and the loop runs on unrecorded. Stop with
        `stop_recording(loop, sink)` or `sink.close()` after removing it.
    """
    sim = _loop_simulation(loop)
    base = dict(loop.info()) if callable(getattr(loop, "info", None)) else {}
    spec = getattr(loop, "spec", None) or getattr(sim, "spec", None)
    if sim is not None:
        info = build_info(sim, dtype=dtype, base=base)
    else:
        info = dict(base, dtype=dtype, wire_version=WIRE_VERSION, format=FRAME_MESSAGE_ENCODING)
    frame_dt = float(info.get("frame_dt") or (spec.simulation.frame_dt if spec else 1 / 60))
    text = getattr(spec, "text", "") or ""

    def controls() -> list[dict[str, Any]]:
        return list(getattr(sim, "last_applied", None) or [])

    stats = getattr(loop, "stats", None)
    sink = SinkMcap(
        path,
        info=info,
        scene_text=text,
        frame_dt=frame_dt,
        dtype=dtype,
        foxglove=foxglove,
        foxglove_rate=foxglove_rate,
        when_full="drop",
        controls_source=controls if sim is not None else None,
        stats_source=stats if callable(stats) else None,
    )
    if sink.error is None:
        _sinks_add(loop.sinks, sink)
        log.info("recording to %s", path)
        control = getattr(loop, "recorder", None)
        if isinstance(control, RecordControl) and control.sink is None:
            control.sink = sink  # so that {"record": {"stop": true}} stops --record too
    return sink


def stop_recording(loop: Any, sink: SinkMcap) -> dict[str, Any]:
    """Take `sink` off the loop's sinks and finish its file; returns `sink.summary()`."""
    _sinks_remove(loop.sinks, sink)
    sink.close()
    return sink.summary()


def _sinks_add(sinks: Any, sink: SinkMcap) -> None:
    for name in ("add", "append", "attach"):
        method = getattr(sinks, name, None)
        if callable(method):
            method(sink)
            return
    raise TypeError(f"{type(sinks).__name__} has no add(sink)")


def _sinks_remove(sinks: Any, sink: SinkMcap) -> None:
    for name in ("remove", "discard", "detach"):
        method = getattr(sinks, name, None)
        if callable(method):
            with contextlib.suppress(KeyError, ValueError):
                method(sink)
            return


_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$")


class RecordControl:
    """The Loop's recorder hook: `on_record(edit)` for `{"record": {...}}` commands.

    `{"record": {"start": "name.mcap"}}` starts recording into `directory` (a bare file
    name only: no path separators, no leading dot; ".mcap" is appended when missing; an
    existing file is not overwritten), `{"record": {"stop": true}}` stops. Only one
    recording at a time.

    Args:
        loop: the server.loop.Loop.
        directory: where remote-started recordings go.
        dtype, foxglove: as for `SinkMcap`.
    """

    def __init__(
        self,
        loop: Any,
        *,
        directory: str | Path = "recordings",
        dtype: WireDtype = "float32",
        foxglove: bool = False,
    ) -> None:
        self.loop = loop
        self.directory = Path(directory)
        self.dtype: WireDtype = dtype
        self.foxglove = foxglove
        self.sink: SinkMcap | None = None
        self._lock = threading.Lock()

    def start(self, path: str | Path) -> dict[str, Any]:
        """Start recording to `path` (any path: for the operator's --record)."""
        with self._lock:
            if self.sink is not None and self.sink.running:
                return {"ok": False, "error": f"already recording to {self.sink.path}"}
            sink = start_recording(self.loop, path, dtype=self.dtype, foxglove=self.foxglove)
            if sink.error is not None:
                return {"ok": False, "error": f"record: {sink.error}"}
            self.sink = sink
            return {"ok": True, "recording": str(path)}

    def stop(self) -> dict[str, Any]:
        """Stop the recording in progress; its summary, or an error when none runs."""
        with self._lock:
            sink, self.sink = self.sink, None
        if sink is None:
            return {"ok": False, "error": "record.stop: not recording"}
        summary = stop_recording(self.loop, sink)
        reply: dict[str, Any] = {"ok": summary["error"] is None, "recorded": summary}
        if summary["error"] is not None:
            reply["error"] = f"record: {summary['error']}"
        return reply

    def on_record(self, edit: dict[str, Any]) -> dict[str, Any]:
        """Handle a validated `{"record": {"start": NAME}}` or `{"record": {"stop": true}}`."""
        body = edit.get("record", edit)
        if body.get("stop"):
            return self.stop()
        name = body.get("start")
        if not isinstance(name, str) or not _SAFE_NAME.match(name) or ".." in name:
            return {
                "ok": False,
                "error": "record.start: expected a plain file name (letters, digits, '.', "
                f"'_', '-'; no directories), got {name!r}",
            }
        if not name.endswith(".mcap"):
            name += ".mcap"
        path = self.directory / name
        if os.path.lexists(path):  # a dangling symlink too: it would write outside the folder
            return {"ok": False, "error": f"record.start: {path} exists; choose another name"}
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return {"ok": False, "error": f"record.start: cannot create {self.directory}: {exc}"}
        return self.start(path)

    def __call__(self, edit: dict[str, Any]) -> dict[str, Any]:
        """`Loop.recorder` is called with the record edit: same as `on_record`."""
        return self.on_record(edit)

    def close(self) -> None:
        """Stop any recording (at service shutdown)."""
        if self.sink is not None:
            self.stop()


# -- hairsim record -------------------------------------------------------------------


def _load_controls(path: str | None) -> list[tuple[float, dict[str, Any]]]:
    """--controls FILE: a JSON list of {"time": seconds, "command": {...}}, validated."""
    from server.cli import CliError
    from server.commands import CommandError, parse_command

    if not path:
        return []
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CliError(f"--controls: cannot read {path}: {exc}") from exc
    if not isinstance(raw, list):
        raise CliError(f"--controls: {path} must hold a JSON list of {{time, command}}")
    out: list[tuple[float, dict[str, Any]]] = []
    for i, entry in enumerate(raw):
        if not isinstance(entry, dict) or set(entry) != {"time", "command"}:
            raise CliError(f'--controls[{i}]: expected {{"time": s, "command": {{...}}}}')
        t = entry["time"]
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
            raise CliError(f"--controls[{i}].time: expected a time >= 0 s, got {t!r}")
        try:
            edit = parse_command(entry["command"])
        except CommandError as exc:
            raise CliError(f"--controls[{i}].command: {exc}") from exc
        if "record" in edit:
            raise CliError(f"--controls[{i}].command: record commands are for serve")
        out.append((float(t), edit))
    out.sort(key=lambda e: e[0])
    return out


def cmd_record(args: argparse.Namespace) -> int:
    """`hairsim record`: simulate SCENE headless for --seconds and record every frame (or,
    with --connect, record a running service from the bus)."""
    from server.cli import CliError, _load_spec
    from sim.simulation import Simulation

    if args.foxglove_rate < 0:
        raise CliError(f"--foxglove-rate: must be >= 0 Hz, got {args.foxglove_rate}")
    if args.connect:
        return _cmd_record_bus(args)
    if args.name:
        raise CliError("--name: only with --connect (the service to record)")
    if args.seconds is None:
        args.seconds = 5.0
    if args.wire_dtype is None:
        args.wire_dtype = "float32"
    if not args.seconds > 0:
        raise CliError(f"--seconds: must be > 0, got {args.seconds}")
    out = _check_out(args.out)  # fail before the simulation is built, not after
    controls = _load_controls(args.controls)
    spec_args = argparse.Namespace(integrator=args.integrator, dt=args.dt, substeps=args.substeps)
    spec = _load_spec(args.scene or "head", spec_args)
    sim = Simulation(spec)
    sim.warm_up()
    for w in sim.stats.warnings:
        print(f"warning: {w}", file=sys.stderr)
    frame_count = max(1, round(args.seconds / sim.frame_dt))
    info = build_info(sim, dtype=args.wire_dtype)
    sink = SinkMcap(
        out,
        info=info,
        scene_text=spec.text,
        frame_dt=sim.frame_dt,
        dtype=args.wire_dtype,
        foxglove=args.foxglove,
        foxglove_rate=args.foxglove_rate,
        when_full="block",
    )
    if sink.error is not None:
        raise CliError(f"--out: {sink.error}")
    t0 = time.perf_counter()
    last_report = t0
    pending = collections.deque(controls)
    stats_every = max(1, round(1.0 / sim.frame_dt))  # once per simulated second
    with sink:
        first = sim.frame()
        sink.offer(first, encode_frame(first, dtype=args.wire_dtype))
        for i in range(frame_count):
            # a control at time t applies before step round(t / frame_dt): the run's clock
            # counts steps, so it keeps going while the simulation is paused
            while pending and pending[0][0] <= i * sim.frame_dt + 1e-9:
                sim.submit(pending.popleft()[1])
            frame = sim.step_frame()
            sink.offer_control(frame.index, frame.time, sim.last_applied)
            sink.offer(frame, encode_frame(frame, dtype=args.wire_dtype))
            now = time.perf_counter()
            if i == 0 or (i + 1) % stats_every == 0:
                sink.offer_stats(
                    frame.index,
                    frame.time,
                    {
                        "wall_s": now - t0,
                        "real_time_factor": frame.time / (now - t0) if now > t0 else 0.0,
                        "steps": sim.stats.steps,
                        "step_ms": sim.stats.step_seconds * 1e3,
                        "nonfinite_resets": sim.stats.nonfinite_resets,
                        "runaway_resets": sim.stats.runaway_resets,
                        "frames_dropped": sink.frames_dropped,
                        **sim.measure(),
                    },
                )
            if sink.error is not None:
                break
            if not args.quiet and now - last_report > 2.0:
                print(f"  {i + 1}/{frame_count} frames, t = {frame.time:.3f} s", file=sys.stderr)
                last_report = now
    summary = sink.summary()
    summary.update(
        {
            "scene": spec.name,
            "frames": frame_count + 1,
            "sim_s": sim.state.time,
            "wall_s": time.perf_counter() - t0,
            "file_bytes": out.stat().st_size if out.exists() else 0,
        }
    )
    if args.json:
        print(json.dumps(summary))
    elif not args.quiet:
        print(
            f"recorded {summary['frames_written']} frames ({summary['sim_s']:.3f} s simulated, "
            f"{summary['dtype']}) to {out}: {summary['file_bytes']} bytes in "
            f"{summary['chunks_written']} chunks",
            file=sys.stderr,
        )
    if sink.error is not None:
        print(f"hairsim record: error: recording stopped: {sink.error}", file=sys.stderr)
        return 1
    return 0


# -- hairsim record --connect: a recorder on the bus ----------------------------------


def bus_recording_info(
    service: dict[str, Any], *, dtype: WireDtype, start_frame: int
) -> dict[str, Any]:
    """The info object of a recording made on the bus, from the service's `info` object.

    The same keys as `build_info` gives an in-process recording: the service's keys plus
    dtype, format, recording_format, frame_dt (= dt x substeps) [s], frame_rate [Hz],
    simulation (the service's effective solver settings), scene_source (the shipped scene
    file when the service runs one of assets/scenes unchanged, so that its relative mesh
    paths resolve for `--verify`; else None: the file is on the service's side, its text is
    the attachment) and start_frame (the frame before the first one recorded: 0 when the
    recorder saw the service's first frame, which is what `--verify` needs).
    """
    from sim.scene import SCENES_DIR

    info = dict(service)
    shipped = SCENES_DIR / f"{service.get('scene_name')}.toml"
    try:
        same = shipped.is_file() and shipped.read_text(encoding="utf-8") == service.get(
            "scene_text"
        )
    except (OSError, UnicodeDecodeError, ValueError):
        same = False
    frame_dt = float(service["dt"]) * int(service["substeps"])
    simulation = service.get("simulation") or {
        k: service[k] for k in ("integrator", "dt", "substeps") if k in service
    }
    info.update(
        {
            "scene_name": service.get("scene_name", service.get("name", "scene")),
            "wire_version": WIRE_VERSION,
            "wire_dtype": dtype,
            "dtype": dtype,
            "format": FRAME_MESSAGE_ENCODING,
            "recording_format": RECORDING_FORMAT,
            "frame_dt": frame_dt,
            "frame_rate": 1.0 / frame_dt,
            "simulation": simulation,
            "scene_source": str(shipped) if same else None,
            "start_frame": int(start_frame),
        }
    )
    return info


class RecorderBus:
    """Records a service on the Zenoh bus to an MCAP file: the file an in-process
    recording makes, written by the same `SinkMcap` (made at the first frame).

    It subscribes to ``frame``, ``control/applied`` and ``stats`` under hairsim/<name>/
    before it asks for ``info``, so a recorder started before the service records from the
    service's first frame (a recording `hairsim replay --verify` accepts). The Zenoh
    callbacks only hand frames to the sink's bounded queue: when the disk cannot keep up
    the sink drops frames and counts them (`SinkMcap.frames_dropped`), and frames lost on
    the way (a congested link, a router restart) show as gaps in the frame indices
    (`frames_missed`, `gaps`). Subscriptions survive a router restart: Zenoh declares them
    again on the new link (server.bus).

    Each control arrives as ``{"seq", "frame", "edit"}`` and is written just before frame
    `frame`, as in-process. A frame whose ``control_seq`` names a control not received yet
    is held back until that control arrives or the next frame does (then it is written
    without it and counted in `controls_late`), so the file keeps controls before frames.

    Args:
        session: an open Zenoh session (the caller closes it after `close`).
        name: the service name.
        output: the MCAP file to write.
        dtype: the recording's wire dtype; None: the service's (no re-encoding).
        foxglove, foxglove_rate: as for `SinkMcap`.
        early_frames: frames kept while `info` is not known yet (older ones are dropped).
        max_pending_controls: controls kept waiting for their frame at most.
    """

    def __init__(
        self,
        session: Any,
        name: str,
        output: str | Path,
        *,
        dtype: WireDtype | None = None,
        foxglove: bool = False,
        foxglove_rate: float = 10.0,
        early_frames: int = 64,
        max_pending_controls: int = 10_000,
    ) -> None:
        from server.bus import Keys

        self.keys = Keys(name)
        self.output = Path(output)
        self.dtype = dtype
        self.foxglove = foxglove
        self.foxglove_rate = foxglove_rate
        self.max_pending_controls = int(max_pending_controls)
        self.info: dict[str, Any] | None = None
        self.sink: SinkMcap | None = None
        self.error: str | None = None
        self.frames_received = 0
        self.frames_missed = 0  # frame indices skipped between received frames
        self.gaps: list[tuple[int, int]] = []  # (last index before, first index after)
        self.controls_received = 0
        self.controls_refused = 0  # not a valid control message
        self.controls_late = 0  # a frame written before a control it was simulated with
        self.controls_dropped = 0  # more than max_pending_controls waiting
        self.stats_received = 0
        self._lock = threading.Lock()
        self._early: collections.deque[tuple[Frame, bytes]] = collections.deque(
            maxlen=max(1, int(early_frames))
        )
        self.early_dropped = 0
        self._controls: dict[int, list[dict[str, Any]]] = {}  # frame index -> edits
        self._pending_controls = 0
        self._seen_seq: int | None = None  # highest control seq received
        self._held: tuple[Frame, bytes] | None = None
        self._last_index: int | None = None
        self._closed = False
        self._session = session
        self._subs = [
            session.declare_subscriber(self.keys.frame, self._on_frame),
            session.declare_subscriber(self.keys.control_applied, self._on_control),
            session.declare_subscriber(self.keys.stats, self._on_stats),
        ]

    # -- set-up --------------------------------------------------------------------------
    def wait_info(self, timeout: float, *, poll: float = 0.5) -> dict[str, Any]:
        """Ask for the service's info until it answers (up to `timeout` [s]), then start
        writing (the frames that came first included). Raises BusError."""
        from server.bus import BusError, query_json

        deadline = time.monotonic() + timeout
        while True:
            try:
                info = query_json(self._session, self.keys.info, timeout=min(2.0, timeout))
                break
            except BusError:
                if time.monotonic() + poll >= deadline:
                    raise
                time.sleep(poll)
        with self._lock:
            self.info = info
            if self.dtype is None:
                dtype = info.get("wire_dtype", "float32")
                self.dtype = dtype if dtype in DTYPE_CODES else "float32"
            early, self._early = list(self._early), collections.deque()
            for frame, payload in early:
                self._frame(frame, payload)
        return info

    # -- Zenoh callbacks ---------------------------------------------------------------
    def _on_frame(self, sample: Any) -> None:
        from sim.frame import decode_frame

        payload = sample.payload.to_bytes()
        try:
            frame = decode_frame(payload)
        except ValueError:
            return
        with self._lock:
            self.frames_received += 1
            if self._closed:
                return
            if self.info is None:
                if len(self._early) == self._early.maxlen:
                    self.early_dropped += 1
                self._early.append((frame, payload))
                return
            self._frame(frame, payload)

    def _on_control(self, sample: Any) -> None:
        from server.commands import CommandError, parse_command

        try:
            body = json.loads(sample.payload.to_bytes())
            seq, index = int(body["seq"]), int(body["frame"])
            edit = parse_command(body["edit"])
        except (ValueError, KeyError, TypeError, CommandError, RecursionError):
            with self._lock:
                self.controls_refused += 1
            return
        with self._lock:
            self.controls_received += 1
            if self._pending_controls >= self.max_pending_controls:
                self.controls_dropped += 1
                return
            self._controls.setdefault(index, []).append(edit)
            self._pending_controls += 1
            self._seen_seq = seq if self._seen_seq is None else max(self._seen_seq, seq)
            held = self._held
            if held is not None and (held[0].control_seq or 0) <= self._seen_seq:
                self._held = None
                self._write(*held)

    def _on_stats(self, sample: Any) -> None:
        try:
            stats = json.loads(sample.payload.to_bytes())
            index, t = int(stats["frame"]), float(stats["time"])
        except (ValueError, KeyError, TypeError, RecursionError):
            return
        with self._lock:
            self.stats_received += 1
            if self.sink is not None and not self._closed:
                self.sink.offer_stats(index, t, stats)

    # -- under the lock ----------------------------------------------------------------
    def _frame(self, frame: Frame, payload: bytes) -> None:
        if self._held is not None:  # its control never came before the next frame
            held, self._held = self._held, None
            self.controls_late += 1
            self._seen_seq = max(self._seen_seq or 0, held[0].control_seq or 0)  # lost: go on
            self._write(*held)
        seq = frame.control_seq or 0
        if self._seen_seq is None:  # the first frame: earlier controls are not recorded
            self._seen_seq = seq
        if seq > self._seen_seq:
            self._held = (frame, payload)
            return
        self._write(frame, payload)

    def _write(self, frame: Frame, payload: bytes) -> None:
        if self.sink is None:
            if self.error is not None:
                return
            self._open(start_frame=frame.index - 1)
            if self.sink is None:
                return
        for index in sorted(k for k in self._controls if k <= frame.index):
            edits = self._controls.pop(index)
            self._pending_controls -= len(edits)
            if index > self.sink.info["start_frame"]:
                self.sink.offer_control(index, frame.time, edits)
        last = self._last_index
        if last is not None and frame.index > last + 1:
            self.frames_missed += frame.index - last - 1
            self.gaps.append((last, frame.index))
            if frame.index - last > 30:
                log.warning(
                    "record %s: frames %d-%d did not arrive (lost on the bus)",
                    self.keys.name, last + 1, frame.index - 1,
                )  # fmt: skip
        self._last_index = frame.index if last is None else max(last, frame.index)
        self.sink.offer(frame, payload)

    def _open(self, *, start_frame: int) -> None:
        assert self.info is not None and self.dtype is not None
        info = bus_recording_info(self.info, dtype=self.dtype, start_frame=max(0, start_frame))
        sink = SinkMcap(
            self.output,
            info=info,
            scene_text=str(self.info.get("scene_text") or ""),
            frame_dt=info["frame_dt"],
            dtype=self.dtype,
            foxglove=self.foxglove,
            foxglove_rate=self.foxglove_rate,
            when_full="drop",
        )
        if sink.error is not None:
            self.error = sink.error
            return
        self.sink = sink
        log.info("record %s: recording from frame %d to %s", self.keys.name, start_frame + 1,
                 self.output)  # fmt: skip

    # -- end ---------------------------------------------------------------------------
    def close(self) -> dict[str, Any]:
        """Stop taking frames, write what is held, finish the file; returns `summary()`."""
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        with self._lock:
            self._closed = True
            if self._held is not None:
                held, self._held = self._held, None
                self._write(*held)
            if self.sink is None and self.info is not None and self.error is None:
                self._open(start_frame=0)  # no frame came: still a valid (empty) recording
            sink = self.sink
            if sink is not None:
                sink.end_info = {
                    "frames_missed": self.frames_missed,
                    "gaps": [list(g) for g in self.gaps],
                    "controls_late": self.controls_late,
                }
        if sink is not None:
            sink.close()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        """The sink's counters (frames written, dropped, ...) and the bus's."""
        out: dict[str, Any] = dict(self.sink.summary()) if self.sink is not None else {
            "path": str(self.output), "frames_written": 0, "frames_dropped": 0,
            "error": self.error,
        }  # fmt: skip
        out.update(
            {
                "name": self.keys.name,
                "start_frame": self.sink.info["start_frame"] if self.sink is not None else None,
                "last_frame": self._last_index,
                "frames_received": self.frames_received,
                "frames_missed": self.frames_missed,
                "gaps": [list(g) for g in self.gaps],
                "early_dropped": self.early_dropped,
                "controls_received": self.controls_received,
                "controls_late": self.controls_late,
                "controls_refused": self.controls_refused,
                "controls_dropped": self.controls_dropped,
                "stats_received": self.stats_received,
            }
        )
        return out


def _cmd_record_bus(args: argparse.Namespace) -> int:
    """`hairsim record --connect EP --name N`: record a running service from the bus."""
    from server.bus import BusError, LinkWatch, check_name, open_session
    from server.cli import CliError
    from server.service import _exit_now_if_signalled, _until_signal

    given = [flag for flag, value in (("SCENE", args.scene), ("--controls", args.controls),
             ("--integrator", args.integrator), ("--dt", args.dt),
             ("--substeps", args.substeps)) if value is not None]  # fmt: skip
    if given:
        raise CliError(f"{', '.join(given)}: not used with --connect (the service simulates)")
    if not args.name:
        raise CliError("--connect needs --name NAME: the service to record (hairsim/NAME/)")
    try:
        name = check_name(args.name)
    except ValueError as exc:
        raise CliError(f"--name: {exc}") from exc
    if args.seconds is not None and not args.seconds > 0:
        raise CliError(f"--seconds: must be > 0, got {args.seconds}")
    out = _check_out(args.out)
    try:
        session = open_session(
            connect=args.connect,
            retry_for=args.connect_timeout,
            on_retry=lambda _: print(
                f"waiting for {', '.join(args.connect)} ...", file=sys.stderr, flush=True
            ),
        )
    except (BusError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    links = LinkWatch(session, f"record {name}")
    recorder = RecorderBus(
        session,
        name,
        out,
        dtype=args.wire_dtype,
        foxglove=args.foxglove,
        foxglove_rate=args.foxglove_rate,
    )
    stop = None
    try:
        try:
            info = recorder.wait_info(args.timeout)
        except BusError as exc:
            raise CliError(f"{exc} (waited {args.timeout:g} s)") from exc
        if not args.quiet:
            print(
                f"hairsim record: hairsim/{name}/ ({info.get('scene_name')}, "
                f"{info.get('vertex_count')} vertices) to {out}"
                + (f" for {args.seconds:g} s" if args.seconds else " until SIGINT/SIGTERM"),
                file=sys.stderr,
                flush=True,
            )
        with _until_signal(args.seconds) as stop:
            print("ready", flush=True)
            while not stop.wait(0.05):
                pass
    finally:
        summary = recorder.close()
        links.close()
        session.close()
    summary["bus"] = links.status()
    summary["file_bytes"] = out.stat().st_size if out.exists() else 0
    if args.json:
        print(json.dumps(summary))
    elif not args.quiet:
        print(
            f"recorded {summary['frames_written']} frames of hairsim/{name}/ to {out} "
            f"({summary['frames_missed']} missed on the bus, {summary['frames_dropped']} "
            f"dropped by the writer, {summary['bus']['losses']} connection losses)",
            file=sys.stderr,
        )
    if summary.get("error") is not None:
        print(f"hairsim record: error: {summary['error']}", file=sys.stderr)
        return 1
    if stop is not None:
        _exit_now_if_signalled(stop)
    return 0


def _check_out(path: str) -> Path:
    """--out: a file that can be written (created now, so a bad path fails at once)."""
    from server.cli import CliError

    out = Path(path)
    if out.is_dir():
        raise CliError(f"--out: {out} is a directory; give a file name such as run.mcap")
    try:
        out.open("wb").close()
    except OSError as exc:
        raise CliError(f"--out: cannot open {out}: {exc.strerror or exc}") from exc
    return out


def register(subparsers: Any) -> None:
    """Add `hairsim record` to the CLI."""
    p = subparsers.add_parser(
        "record",
        help="simulate a scene headless (or record a running service) to an MCAP file",
        description="Simulate SCENE headless for --seconds of simulated time as fast as the "
        "machine allows and record every frame to --out (MCAP, zstd chunks of about one "
        "second): /hairsim/frame (wire format, docs/WIRE.md), /hairsim/control (edits as "
        "applied, with their frame index), /hairsim/stats (JSON, once per simulated second), "
        "the scene text as attachment scene.toml and the info object as metadata 'hairsim'. "
        "Log time is simulated time. With --connect EP --name NAME (no SCENE) it records the "
        "service hairsim/NAME/ from the bus instead, for --seconds of wall time or until "
        "SIGINT/SIGTERM: the same file, from the frames, applied controls and stats the "
        "service publishes; it keeps recording across a router restart. See "
        "docs/RECORDING.md.",
    )
    p.add_argument(
        "scene", nargs="?", default=None, help="scene file or name (default: head; not with "
        "--connect)"
    )  # fmt: skip
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="simulated time [s] (default 5); with --connect: wall time to record [s] "
        "(default: until SIGINT/SIGTERM)",
    )
    p.add_argument("--out", required=True, help="the MCAP file to write")
    p.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help="record a running service from the bus: the router's or server's Zenoh "
        "endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument("--name", help="with --connect: the service's name (keys hairsim/NAME/)")
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="[s] with --connect: keep retrying an endpoint that does not answer yet (30)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="[s] with --connect: wait this long for the service's info (default 60)",
    )
    p.add_argument(
        "--dtype",
        dest="wire_dtype",
        choices=("float32", "float16", "uint16"),
        default=None,
        help="frame positions on file: float32 (exact; the default), float16 or uint16 "
        "quantised in each frame's bounding box (half the size; errors in docs/RECORDING.md); "
        "with --connect the default is the service's wire dtype",
    )
    p.add_argument(
        "--foxglove",
        action="store_true",
        help="add /hairsim/points (foxglove.PointCloud, JSON) so Foxglove shows the hair",
    )
    p.add_argument(
        "--foxglove-rate",
        type=float,
        default=10.0,
        help="point clouds per simulated second on /hairsim/points (default 10; 0: every frame)",
    )
    p.add_argument(
        "--controls",
        help='JSON file: a list of {"time": s, "command": {...}}; each command (as on the '
        'control queryable, e.g. {"wind": {"velocity": [5, 0, 0]}}) is applied before step '
        "round(time / frame period), so times count on while paused",
    )
    p.add_argument(
        "--integrator", choices=("explicit", "implicit", "pbd"), help="override the scene's"
    )
    p.add_argument("--dt", type=float, help="solver step [s] (overrides the scene)")
    p.add_argument("--substeps", type=int, help="solver steps per frame (overrides the scene)")
    p.add_argument("--json", action="store_true", help="print one JSON object of counters")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_record)
