"""Reading a recording: an index of what a file holds, recovering what it can.

`read_recording(path)` scans a recording made by server.record with the MCAP stream
reader, record by record in file order (no summary, no index, no log-time sort), so it
reads a complete file and one whose writer was killed alike: every complete chunk
is recovered. A truncated or corrupt tail ends the scan with a note in
`Recording.problems`; a chunk whose CRC or compression is bad is skipped with a note.
Frames are not kept in memory: each is found again by its chunk (read with os.pread
and decompressed on demand, a few chunks cached), so hour-long files replay too.
`Recording.truncated` says whether anything of the file was lost (no footer, a cut-off
or corrupt record, skipped messages) and `Recording.loss()` what: bytes, chunks and
frames, the simulated time spans lost and the last frame before the first loss.

Fatal problems raise `RecordingError` with a message that says what is wrong: not an
MCAP file, no hairsim channels, frames in a newer (incompatible) wire format, a missing
`hairsim` metadata record or `scene.toml` attachment, no decodable frame. The names of
the layout are server.mcap_format's; frame headers are read with `sim.frame.decode_header`.
"""

from __future__ import annotations

import collections
import io
import json
import logging
import os
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk

from server.mcap_format import (
    ATTACHMENT_SCENE,
    FRAME_MESSAGE_ENCODING,
    MCAP_MAGIC,
    METADATA_END,
    METADATA_INFO,
    TOPIC_CONTROL,
    TOPIC_FOXGLOVE,
    TOPIC_FRAME,
    TOPIC_STATS,
    decode_metadata,
    frame_encoding_version,
)
from sim.followers import read_follower_binding
from sim.frame import WIRE_VERSION, Frame, FrameDecodeError, decode_frame, decode_header

__all__ = [
    "ChunkEntry",
    "ControlEntry",
    "FrameEntry",
    "Recording",
    "RecordingError",
    "iter_frames",
    "read_recording",
]

log = logging.getLogger("hairsim.replay")

_CACHE_CHUNKS = 3
_CHUNK_TIMES = struct.Struct("<BQQQ")  # opcode, record length, message start/end time [ns]


class RecordingError(Exception):
    """A file that cannot be replayed at all; str() says what is wrong."""


@dataclass(frozen=True)
class FrameEntry:
    """Where one recorded frame is: its chunk and position, and its header fields."""

    seq: int  # position among all messages of the file (file order)
    chunk: int  # index into Recording.chunks
    slot: int  # position among the chunk's records
    log_time: int  # [ns] simulated time
    index: int  # frame index from the wire header
    time: float  # [s] simulated time from the wire header
    dtype: str  # wire dtype name
    version: int  # wire header version


@dataclass(frozen=True)
class ControlEntry:
    """Edits the simulation applied before computing frame `frame`."""

    seq: int
    frame: int
    time: float  # [s] simulated
    edits: list[dict[str, Any]]


@dataclass(frozen=True)
class ChunkEntry:
    offset: int  # [bytes] of the chunk record's opcode in the file
    length: int  # [bytes] of the whole record (opcode, length, body)
    start_time: int  # [ns] first message log time (-1: unknown, a header cut off)
    end_time: int  # [ns] last message log time (-1: unknown)


class _CountingReader:
    """A read-only file wrapper that knows how many bytes were consumed (record offsets).

    Deliberately not an io.RawIOBase: the stream reader would wrap one in a read-ahead
    buffer, and the position would no longer be the end of the last record.
    """

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.position = 0

    def read(self, size: int = -1) -> bytes:
        data = self._f.read(size)
        self.position += len(data)
        return data


@dataclass
class Recording:
    """What a recording holds, as far as it could be read.

    Attributes:
        path: the file.
        info: the `hairsim` metadata record, values decoded from JSON.
        scene_text: the `scene.toml` attachment.
        frames: every readable frame, file order (= the order they were produced).
        controls: every control message, file order.
        stats: every stats object, file order.
        chunks: every chunk record found (CRC-checked ones and skipped ones alike).
        problems: what could not be read (truncation, corruption, skipped chunks, notes).
        complete: the file ends with a footer (the writer finished it).
        end_info: the `hairsim.end` metadata (frames written/dropped) of a finished file.
        unread_from: [bytes] where reading stopped at a record cut off by the end of the
            file or at corrupt framing; None when the scan reached the end.
        cut_chunk: the chunk record cut off by the end of the file, from its header
            (length as declared, message times), when the header is in the file.
        bad_chunk_frames: frame messages in each corrupt chunk (by index into `chunks`),
            counted from the message indexes that follow it.
        bad_frame_count: frame messages in readable chunks that could not be decoded.
        skipped_messages: messages on channels defined in an unreadable chunk.
        summary_frames: frame messages the file's summary counts (None: no summary).
        summary_chunks: the chunks the file's summary indexes (empty: no summary).
    """

    path: Path
    info: dict[str, Any] = field(default_factory=dict)
    scene_text: str | None = None
    frames: list[FrameEntry] = field(default_factory=list)
    controls: list[ControlEntry] = field(default_factory=list)
    stats: list[dict[str, Any]] = field(default_factory=list)
    chunks: list[ChunkEntry] = field(default_factory=list)
    bad_chunks: list[int] = field(default_factory=list)
    topics: dict[str, int] = field(default_factory=dict)  # topic -> message count
    frame_encoding: str | None = None
    problems: list[str] = field(default_factory=list)
    complete: bool = False
    end_info: dict[str, Any] | None = None
    library: str = ""
    file_bytes: int = 0
    read_bytes: int = 0  # [bytes] up to the end of the last record read whole
    unread_from: int | None = None
    cut_chunk: ChunkEntry | None = None
    bad_chunk_frames: dict[int, int] = field(default_factory=dict)
    bad_frame_count: int = 0
    skipped_messages: int = 0
    summary_frames: int | None = None
    summary_chunks: list[ChunkEntry] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._fd: int | None = None
        self._cache: collections.OrderedDict[int, list[Any]] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._loading: dict[int, threading.Event] = {}
        self._order: list[int] | None = None

    @property
    def scene_name(self) -> str:
        """The recorded scene's name."""
        name = self.info.get("scene_name", self.info.get("scene"))
        return name if isinstance(name, str) else "scene"

    # -- frames -----------------------------------------------------------------------
    @property
    def play_order(self) -> list[int]:
        """Indices into `frames` sorted by log time (file order breaks ties)."""
        if self._order is None:
            self._order = sorted(
                range(len(self.frames)), key=lambda i: (self.frames[i].log_time, i)
            )
        return self._order

    @property
    def start_time(self) -> float:
        """[s] log time of the first frame."""
        return self.frames[self.play_order[0]].log_time * 1e-9 if self.frames else 0.0

    @property
    def duration(self) -> float:
        """[s] from the first to the last frame (simulated time)."""
        if not self.frames:
            return 0.0
        return self.frames[self.play_order[-1]].log_time * 1e-9 - self.start_time

    def frame_bytes(self, i: int) -> bytes:
        """The wire bytes of `frames[i]`."""
        entry = self.frames[i]
        return self._chunk_records(entry.chunk)[entry.slot].data

    def frame(self, i: int) -> Frame:
        """`frames[i]` decoded (positions float32 [m], shape (vertex_count, 3))."""
        return decode_frame(self.frame_bytes(i))

    def prefetch(self, chunk: int) -> None:
        """Load a chunk into the cache (from a helper thread, ahead of playback)."""
        if 0 <= chunk < len(self.chunks):
            self._chunk_records(chunk)

    def _chunk_records(self, chunk: int) -> list[Any]:
        while True:
            with self._lock:
                records = self._cache.get(chunk)
                if records is not None:
                    self._cache.move_to_end(chunk)
                    return records
                loading = self._loading.get(chunk)
                if loading is None:  # this thread loads it; others wait for it
                    loading = self._loading[chunk] = threading.Event()
                    break
            loading.wait()
        try:
            records = self._load_chunk(chunk)
            with self._lock:
                self._cache[chunk] = records
                while len(self._cache) > _CACHE_CHUNKS:
                    self._cache.popitem(last=False)
            return records
        finally:
            with self._lock:
                self._loading.pop(chunk, None)
            loading.set()

    def _load_chunk(self, chunk: int, *, validate: bool = False) -> list[Any]:
        entry = self.chunks[chunk]
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        data = os.pread(self._fd, entry.length, entry.offset)
        if len(data) != entry.length:
            raise RecordingError(f"{self.path}: changed while reading (chunk {chunk} is short)")
        record = Chunk.read(ReadDataStream(io.BytesIO(data[9:])))
        return breakup_chunk(record, validate_crc=validate)

    def close(self) -> None:
        """Close the file handle kept for reading frames (reopened when needed)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        with self._lock:
            self._cache.clear()

    @property
    def truncated(self) -> bool:
        """Something of the file was lost: no footer (the writer did not finish it), a
        record cut off or corrupt, messages that could not be read."""
        return bool(
            not self.complete
            or self.unread_from is not None
            or self.bad_chunks
            or self.bad_frame_count
            or self.skipped_messages
            or (self.summary_frames is not None and self.summary_frames > len(self.frames))
        )

    def loss(self) -> dict[str, Any]:
        """What of the file was lost, JSON-able (all zero / None for a whole file).

        Returns:
            {"footer": the file ends with one,
             "bytes_lost": [bytes] of the file not used: corrupt chunks and everything
                 from where reading stopped (a cut-off record, corrupt framing),
             "chunks_lost": chunks not read (corrupt, cut off, or after corrupt framing
                 where the summary indexes them),
             "frames_lost": frame messages lost from the file,
             "frames_lost_exact": whether that count is exact (from the summary or the
                 message indexes) or an estimate (a lost chunk's time span over the frame
                 interval; a lower bound when reading stopped at corrupt framing and no
                 summary says what followed),
             "lost_time_s": [[first, last], ...] [s] simulated time of lost chunks
                 (adjacent ones merged),
             "last_good_frame", "last_good_time_s": the last frame before the first
                 loss (file order; None when nothing before it was read)}.
            Frames a killed recorder had not yet written are in no file and not counted.
        """
        known = self._known_chunks()
        bad = set(self.bad_chunks)
        read_ok = {c.offset for i, c in enumerate(self.chunks) if i not in bad}
        lost = [c for c in known if c.offset not in read_ok]
        frames_lost, exact = self._frames_lost()
        first = [c.offset for c in lost]
        if self.unread_from is not None:
            first.append(self.unread_from)
        first_loss = min(first, default=None)
        before = [e for e in self.frames if first_loss is None
                  or self.chunks[e.chunk].offset < first_loss]  # fmt: skip
        good = before[-1] if before else None
        unread = 0 if self.unread_from is None else self.file_bytes - self.unread_from
        return {
            "footer": self.complete,
            "bytes_lost": unread + sum(self.chunks[i].length for i in self.bad_chunks),
            "chunks_lost": len(lost),
            "frames_lost": frames_lost,
            "frames_lost_exact": exact,
            "lost_time_s": _lost_spans(known, lost),
            "last_good_frame": good.index if good else None,
            "last_good_time_s": good.time if good else None,
        }

    def _known_chunks(self) -> list[ChunkEntry]:
        """Every chunk the file had: its summary's index, else the chunks found (and the
        one cut off)."""
        if self.summary_chunks:
            return sorted(self.summary_chunks, key=lambda c: c.offset)
        return list(self.chunks) + ([self.cut_chunk] if self.cut_chunk else [])

    def _frames_lost(self) -> tuple[int | None, bool]:
        """(frame messages lost, whether the count is exact): from the summary's count, else
        from the message indexes after corrupt chunks, else estimated from a lost chunk's
        time span (None: not even that is known)."""
        if self.summary_frames is not None:
            return max(self.summary_frames - len(self.frames), 0), True
        frame_dt = self.info.get("frame_dt")

        def estimate(c: ChunkEntry) -> int | None:
            if c.start_time < 0 or not (isinstance(frame_dt, int | float) and frame_dt > 0):
                return None
            return round((c.end_time - c.start_time) * 1e-9 / frame_dt) + 1

        exact = True
        frames_lost: int | None = self.bad_frame_count
        guesses = [self.bad_chunk_frames.get(i) for i in self.bad_chunks]
        if self.cut_chunk is not None:
            guesses.append(None)
        parts = [self.chunks[i] for i in self.bad_chunks] + (
            [self.cut_chunk] if self.cut_chunk else []
        )
        for n, c in zip(guesses, parts, strict=True):
            if n is None:
                exact = False
                n = estimate(c)
            if n is None:
                frames_lost = None
                break
            frames_lost += n
        if self.skipped_messages or (self.unread_from is not None and self.cut_chunk is None):
            exact = False
        return frames_lost, exact

    def summary(self) -> dict[str, Any]:
        """A JSON-able overview: counts, times, dtype, whether and what was lost,
        problems."""
        return {
            "path": str(self.path),
            "scene": self.scene_name,
            "complete": self.complete,
            "truncated": self.truncated,
            "lost": self.loss(),
            "frames": len(self.frames),
            "first_frame": self.frames[0].index if self.frames else None,
            "last_frame": self.frames[-1].index if self.frames else None,
            "duration_s": self.duration,
            "dtype": self.info.get("dtype"),
            "wire_version": self.info.get("wire_version"),
            "controls": len(self.controls),
            "stats": len(self.stats),
            "chunks": len(self.chunks),
            "bad_chunks": len(self.bad_chunks),
            "topics": self.topics,
            "file_bytes": self.file_bytes,
            "read_bytes": self.read_bytes,
            "end": self.end_info,
            "problems": self.problems,
        }


def _lost_spans(known: list[ChunkEntry], lost: list[ChunkEntry]) -> list[list[float]]:
    """[[first, last], ...] [s] simulated time of the lost chunks, adjacent ones merged."""
    spans: list[list[float]] = []
    previous = -2
    position = {c.offset: k for k, c in enumerate(known)}
    for c in lost:
        k = position[c.offset]
        if c.start_time < 0:
            continue
        if spans and k == previous + 1:
            spans[-1][1] = c.end_time * 1e-9
        else:
            spans.append([c.start_time * 1e-9, c.end_time * 1e-9])
        previous = k
    return spans


def read_recording(path: str | Path) -> Recording:
    """Scan a recording and index what can be read (see the module docstring).

    Raises:
        RecordingError: the file cannot be replayed at all (the message says why).
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc.strerror or exc}") from exc
    rec = Recording(path=path)
    with f:
        size = os.fstat(f.fileno()).st_size
        rec.file_bytes = size
        head = f.read(len(MCAP_MAGIC))
        if len(head) == 0:
            raise RecordingError(f"{path}: empty file, not an MCAP recording")
        if head != MCAP_MAGIC:
            raise RecordingError(
                f"{path}: not an MCAP file (it starts with {head[:8]!r}, an MCAP file with "
                f"{MCAP_MAGIC!r})"
            )
        # A finished file repeats its channels in the summary section: with them, chunks
        # whose channels were defined in a corrupt chunk can still be read; its statistics
        # and chunk index say what a damaged file lost.
        scan = _Scan(rec, _read_summary(f, size, rec))
        f.seek(0)
        counting = _CountingReader(f)
        reader = StreamReader(counting, emit_chunks=True, record_size_limit=max(size, 1))
        try:
            for record in reader.records:
                scan.take(record, counting.position)
        except Exception as exc:  # EndOfFile, McapError, struct.error, UnicodeDecodeError
            _stopped_at(rec, exc, f, scan.start, size)
    rec.skipped_messages = scan.unknown_channel
    rec.bad_frame_count = len(scan.bad_frames)
    if scan.unknown_channel:
        rec.problems.append(
            f"{scan.unknown_channel} messages on channels defined in an unreadable chunk skipped"
        )
    if scan.bad_frames:
        rec.problems.append(
            f"{len(scan.bad_frames)} frame messages could not be decoded (first: "
            f"{scan.bad_frames[0]})"
        )
    _check(rec, scan.channels, scan.bad_frames)
    return rec


class _Scan:
    """The state of one pass over a file's records, in file order: `take` each record
    with the file position after it."""

    def __init__(self, rec: Recording, channels: dict[int, Channel]) -> None:
        self.rec = rec
        self.channels = channels
        self.schemas: dict[int, str] = {}
        self.seq = 0  # messages indexed so far
        self.unknown_channel = 0  # messages on channels never defined
        self.bad_frames: list[str] = []
        self.start = len(MCAP_MAGIC)  # [bytes] where the record being read starts
        self.after_bad_chunk: int | None = None  # the message indexes after it count its frames

    def take(self, record: Any, end: int) -> None:
        rec = self.rec
        if isinstance(record, MessageIndex):
            channel = self.channels.get(record.channel_id)
            if self.after_bad_chunk is not None and channel and channel.topic == TOPIC_FRAME:
                rec.bad_chunk_frames[self.after_bad_chunk] = len(record.records)
        else:
            self.after_bad_chunk = None
            self._take(record, end)
        self.start = end
        rec.read_bytes = end

    def _take(self, record: Any, end: int) -> None:
        rec = self.rec
        if isinstance(record, Chunk):
            number = len(rec.chunks)
            rec.chunks.append(
                ChunkEntry(self.start, end - self.start, record.message_start_time,
                           record.message_end_time)
            )  # fmt: skip
            self.seq, skipped = _index_chunk(
                rec, number, record, self.schemas, self.channels, self.seq, self.bad_frames
            )
            self.unknown_channel += skipped
            if rec.bad_chunks and rec.bad_chunks[-1] == number:
                self.after_bad_chunk = number
        elif isinstance(record, Schema):
            self.schemas[record.id] = record.name
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):  # an unchunked file
            rec.problems.append("messages outside chunks (not written by hairsim) were skipped")
        elif isinstance(record, Attachment) and record.name == ATTACHMENT_SCENE:
            try:
                rec.scene_text = record.data.decode("utf-8")
            except UnicodeDecodeError:
                rec.problems.append("the scene.toml attachment is not UTF-8")
        elif isinstance(record, Metadata):
            if record.name == METADATA_INFO and not rec.info:
                rec.info = decode_metadata(record.metadata)
            elif record.name == METADATA_END:
                rec.end_info = decode_metadata(record.metadata)
        elif isinstance(record, Header):
            rec.library = record.library
        elif isinstance(record, Footer):
            rec.complete = True


def _stopped_at(rec: Recording, exc: Exception, f: IO[bytes], start: int, size: int) -> None:
    """Note why the scan stopped at the record starting at byte `start`: the end of an
    unfinished file, a record cut off by the end of the file, or corrupt framing."""
    if isinstance(exc, EndOfFile) and start >= size:
        rec.problems.append(
            f"the file ends after {size} bytes without a footer (the recorder did "
            f"not finish it: killed, crashed or out of disk); all "
            f"{len(rec.chunks)} chunks in it are complete and are played"
        )
    elif isinstance(exc, EndOfFile) or _cut_off(f, start, size):
        # a record cut off by the end of the file: the reader may also have failed
        # on its short length field or found its length larger than the file
        rec.unread_from = start
        rec.cut_chunk = _cut_chunk(f, start, size)
        rec.problems.append(
            f"the file ends inside a record at byte {start} of {size} (truncated: "
            f"the recorder was killed or the disk filled); the "
            f"{len(rec.chunks)} complete chunks before it are played"
        )
    else:
        rec.unread_from = start
        kind = type(exc).__name__ if not isinstance(exc, McapError) else "McapError"
        rec.problems.append(
            f"corrupt data at byte {start} of {size} ({kind}: {exc}); reading stops "
            f"there and what came before is played"
        )


def _read_summary(f: IO[bytes], size: int, rec: Recording) -> dict[int, Any]:
    """The Channel records of the summary section; its frame count and chunk index go to
    `rec.summary_frames` and `rec.summary_chunks`. Empty when there is none or it cannot
    be read: a truncated or damaged file is scanned without it."""
    try:
        f.seek(0)
        summary = SeekingReader(f, record_size_limit=max(size, 1)).get_summary()
    except Exception:  # no footer, a damaged summary: McapError, struct.error, ...
        return {}
    if summary is None:
        return {}
    channels = dict(summary.channels)
    if summary.statistics is not None:
        counts = summary.statistics.channel_message_counts
        rec.summary_frames = sum(
            n for cid, n in counts.items() if cid in channels and channels[cid].topic == TOPIC_FRAME
        )
    rec.summary_chunks = [
        ChunkEntry(c.chunk_start_offset, c.chunk_length, c.message_start_time,
                   c.message_end_time)
        for c in summary.chunk_indexes
    ]  # fmt: skip
    return channels


def _cut_off(f: IO[bytes], start: int, size: int) -> bool:
    """Whether the record at `start` runs past the end of a file that does not end with
    the MCAP magic (a cut-off file, not a corrupt one: a finished file ends with it)."""
    f.seek(max(size - len(MCAP_MAGIC), 0))
    if f.read(len(MCAP_MAGIC)) == MCAP_MAGIC:
        return False
    f.seek(start)
    head = f.read(9)
    return len(head) < 9 or start + 9 + int.from_bytes(head[1:9], "little") > size


def _cut_chunk(f: IO[bytes], start: int, size: int) -> ChunkEntry | None:
    """The chunk record at `start` that the end of the file cuts off, from its header:
    its declared length and message times, which are -1 when the file ends before them
    (None: not a chunk record)."""
    f.seek(start)
    head = f.read(_CHUNK_TIMES.size)
    if not head or head[0] != Opcode.CHUNK:
        return None
    if len(head) < _CHUNK_TIMES.size:
        length = int.from_bytes(head[1:9], "little") if len(head) >= 9 else size - start - 9
        return ChunkEntry(start, 9 + length, -1, -1)
    _, length, start_time, end_time = _CHUNK_TIMES.unpack(head)
    if start_time > end_time:
        return None
    return ChunkEntry(start, 9 + length, start_time, end_time)


def _index_chunk(
    rec: Recording,
    number: int,
    chunk: Any,
    schemas: dict[int, str],
    channels: dict[int, Any],
    seq: int,
    bad_frames: list[str],
) -> tuple[int, int]:
    """Index one chunk's messages into `rec`; returns (next seq, messages skipped)."""
    try:
        records = breakup_chunk(chunk, validate_crc=True)
    except Exception as exc:  # CRC mismatch, zstd error, a short record
        rec.bad_chunks.append(number)
        rec.problems.append(
            f"chunk {number} at byte {rec.chunks[number].offset} is corrupt "
            f"({type(exc).__name__}: {exc}); its messages are skipped"
        )
        return seq, 0
    skipped = 0
    for slot, r in enumerate(records):
        if isinstance(r, Schema):
            schemas[r.id] = r.name
            continue
        if isinstance(r, Channel):
            channels[r.id] = r
            continue
        if not isinstance(r, Message):
            continue
        channel = channels.get(r.channel_id)
        if channel is None:
            skipped += 1
            continue
        topic = channel.topic
        rec.topics[topic] = rec.topics.get(topic, 0) + 1
        seq += 1
        if topic == TOPIC_FRAME:
            rec.frame_encoding = rec.frame_encoding or channel.message_encoding
            if channel.message_encoding != FRAME_MESSAGE_ENCODING:
                continue  # reported by _check
            try:
                head = decode_header(r.data)
            except FrameDecodeError as exc:
                bad_frames.append(f"log time {r.log_time} ns: {exc}")
                continue
            rec.frames.append(
                FrameEntry(seq, number, slot, r.log_time, head.index, head.time, head.dtype,
                           head.version)
            )  # fmt: skip
        elif topic == TOPIC_CONTROL:
            try:
                body = json.loads(r.data)
                rec.controls.append(
                    ControlEntry(seq, int(body["frame"]), float(body["time"]), list(body["edits"]))
                )
            except (ValueError, KeyError, TypeError) as exc:
                rec.problems.append(f"a control message at {r.log_time} ns is unreadable: {exc}")
        elif topic == TOPIC_STATS:
            try:
                rec.stats.append(json.loads(r.data))
            except ValueError:
                rec.problems.append(f"a stats message at {r.log_time} ns is not JSON")
    return seq, skipped


def _check(rec: Recording, channels: dict[int, Any], bad_frames: list[str]) -> None:
    """Raise RecordingError for a file that cannot be replayed; add notes otherwise."""
    path = rec.path
    topics = sorted({c.topic for c in channels.values()})
    if rec.frame_encoding is None and not any(t.startswith("/hairsim/") for t in topics):
        if not rec.chunks and rec.problems:
            raise RecordingError(
                f"{path}: no complete chunk, so no frame can be recovered ({rec.problems[0]})"
            )
        found = ", ".join(topics) if topics else "none"
        if rec.problems:  # a hairsim recording whose channels were in what is unreadable
            raise RecordingError(
                f"{path}: no hairsim channel could be read (topics found: {found}): "
                f"{'; '.join(rec.problems)}"
            )
        raise RecordingError(
            f"{path}: no hairsim channels (expected {TOPIC_FRAME}; topics found: {found}): "
            f"not a hairsim recording"
        )
    encoding = rec.frame_encoding
    if encoding is None:
        encoding = next((c.message_encoding for c in channels.values() if c.topic == TOPIC_FRAME),
                        None)  # fmt: skip
    if encoding is not None and encoding != FRAME_MESSAGE_ENCODING:
        version = frame_encoding_version(encoding)
        if version is not None and version > 1:
            raise RecordingError(
                f"{path}: frames are in wire format {encoding!r}, newer than this reader's "
                f"{FRAME_MESSAGE_ENCODING!r} (an incompatible layout): upgrade hairsim to "
                f"replay it"
            )
        raise RecordingError(
            f"{path}: {TOPIC_FRAME} has message encoding {encoding!r}; this reader knows "
            f"{FRAME_MESSAGE_ENCODING!r}"
        )
    # what is missing may have been in what could not be read: say where that was
    found = f" ({'; '.join(rec.problems)})" if rec.problems else ""
    if not rec.info:
        raise RecordingError(
            f"{path}: no {METADATA_INFO!r} metadata record (scene, strand_offsets, colors, "
            f"wire_version): not a complete hairsim recording{found}"
        )
    if rec.scene_text is None:
        raise RecordingError(
            f"{path}: no {ATTACHMENT_SCENE!r} attachment: the scene is missing, so the "
            f"recording cannot be re-simulated or served with its scene{found}"
        )
    if not rec.frames:
        if bad_frames:
            raise RecordingError(f"{path}: no frame could be decoded ({bad_frames[0]})")
        raise RecordingError(f"{path}: the recording holds no frame{found}")
    version = rec.info.get("wire_version")
    newest = max(e.version for e in rec.frames)
    if (isinstance(version, int) and version > WIRE_VERSION) or newest > WIRE_VERSION:
        rec.problems.append(
            f"recorded with wire version {max(newest, int(version or 0))}, newer than this "
            f"reader's {WIRE_VERSION}: frames decode (new header fields are additive, "
            f"docs/WIRE.md) but fields added since are ignored"
        )
    if TOPIC_FOXGLOVE in rec.topics:
        pass  # Foxglove's channel plays in Foxglove; replay uses the frames
    _, why = read_follower_binding(rec.info)
    if why is not None:  # the frames still play: the guides alone
        rec.problems.append(f"follower data: {why}")


def iter_frames(rec: Recording) -> Iterator[Frame]:
    """Every frame of a recording in play order, decoded (for scripts and tests)."""
    for i in rec.play_order:
        try:
            yield rec.frame(i)
        except FrameDecodeError as exc:
            log.warning("frame %d: %s", rec.frames[i].index, exc)
