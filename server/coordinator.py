"""The coordinator of `hairsim serve --workers N`: frames assembled from the parts of
`hairsim worker` processes, in lockstep (the protocol and its faults: server/worker.py)."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import queue
import time
import uuid
from typing import TYPE_CHECKING, Any

import numpy as np

from server.bus import BusError, Keys
from server.loop import RefusalLog
from server.worker import checkpoint_array_count, scene_fingerprint
from server.worker_format import Part, decode_part, pack_blob, unpack_blob
from sim.control import AppliedEdit, BaseEdit, Edit, WindEdit
from sim.frame import Frame
from sim.model import Model
from sim.scene import SceneSpec
from sim.simulation import Simulation, StepStats

if TYPE_CHECKING:
    import zenoh

__all__ = ["EditLog", "SimulationDistributed"]

log = logging.getLogger("hairsim.worker")  # the worker protocol's log, both sides


class EditLog:
    """The edits that decide a simulation's set-up, since its start, kept compactly.

    `snapshot()` is a list of edits that, applied in order to a freshly built simulation of
    the scene, gives the set-up (spec, model, base, controls) that all the edits gave:
    every edit of the model in order (hair, integrator, substeps, dt: each rebuilds it, and
    a hair property scales the per-strand values, so none may be merged), then one edit
    with the latest value of every control (wind, gravity, base pose, pause; independent
    of the model). ``step``, ``reset`` and ``ping`` change only the state (which a
    checkpoint carries) or nothing, and are left out.
    """

    def __init__(self) -> None:
        self._model: list[Edit] = []
        self._control: dict[str, Any] = {}  # Edit's control fields, the latest of each

    def add(self, edit: Edit) -> None:
        """Note one edit, as applied."""
        if edit.changes_model:
            self._model.append(
                Edit(hair=edit.hair, integrator=edit.integrator, substeps=edit.substeps, dt=edit.dt)
            )
        c = self._control
        if edit.wind is not None:
            c["wind"] = _merged(c.get("wind"), edit.wind)
        if edit.gravity is not None:
            c["gravity"] = edit.gravity
        if edit.base is not None:  # as apply() does: scripted unless it says so, off
            base = dataclasses.replace(edit.base, scripted=bool(edit.base.scripted))
            c["base"] = _merged(c.get("base"), base)
        if edit.pause is not None:
            c["pause"] = edit.pause

    def snapshot(self) -> list[Edit]:
        """The set-up edits now (Edits are frozen: later edits do not change it)."""
        return [*self._model, Edit(**self._control)] if self._control else list(self._model)


def _merged(old: WindEdit | BaseEdit | None, new: Any) -> Any:
    """`new`, with the fields it leaves unset taken from `old`."""
    if old is None:
        return new
    kept = {f.name: getattr(new, f.name) for f in dataclasses.fields(new)}
    return dataclasses.replace(old, **{k: v for k, v in kept.items() if v is not None})


def edits_json(edits: list[Edit] | tuple[Edit, ...]) -> list[dict[str, Any]]:
    """Edits as the worker messages carry them (JSON commands, docs/WIRE.md)."""
    return [edit.to_json() for edit in edits]


@dataclasses.dataclass(frozen=True)
class _Checkpoint:
    """A worker range's state after tick `tick` (see `SimulationPartial.checkpoint`)."""

    tick: int
    scalars: dict[str, Any]
    arrays: list[np.ndarray]  # positions, velocities (and what the solver carries)


class SimulationDistributed:
    """A `server.loop.Stepper` whose frames are assembled from workers' parts.

    It keeps a local `Simulation` of the scene that is never stepped: it holds the model,
    scene and controls for ``info`` (edits are applied to it as well), while the workers do
    the stepping. See the module docstring for the protocol and what happens when a worker
    goes missing.

    Args:
        spec: the scene (the workers must run the same one).
        session: an open Zenoh session.
        name: the service name (key prefix).
        timeout: [s] to wait for a tick's parts before re-sending the tick.
        retries: re-sends of a tick before the ranges that did not answer are reported
            missing (so a worker is missing after ``timeout x (retries + 1)`` s).
        measure_every: ask workers to measure stretch/speed/penetration every this many ticks.
        checkpoint_every: ask workers for their state every this many ticks (a rejoining
            worker re-steps at most this many ticks plus those it missed).
        poll_interval: [s] between queries for workers while a range is missing.
        catch_up_timeout: [s] after sending a resume, wait at most this long (the frames
            stall) for the resumed worker's part of the next tick.
    """

    def __init__(
        self,
        spec: SceneSpec,
        session: zenoh.Session,
        *,
        name: str,
        timeout: float = 1.0,
        retries: int = 1,
        measure_every: int = 60,
        checkpoint_every: int = 60,
        poll_interval: float = 0.5,
        catch_up_timeout: float = 30.0,
    ) -> None:
        import zenoh

        self.local = Simulation(spec)
        self.session = session
        self.keys = Keys(name)
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.measure_every = max(1, int(measure_every))
        self.checkpoint_every = max(1, int(checkpoint_every))
        self.poll_interval = float(poll_interval)
        self.catch_up_timeout = float(catch_up_timeout)
        self.fingerprint = scene_fingerprint(spec)
        self.session_id = uuid.uuid4().hex[:16]
        self.stats = StepStats()
        self.workers: list[dict[str, Any]] = []
        self.ranges: list[tuple[int, int]] = []  # the worker ranges found by `discover`
        self.absent: dict[int, int] = {}  # first -> end of the ranges reported missing
        self.retried_ticks = 0
        self.parts_refused = 0  # parts of this session that did not fit (`_part_problem`)
        self.last_part_refusal = ""
        self.resumes_sent = 0
        self.seq = 0
        self._absent_since: dict[int, float] = {}
        self._edit_log = EditLog()
        self._refusals = RefusalLog(10.0)
        self._configs: dict[int, list[Edit]] = {0: []}  # tick -> set-up edits
        self._tick_edits: dict[int, list[Edit]] = {}  # seq -> edits (since oldest)
        self._checkpoints: dict[int, _Checkpoint] = {}  # first -> latest of that range
        self._resumed: dict[int, float] = {}  # first -> when a resume was last sent
        # first -> (the tick it was sent at, deadline) of a resume whose worker re-steps
        self._catching_up: dict[int, tuple[int, float]] = {}
        self._next_poll = 0.0
        self._positions: np.ndarray | None = None  # the last frame's, for missing ranges
        self._index, self._time = 0, 0.0
        self._base = (self.local.state.base_pos.copy(), self.local.state.base_quat.copy())
        # parts, checkpoints and worker announcements, in arrival order (Zenoh callbacks)
        self._inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._measures = {"max_stretch": 0.0, "max_speed": 0.0, "max_penetration": 0.0}
        self._tick_pub = session.declare_publisher(
            self.keys.tick,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )
        # At most one part per worker per tick is outstanding (lockstep), a checkpoint per
        # worker every `checkpoint_every` ticks: bounded by the protocol.
        self._part_sub = session.declare_subscriber(
            self.keys.parts, lambda s: self._inbox.put(("part", s.payload.to_bytes()))
        )
        self._checkpoint_sub = session.declare_subscriber(
            self.keys.checkpoints, lambda s: self._inbox.put(("checkpoint", s.payload.to_bytes()))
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
    def followers(self) -> Any:
        """The scene's followers (sim.followers.Followers, or None): `info` carries their
        binding, and subscribers rebuild them from the assembled frames of guides."""
        return self.local.followers

    @property
    def frame_dt(self) -> float:
        return self.local.frame_dt

    def submit(self, edit: Edit, *, seq: int | None = None) -> int:
        """Queue an edit for the next tick (see `Simulation.submit`)."""
        return self.local.submit(edit, seq=seq)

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
                self.ranges = [(int(d["partitions"][0]), int(d["partitions"][1])) for d in covered]
                self.absent = {}
                return covered
            missing = [p for p in range(P) if not any(
                d["partitions"][0] <= p < d["partitions"][1] for d in found.values()
            )]  # fmt: skip
            if time.monotonic() >= deadline:
                ranges = sorted(
                    f"{d['partitions'][0]}-{d['partitions'][1] - 1}" for d in found.values()
                )
                raise BusError(
                    f"workers for {self.keys.prefix}: found partitions {ranges or 'none'} of "
                    f"0-{P - 1}; missing {missing}" + (f"; {'; '.join(problems)}" if problems else "")
                )  # fmt: skip
            time.sleep(0.2)

    @property
    def missing(self) -> list[int]:
        """The partitions whose worker is reported missing."""
        return [p for first, end in sorted(self.absent.items()) for p in range(first, end)]

    def step_frame(self) -> Frame:
        """Send the next tick, wait for the parts of the ranges not missing, assemble
        (missing ranges hold their last positions), and look after rejoining workers."""
        t0 = time.perf_counter()
        # the local simulation is never stepped: it keeps scene, model, controls for info
        applied = self.local.apply_submitted()
        edits = [edit for _, edit in applied]
        for edit in edits:
            self._edit_log.add(edit)
        self.seq += 1
        seq = self.seq
        # (with no worker there is no one to take a checkpoint from)
        checkpoint = seq % self.checkpoint_every == 0 and len(self.absent) < len(self.ranges)
        if checkpoint:
            self._configs[seq] = self._edit_log.snapshot()
        kept = [edit for edit in edits if edit != Edit(ping=True)]  # a ping changes nothing
        if kept:
            self._tick_edits[seq] = kept
        tick = {
            "session": self.session_id,
            "seq": seq,
            "fingerprint": self.fingerprint,
            "edits": edits_json(edits),
            "measure": seq == 1 or seq % self.measure_every == 0,
            "checkpoint": checkpoint,
        }
        parts = self._collect(seq, json.dumps(tick).encode())
        frame = self._assemble(parts, applied)
        if self.absent:
            self._poll_workers()
        wall = time.perf_counter() - t0
        self.stats.step_seconds = wall
        self.stats.wall_seconds += wall
        self.stats.frames += 1
        return frame

    # -- parts, checkpoints, announcements ----------------------------------------------
    def _collect(self, seq: int, payload: bytes) -> dict[int, Part]:
        """Publish tick `seq` and gather its parts from every range not missing (re-sending
        the tick `retries` times); ranges that still did not answer are reported missing."""
        present = [first for first, _ in self.ranges if first not in self.absent]
        parts: dict[int, Part] = {}
        for attempt in range(self.retries + 1 if present else 1):
            if attempt:
                self.retried_ticks += 1
            self._tick_pub.put(payload)
            deadline = time.monotonic() + self.timeout
            while not all(first in parts for first in present):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                try:
                    kind, data = self._inbox.get(timeout=left)
                except queue.Empty:
                    break
                self._take(kind, data, seq, parts)
            if all(first in parts for first in present):
                break
        self._wait_for_catch_up(seq, parts)
        while True:  # whatever else has arrived: late parts, checkpoints, announcements
            try:
                kind, data = self._inbox.get_nowait()
            except queue.Empty:
                break
            self._take(kind, data, seq, parts)
        for first in present:
            if first not in parts:
                self._set_absent(first, seq)
        return parts

    def _wait_for_catch_up(self, seq: int, parts: dict[int, Part]) -> None:
        """Wait (the frame stalls) for the part of tick `seq` from each range resumed before
        it, until it comes or the resume's deadline passes. A resumed worker re-steps the
        ticks since its checkpoint; were the ticks to go on meanwhile, it would chase them
        at the speed they come whenever the scene keeps every core busy, and never be back."""
        for first, (sent_at, deadline) in list(self._catching_up.items()):
            if sent_at >= seq:
                continue  # sent during this tick: it re-steps to `seq` and answers the next
            while first not in parts and (left := deadline - time.monotonic()) > 0:
                try:
                    kind, data = self._inbox.get(timeout=min(left, 0.1))
                except queue.Empty:
                    continue
                self._take(kind, data, seq, parts)
            del self._catching_up[first]
            if first not in parts:
                end = dict(self.ranges)[first]
                log.warning(
                    "partitions %d-%d: the resumed worker sent no part for tick %d within "
                    "%g s of its resume; frames go on without it",
                    first, end - 1, seq, self.catch_up_timeout,
                )  # fmt: skip

    def _take(self, kind: str, data: bytes, seq: int, parts: dict[int, Part]) -> None:
        try:
            if kind == "part":
                self._take_part(decode_part(data), seq, parts)
            elif kind == "checkpoint":
                self._take_checkpoint(*unpack_blob(data))
            else:
                self._take_announcement(json.loads(data))
        except (ValueError, KeyError, TypeError, RecursionError) as exc:
            self._log_refusal(f"{kind}: ignored a malformed message ({exc!r})")

    def _take_part(self, part: Part, seq: int, parts: dict[int, Part]) -> None:
        if part.session != self.session_id or (part.first, part.end) not in self.ranges:
            return  # another coordinator's, or not a range of this session
        problem = self._part_problem(part)
        if problem:  # refused: that range counts as not arrived (its vertices are held)
            self.parts_refused += 1
            self.last_part_refusal = f"part of partitions {part.first}-{part.end - 1}: {problem}"
            self._log_refusal(self.last_part_refusal)
            return
        if part.seq == seq:
            parts[part.first] = part
        if part.first in self.absent and part.seq >= seq - 1:
            self._set_present(part.first, part.seq)  # caught up: wait for it from now on

    def _part_problem(self, part: Part) -> str:
        """Why a part does not fit this set-up ("" when it does): the vertices of its
        partitions, the model's dtype, finite positions (a worker's guard keeps them so)."""
        model = self.local.model
        offsets, a, n = model.partition_vertex_offsets, part.vertex_start, part.positions.shape[0]
        if part.model_vertex_count != model.vertex_count or (a, a + n) != (
            offsets[part.first],
            offsets[part.end],
        ):
            return (
                f"holds vertices [{a}, {a + n}) of {part.model_vertex_count}; this set-up "
                f"has [{offsets[part.first]}, {offsets[part.end]}) of {model.vertex_count}"
            )
        if part.positions.dtype != model.dtype:
            return f"positions in {part.positions.dtype}, the model's are {model.dtype}"
        if not np.isfinite(part.positions).all():
            return "non-finite positions"
        return ""

    def _take_checkpoint(self, header: dict[str, Any], arrays: list[np.ndarray]) -> None:
        if header.get("session") != self.session_id:
            return  # another coordinator's
        first, end, tick = int(header["first"]), int(header["end"]), int(header["tick"])
        problem = self._checkpoint_problem(first, end, tick, header["state"], arrays)
        if problem:
            self._log_refusal(
                f"checkpoint of partitions {first}-{end - 1} at tick {tick}: {problem}"
            )
            return
        old = self._checkpoints.get(first)
        if old is not None and old.tick >= tick:
            return
        self._checkpoints[first] = _Checkpoint(tick, dict(header["state"]), list(arrays))
        self._prune()

    def _checkpoint_problem(
        self, first: int, end: int, tick: int, scalars: dict[str, Any], arrays: list[np.ndarray]
    ) -> str:
        """Why a checkpoint cannot be kept ("" when it can): not a range of this session,
        a tick whose set-up is not kept, or arrays that do not fit the range."""
        if (first, end) not in self.ranges:
            return f"not a range of this session {self.ranges}"
        if tick not in self._configs:
            return f"no set-up kept for that tick (kept: {sorted(self._configs)})"
        expected = checkpoint_array_count(scalars)
        if len(arrays) != expected:
            return f"{len(arrays)} arrays, its scalars call for {expected}"
        model = self.local.model
        offsets = model.partition_vertex_offsets
        shape = (int(offsets[end] - offsets[first]), 3)
        dtypes = [model.dtype, model.dtype] + [np.dtype(np.float64)] * (expected - 2)
        for k, (array, dtype) in enumerate(zip(arrays, dtypes, strict=True)):
            if array.shape != shape or array.dtype != dtype:
                return f"array {k} is {array.dtype} {array.shape}, the range needs {dtype} {shape}"
        return ""

    def _prune(self) -> None:
        """Forget set-ups and tick edits that no kept checkpoint needs any more."""
        ticks = [self._checkpoints[f].tick if f in self._checkpoints else 0 for f, _ in self.ranges]
        oldest, newest = min(ticks, default=0), max(ticks, default=0)
        for tick in [t for t in self._configs if t < newest and t not in ticks]:
            del self._configs[tick]
        for seq in [s for s in self._tick_edits if s <= oldest]:
            del self._tick_edits[seq]

    def _poll_workers(self) -> None:
        """While a range is missing: ask for workers' announcements (answers come in the
        inbox; `_take_announcement` resumes one that asks for it)."""
        now = time.monotonic()
        if now < self._next_poll:
            return
        self._next_poll = now + self.poll_interval

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                self._inbox.put(("announce", reply.ok.payload.to_bytes()))

        self.session.get(self.keys.workers, on_reply, timeout=1.0)

    def _take_announcement(self, desc: dict[str, Any]) -> None:
        first, end = (int(v) for v in desc["partitions"])
        if self.absent.get(first) != end:
            if any(first <= p < end for p in self.missing):
                self._log_refusal(
                    f"worker {first}-{end - 1}: not a missing range (missing: "
                    f"{self._ranges_text()}); start a worker with --partitions "
                    f"{self._ranges_text()}"
                )
            return
        if desc.get("fingerprint") != self.fingerprint:
            self._log_refusal(f"worker {first}-{end - 1}: runs another scene or options")
            return
        if desc.get("wants_resume") != self.session_id:
            return  # not out of step with this coordinator (yet)
        now = time.monotonic()
        if now - self._resumed.get(first, -math.inf) < max(2.0, 4 * self.timeout):
            return  # one is on its way (re-stepping may take a while)
        self._resumed[first] = now
        self._send_resume(first, end, desc)

    def _send_resume(self, first: int, end: int, desc: dict[str, Any]) -> None:
        import zenoh

        checkpoint = self._checkpoints.get(first)
        tick = checkpoint.tick if checkpoint is not None else 0
        header = {
            "session": self.session_id,
            "fingerprint": self.fingerprint,
            "first": first,
            "end": end,
            "tick": tick,
            "to": self.seq,
            "config": edits_json(self._configs[tick]),
            "edits": {
                str(s): edits_json(e) for s, e in self._tick_edits.items() if tick < s <= self.seq
            },
            "state": checkpoint.scalars if checkpoint is not None else None,
        }
        arrays = checkpoint.arrays if checkpoint is not None else []
        self.session.put(
            self.keys.resume(first),
            pack_blob(header, arrays),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )
        self.resumes_sent += 1
        self._catching_up[first] = (self.seq, time.monotonic() + self.catch_up_timeout)
        log.warning(
            "partitions %d-%d: resuming worker pid %s from the checkpoint of tick %d "
            "(%d ticks to re-step)",
            first, end - 1, desc.get("pid"), tick, self.seq - tick,
        )  # fmt: skip

    def _set_absent(self, first: int, seq: int) -> None:
        end = dict(self.ranges)[first]
        self.absent[first] = end
        self._absent_since[first] = time.monotonic()
        self._next_poll = 0.0
        log.warning(
            "partitions %d-%d missing: their worker sent no part for tick %d within %g s x %d "
            "tries; frames go on with their vertices held at the last positions until a "
            "worker for them (`hairsim worker --partitions %d-%d`) is back",
            first, end - 1, seq, self.timeout, self.retries + 1, first, end - 1,
        )  # fmt: skip

    def _set_present(self, first: int, seq: int) -> None:
        end = self.absent.pop(first)
        since = self._absent_since.pop(first, time.monotonic())
        log.warning(
            "partitions %d-%d back at tick %d after %.1f s missing",
            first, end - 1, seq, time.monotonic() - since,
        )  # fmt: skip

    def _ranges_text(self) -> str:
        return ", ".join(f"{f}-{e - 1}" for f, e in sorted(self.absent.items()))

    def _log_refusal(self, reason: str) -> None:
        self._refusals.refused(reason)

    # -- frames ---------------------------------------------------------------------------
    def _assemble(self, parts: dict[int, Part], applied: tuple[AppliedEdit, ...]) -> Frame:
        model = self.local.model
        V = model.vertex_count
        held = self._positions
        if held is None or held.shape[0] != V:  # the start, or a rebuild while missing
            held = self.local.state.vertex_pos  # the rest pose
        positions = held.copy()
        ordered = [parts[k] for k in sorted(parts)]
        for part in ordered:  # each fits the set-up (`_part_problem`)
            a, n = part.vertex_start, part.positions.shape[0]
            positions[a : a + n] = part.positions
        self._positions = positions
        if ordered:
            head = ordered[0]
            for part in ordered[1:]:
                if (part.index, part.time) != (head.index, head.time):
                    raise BusError(
                        f"tick {part.seq}: workers disagree (frame {part.index} at "
                        f"{part.time} s vs {head.index} at {head.time} s)"
                    )
            self._index, self._time = head.index, head.time
            self._base = (head.base_pos, head.base_quat)
            self.stats.steps = max(p.steps for p in ordered)
            # the workers report the guard's resets of both kinds as one count
            self.stats.nonfinite_resets = sum(p.resets for p in ordered)
            if not math.isnan(head.measures[0]):
                self._measures = {
                    "max_stretch": max(p.measures[0] for p in ordered),
                    "max_speed": max(p.measures[1] for p in ordered),
                    "max_penetration": max(p.measures[2] for p in ordered),
                }
                residuals = [p.measures[3] for p in ordered if not math.isnan(p.measures[3])]
                if residuals:  # an iterating solver's (Solver.residual)
                    self._measures["solver_residual"] = max(residuals)
        elif not self.local.control.paused:  # no worker at all: the frame a step would be
            self._index += 1
            self._time += self.frame_dt
        return Frame(
            index=self._index,
            time=self._time,
            positions=positions,
            strand_count=model.strand_count,
            base_pos=self._base[0],
            base_quat=self._base[1],
            edits=applied,
        )

    def measure(self) -> dict[str, float]:
        """The workers' latest measures (taken every `measure_every` ticks)."""
        return dict(self._measures)

    def status(self) -> dict[str, Any]:
        """Workers, missing partitions, retried ticks, resumes, for the loop's stats."""
        return {
            "workers": [list(r) for r in self.ranges],
            "missing_partitions": self.missing,
            "retried_ticks": self.retried_ticks,
            "resumes": self.resumes_sent,
            "checkpoint_ticks": {str(f): c.tick for f, c in sorted(self._checkpoints.items())},
            # what resuming keeps in memory: checkpoint arrays, set-ups, ticks with edits
            "checkpoint_bytes": sum(a.nbytes for c in self._checkpoints.values() for a in c.arrays),
            "kept_setups": len(self._configs),
            "kept_tick_edits": len(self._tick_edits),
            "tick": self.seq,
        }

    def close(self) -> None:
        for entity in (self._checkpoint_sub, self._part_sub, self._tick_pub):
            try:
                entity.undeclare()
            except Exception:
                pass
