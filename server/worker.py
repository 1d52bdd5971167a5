"""Workers: the partitions of one simulation stepped in several processes, in lockstep.

Strands are independent (DESIGN §1), and every kernel loops over partitions given by
``partition_strand_offsets`` / ``partition_vertex_offsets``. A worker builds the whole
model and hands the solver, collision and constraint kernels a *slice* of those offsets
(its partitions), so it steps only its strands, with the very same arithmetic per strand
as a single process: the frames assembled from all workers equal a single-process run's
bit for bit, for the same scene and the same commands applied before the same frames.

Protocol (keys under ``hairsim/<name>/``, see server/bus.py):

    worker/<k>  queryable  -> {"partitions": [k, end], "partition_count": P, "fingerprint": ...}
    coordinator --tick {session, seq, edits, measure}--> every worker   (reliable, blocking)
    worker k    --part/<k> (header + its vertices, model dtype)--> coordinator

The coordinator (`SimulationDistributed`, used by ``hairsim serve --workers N``) discovers
workers whose partitions tile [0, P) and whose scene fingerprint matches, then sends tick 1,
2, ...; each tick carries the validated edits to apply before that frame. A worker steps
once per new tick and answers a repeated tick with its last part again (the coordinator
retries a tick whose parts did not all arrive in time). A worker that sees tick 1 of a new
coordinator session starts again from the scene's initial state; one that sees a later
tick of a session it did not start with cannot join (its state would differ) and says so.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import queue
import struct
import threading
import time
import uuid
from typing import TYPE_CHECKING, Any

import numpy as np

from server.bus import BusError, Keys
from server.commands import parse_command
from server.loop import RefusalLog
from sim.frame import Frame
from sim.model import Model
from sim.scene import SceneSpec
from sim.simulation import Simulation, StepStats

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "Part",
    "SimulationDistributed",
    "SimulationPartial",
    "Worker",
    "WorkerTimeoutError",
    "decode_part",
    "encode_part",
    "parse_partitions",
    "scene_fingerprint",
]

log = logging.getLogger("hairsim.worker")

PART_MAGIC = b"HSP2"
# magic, header length, coordinator session (16 ASCII bytes), seq, frame index, time, first
# partition, end partition (exclusive), partition count, itemsize, vertex start, vertex count,
# model vertex count, resets, steps, base position (3), base quaternion (4), max_stretch,
# max_speed, max_penetration
_PART = struct.Struct("<4sI16sQQdHHHHIIIIQ3d4d3d")
_ITEM_DTYPES = {4: np.dtype("<f4"), 8: np.dtype("<f8")}


class WorkerTimeoutError(BusError):
    """Parts missing for a tick after the timeout (a worker is gone or stalled)."""


def parse_partitions(text: str, partition_count: int) -> tuple[int, int]:
    """'0-3' (inclusive) or '5' -> (first, end) with end exclusive, checked against P."""
    try:
        if "-" in text:
            lo_text, hi_text = text.split("-", 1)
            lo, hi = int(lo_text), int(hi_text)
        else:
            lo = hi = int(text)
    except ValueError:
        raise ValueError(
            f"--partitions {text!r}: expected FIRST-LAST such as 0-3, or one index"
        ) from None
    if not 0 <= lo <= hi < partition_count:
        raise ValueError(
            f"--partitions {text!r}: must lie within 0-{partition_count - 1} "
            f"(the scene has {partition_count} partitions) with FIRST <= LAST"
        )
    return lo, hi + 1


def scene_fingerprint(spec: SceneSpec) -> str:
    """A hash of everything that decides the frames: the scene text and the effective
    simulation, hair and wind settings (command-line overrides included)."""
    text = "\n".join((spec.text, repr(spec.simulation), repr(spec.hair), repr(spec.wind)))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class SimulationPartial(Simulation):
    """A Simulation that steps only partitions [first, end) of its model.

    The model is built whole (so offsets, roots and colours are those of the full scene);
    the solver, collider and constraint kernels get the partition offsets sliced to this
    range, so the other strands are never touched. Rebuilds (hair edits) are sliced again.
    """

    def __init__(self, spec: SceneSpec, first: int, end: int) -> None:
        self.partition_range = (int(first), int(end))
        super().__init__(spec)

    def _set_model(self, model: Model) -> None:
        if model is getattr(self, "_sliced", None):
            model = self.full_model  # a solver change re-binds the current model: slice once
        first, end = self.partition_range
        if not 0 <= first < end <= model.partition_count:
            raise ValueError(
                f"partitions [{first}, {end}) outside the model's {model.partition_count}"
            )
        self.full_model = model
        sliced = dataclasses.replace(
            model,
            partition_strand_offsets=model.partition_strand_offsets[first : end + 1].copy(),
            partition_vertex_offsets=model.partition_vertex_offsets[first : end + 1].copy(),
        )
        self._sliced = sliced
        super()._set_model(sliced)

    @property
    def vertex_range(self) -> tuple[int, int]:
        """[start, stop) of the vertices this simulation steps."""
        offsets = self.model.partition_vertex_offsets
        return int(offsets[0]), int(offsets[-1])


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
    measures: tuple[float, float, float]  # max_stretch, max_speed, max_penetration (NaN: none)
    positions: np.ndarray  # [m] (vertex_count, 3), model dtype
    session: str = ""  # the coordinator session whose tick this answers


def encode_part(
    sim: SimulationPartial,
    frame: Frame,
    *,
    seq: int,
    measures: tuple[float, float, float] | None = None,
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
    stretch, speed, depth = measures if measures is not None else (math.nan,) * 3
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
        int(sim.stats.nonfinite_resets),
        int(sim.stats.steps),
        *np.asarray(frame.base_pos, dtype=np.float64).tolist(),
        *np.asarray(frame.base_quat, dtype=np.float64).tolist(),
        stretch,
        speed,
        depth,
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
    measures = (float(fields[22]), float(fields[23]), float(fields[24]))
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


class Worker:
    """Steps partitions [first, end) of a scene whenever the coordinator ticks.

    Args:
        spec: the scene (must match the coordinator's: checked by fingerprint).
        session: an open Zenoh session.
        first, end: partition range, end exclusive.
        name: the service name (key prefix).
    """

    def __init__(
        self, spec: SceneSpec, session: zenoh.Session, *, first: int, end: int, name: str
    ) -> None:
        import zenoh

        self.spec = spec
        self.session = session
        self.keys = Keys(name)
        self.first, self.end = first, end
        self.fingerprint = scene_fingerprint(spec)
        self.sim = SimulationPartial(spec, first, end)
        self.sim.warm_up()
        self._warm_other_integrators()
        self.coordinator: str | None = None
        self.last_seq = 0
        self.last_part: bytes | None = None
        self.ticks = 0
        self._log = RefusalLog(10.0)
        self._ticks: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._part_pub = session.declare_publisher(
            self.keys.part(first),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        # Callback: the coordinator sends tick n+1 only after part n arrived, so at most a
        # tick or two wait here (plus retries): bounded by the protocol.
        self._tick_sub = session.declare_subscriber(
            self.keys.tick, lambda s: self._ticks.put(s.payload.to_bytes())
        )
        self._announce = session.declare_queryable(self.keys.worker(first), self._on_announce)

    def _warm_other_integrators(self) -> None:
        """Compile the kernels of the integrators this scene does not start with, now: an
        ``integrator`` command must not stall a tick for a cold compile (seconds on a loaded
        machine, longer than the coordinator waits)."""
        current = self.spec.simulation.integrator
        for integrator in ("implicit", "pbd", "explicit"):
            if integrator == current:
                continue
            try:
                spec = self.spec.with_simulation(integrator=integrator)
                SimulationPartial(spec, self.first, self.end).warm_up()
            except Exception:  # only a head start: a failure here costs time later, no more
                log.debug("warm-up of %s kernels failed", integrator, exc_info=True)

    def describe(self) -> dict[str, Any]:
        """What the worker/<k> queryable answers."""
        return {
            "partitions": [self.first, self.end],
            "partition_count": self.sim.full_model.partition_count,
            "vertices": list(self.sim.vertex_range),
            "fingerprint": self.fingerprint,
            "scene": self.spec.name,
            "pid": os.getpid(),
            "coordinator": self.coordinator,
            "seq": self.last_seq,
        }

    def _on_announce(self, query: zenoh.Query) -> None:
        query.reply(self.keys.worker(self.first), json.dumps(self.describe()))

    def run(self, stop: threading.Event) -> None:
        """Serve ticks until `stop` is set."""
        while not stop.is_set():
            try:
                data = self._ticks.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.handle_tick(data)
            except Exception:
                if self._log.refused("tick failed"):
                    log.exception("worker %d-%d: tick failed", self.first, self.end - 1)

    def handle_tick(self, data: bytes) -> None:
        """Step (or resend) for one tick message."""
        tick = json.loads(data)
        if tick.get("fingerprint") != self.fingerprint:
            self._log.refused(
                f"tick: scene fingerprint {tick.get('fingerprint')!r} is not this worker's "
                f"{self.fingerprint!r} (start workers with the server's scene and options)"
            )
            return
        session, seq = str(tick["session"]), int(tick["seq"])
        if session != self.coordinator:
            if seq != 1:
                self._log.refused(
                    f"tick: coordinator {session} is at tick {seq}; a worker joins only at "
                    "tick 1 (restart the server to add workers)"
                )
                return
            if self.last_seq > 0:  # a new coordinator: start again from the scene
                log.info("new coordinator %s: restarting from the initial state", session)
                self.sim = SimulationPartial(self.spec, self.first, self.end)
            self.coordinator, self.last_seq, self.last_part = session, 0, None
        if seq == self.last_seq and self.last_part is not None:
            self._part_pub.put(self.last_part)  # the coordinator retries: same answer
            return
        if seq != self.last_seq + 1:
            self._log.refused(f"tick: got {seq} after {self.last_seq}; out of step, ignored")
            return
        # re-validated (anyone on the bus may put on tick), all before any is applied
        edits = [parse_command(edit) for edit in tick.get("edits", [])]
        for edit in edits:
            self.sim.submit(edit)
        frame = self.sim.step_frame()
        measures = None
        if tick.get("measure"):
            m = self.sim.measure()
            measures = (m["max_stretch"], m["max_speed"], m["max_penetration"])
        part = encode_part(self.sim, frame, seq=seq, measures=measures, session=session)
        self._part_pub.put(part)
        self.last_seq, self.last_part = seq, part
        self.ticks += 1

    def close(self) -> None:
        for entity in (self._announce, self._tick_sub, self._part_pub):
            try:
                entity.undeclare()
            except Exception:
                pass


class SimulationDistributed:
    """A `server.loop.Stepper` whose frames are assembled from workers' parts.

    It keeps a local `Simulation` of the scene that is never stepped: it holds the model,
    scene and controls for ``info`` (edits are applied to it as well), while the workers do
    the stepping. See the module docstring for the protocol.

    Args:
        spec: the scene (the workers must run the same one).
        session: an open Zenoh session.
        name: the service name (key prefix).
        timeout: [s] to wait for a tick's parts before retrying it.
        retries: re-sends of a tick before `step_frame` raises `WorkerTimeoutError` (the next
            call resumes the same tick: edits are never lost or applied twice).
        measure_every: ask workers to measure stretch/speed/penetration every this many ticks.
    """

    def __init__(
        self,
        spec: SceneSpec,
        session: zenoh.Session,
        *,
        name: str,
        timeout: float = 2.0,
        retries: int = 2,
        measure_every: int = 60,
    ) -> None:
        import zenoh

        self.local = Simulation(spec)
        self.session = session
        self.keys = Keys(name)
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.measure_every = max(1, int(measure_every))
        self.fingerprint = scene_fingerprint(spec)
        self.session_id = uuid.uuid4().hex[:16]
        self.stats = StepStats()
        self.last_applied: list[dict[str, Any]] = []
        self.workers: list[dict[str, Any]] = []
        self.missing: list[int] = []
        self.retried_ticks = 0
        self.seq = 0
        # a tick sent whose parts are missing: (seq, message, its edits)
        self._pending: tuple[int, bytes, list[dict[str, Any]]] | None = None
        self._gathered: dict[int, Part] = {}  # parts of tick `_gathered_seq` received so far
        self._gathered_seq = 0
        self._edits: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()
        self._parts: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._measures = {"max_stretch": 0.0, "max_speed": 0.0, "max_penetration": 0.0}
        self._tick_pub = session.declare_publisher(
            self.keys.tick,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )
        # Callback: at most one part per worker per tick is outstanding (lockstep).
        self._part_sub = session.declare_subscriber(
            self.keys.parts, lambda s: self._parts.put(s.payload.to_bytes())
        )

    # -- the Stepper interface ----------------------------------------------------------
    @property
    def spec(self) -> SceneSpec:
        return self.local.spec

    @property
    def model(self) -> Model:
        return self.local.model

    @property
    def base(self) -> Any:
        return self.local.base

    @property
    def control(self) -> Any:
        return self.local.control

    @property
    def frame_dt(self) -> float:
        return self.local.frame_dt

    def submit(self, edit: dict[str, Any]) -> None:
        self._edits.put(edit)

    def warm_up(self, timeout: float = 120.0) -> float:
        """Wait until workers covering every partition have announced themselves."""
        t0 = time.perf_counter()
        self.discover(timeout)
        return time.perf_counter() - t0

    def discover(self, timeout: float = 120.0) -> list[dict[str, Any]]:
        """Find workers whose partitions tile [0, P) with this scene; raises BusError."""
        P = self.local.model.partition_count
        deadline = time.monotonic() + timeout
        problems: list[str] = []
        while True:
            found: dict[int, dict[str, Any]] = {}
            problems = []
            for reply in self.session.get(self.keys.workers, timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    desc = json.loads(reply.ok.payload.to_bytes())
                    first, end = (int(v) for v in desc["partitions"])
                except (ValueError, KeyError, TypeError):
                    continue
                if desc.get("fingerprint") != self.fingerprint:
                    problems.append(f"worker {first}-{end - 1} runs another scene or options")
                    continue
                found[first] = desc
            covered, at = [], 0
            while at in found:
                covered.append(found[at])
                at = int(found[at]["partitions"][1])
            if at == P and len(covered) == len(found):
                self.workers = covered
                self.missing = []
                return covered
            self.missing = [p for p in range(P) if not any(
                d["partitions"][0] <= p < d["partitions"][1] for d in found.values()
            )]  # fmt: skip
            if time.monotonic() >= deadline:
                ranges = sorted(
                    f"{d['partitions'][0]}-{d['partitions'][1] - 1}" for d in found.values()
                )
                raise BusError(
                    f"workers for {self.keys.prefix}: found partitions {ranges or 'none'} of "
                    f"0-{P - 1}; missing {self.missing}" + (f"; {'; '.join(problems)}" if problems else "")
                )  # fmt: skip
            time.sleep(0.2)

    def step_frame(self) -> Frame:
        """Send the next tick (or resend a pending one), wait for its parts, assemble."""
        t0 = time.perf_counter()
        if self._pending is None:
            edits: list[dict[str, Any]] = []
            while True:
                try:
                    edits.append(self._edits.get_nowait())
                except queue.Empty:
                    break
            for edit in edits:
                self.local.apply(edit)  # never stepped: keeps scene, model, controls for info
            self.seq += 1
            tick = {
                "session": self.session_id,
                "seq": self.seq,
                "fingerprint": self.fingerprint,
                "edits": edits,
                "measure": self.seq == 1 or self.seq % self.measure_every == 0,
            }
            self._pending = (self.seq, json.dumps(tick).encode(), edits)
        seq, payload, edits = self._pending
        parts = self._collect(seq, payload)
        self._pending = None
        self.last_applied = edits
        frame = self._assemble(parts)
        wall = time.perf_counter() - t0
        self.stats.step_seconds = wall
        self.stats.wall_seconds += wall
        self.stats.frames += 1
        return frame

    def _collect(self, seq: int, payload: bytes) -> dict[int, Part]:
        P = self.local.model.partition_count
        # Parts gathered so far for this tick, kept across re-sends (and across calls, see
        # `step_frame`): a worker that answered need not answer again within the next try,
        # and a part of another tick or another coordinator's session is never taken.
        parts = self._gathered if self._gathered_seq == seq else {}
        self._gathered, self._gathered_seq = parts, seq
        for attempt in range(self.retries + 1):
            if attempt:
                self.retried_ticks += 1
            self._tick_pub.put(payload)
            deadline = time.monotonic() + self.timeout
            while True:
                at = 0
                while at in parts:
                    at = parts[at].end
                if at >= P:
                    self.missing = []
                    return parts
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                try:
                    data = self._parts.get(timeout=left)
                except queue.Empty:
                    break
                try:
                    part = decode_part(data)
                except ValueError:
                    continue
                if part.seq == seq and part.session == self.session_id:
                    parts[part.first] = part
            self.missing = [p for p in range(P) if not any(
                q.first <= p < q.end for q in parts.values()
            )]  # fmt: skip
        raise WorkerTimeoutError(
            f"tick {seq}: no part for partitions {self.missing} within "
            f"{self.timeout:g} s x {self.retries + 1} tries (is a worker down?)"
        )

    def _assemble(self, parts: dict[int, Part]) -> Frame:
        ordered = [parts[k] for k in sorted(parts)]
        head = ordered[0]
        V = head.model_vertex_count
        positions = np.empty((V, 3), dtype=head.positions.dtype)
        at = 0
        for part in ordered:
            if (part.index, part.time, part.model_vertex_count) != (head.index, head.time, V):
                raise BusError(
                    f"tick {part.seq}: workers disagree (frame {part.index} vs {head.index}, "
                    f"{part.model_vertex_count} vs {V} vertices)"
                )
            if part.vertex_start != at:
                raise BusError(f"tick {part.seq}: vertices {at}.. missing from the parts")
            count = part.positions.shape[0]
            positions[at : at + count] = part.positions
            at += count
        if at != V:
            raise BusError(f"tick {head.seq}: parts cover {at} of {V} vertices")
        self.stats.steps = max(p.steps for p in ordered)
        self.stats.nonfinite_resets = sum(p.resets for p in ordered)
        if not math.isnan(head.measures[0]):
            self._measures = {
                "max_stretch": max(p.measures[0] for p in ordered),
                "max_speed": max(p.measures[1] for p in ordered),
                "max_penetration": max(p.measures[2] for p in ordered),
            }
        return Frame(
            index=head.index,
            time=head.time,
            positions=positions,
            strand_count=self.local.model.strand_count,
            base_pos=head.base_pos,
            base_quat=head.base_quat,
        )

    def measure(self) -> dict[str, float]:
        """The workers' latest measures (taken every `measure_every` ticks)."""
        return dict(self._measures)

    def status(self) -> dict[str, Any]:
        """Workers, missing partitions and retried ticks, for the loop's stats."""
        return {
            "workers": [d["partitions"] for d in self.workers],
            "missing_partitions": list(self.missing),
            "retried_ticks": self.retried_ticks,
            "tick": self.seq,
        }

    def close(self) -> None:
        for entity in (self._part_sub, self._tick_pub):
            try:
                entity.undeclare()
            except Exception:
                pass
