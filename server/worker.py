"""Workers: the partitions of one simulation stepped in several processes, in lockstep.

Strands are independent (DESIGN §1), and every kernel loops over partitions given by
``partition_strand_offsets`` / ``partition_vertex_offsets``. A worker builds the whole
model and hands the solver, collision and constraint kernels a *slice* of those offsets
(its partitions), so it steps only its strands, with the very same arithmetic per strand
as a single process: the frames assembled from all workers equal a single-process run's
bit for bit, for the same scene and the same commands applied before the same frames.

Protocol (keys under ``hairsim/<name>/``, see server/bus.py):

    worker/<k>     queryable -> {"partitions": [k, end], "fingerprint", "coordinator", "seq",
                                 "wants_resume", ...}
    coordinator --tick {session, seq, edits, measure, checkpoint}--> every worker (reliable)
    worker k    --part/<k> (header + its vertices, model dtype)--> coordinator
    worker k    --checkpoint/<k> (its state after a tick marked "checkpoint")--> coordinator
    coordinator --resume/<k> (a checkpoint + the edits since)--> a worker that rejoins

The coordinator (`server.coordinator.SimulationDistributed`, used by ``hairsim serve
--workers N``) discovers workers whose partitions tile [0, P) and whose scene fingerprint
matches, then sends tick 1, 2, ...; each tick carries the edits to apply before that frame
(`sim.control.Edit.to_json`, validated again by each worker with `Edit.from_json`). A
worker steps once per new tick and answers a repeated tick with its last part again (the
coordinator re-sends a tick whose parts did not all arrive in time). The part and
checkpoint messages are `server.worker_format`'s (docs/WIRE.md).

Faults. A worker whose part is still missing after the re-send is reported missing
(`status()["missing_partitions"]`, a log line): the coordinator stops waiting for it and
publishes frames with those partitions' vertices held at their last assembled positions.
Every `checkpoint_every` ticks each worker sends its state (positions, velocities, time,
base pose, frame index, pending steps, and what the solver carries between steps: a
float32 state's float64 positions, BDF2's state one step back; all a step carries over),
and the coordinator keeps the latest one of every range, the set-up edits up to it
(`EditLog`) and the edits of every tick since. A worker that sees ticks it cannot follow
(a fresh process for a killed worker's range, or one that lost ticks while the router
was down) holds them and says ``wants_resume`` in its announcement; the coordinator,
which polls for workers while a range is missing, sends it ``resume/<k>``: the worker
builds the scene, applies the set-up edits, restores the checkpoint, re-steps every tick
since with that tick's edits (deterministic: the same arithmetic), then goes on with the
ticks it held, and its parts bring the range back. The coordinator waits for that worker's
part of the next tick (the frames stall while it re-steps, at most `catch_up_timeout`):
ticks that went on meanwhile would come as fast as a busy machine could step them, and the
worker would chase them for ever. A worker that was only stalled
(SIGSTOP) catches up by itself from the ticks it queued.
After a resume the frames equal a single-process run's bit for bit; the frames published
while the range was missing held its vertices still (docs/SERVICE.md).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import queue
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from server.bus import Keys
from server.loop import RefusalLog
from server.worker_format import encode_part, pack_blob, unpack_blob
from sim.control import Edit
from sim.model import Model
from sim.scene import SceneSpec
from sim.simulation import Simulation
from sim.state import State

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "SimulationPartial",
    "Worker",
    "checkpoint_array_count",
    "parse_partitions",
    "scene_fingerprint",
]

log = logging.getLogger("hairsim.worker")
MAX_HELD_TICKS = 4096  # ticks a worker keeps while it waits for a resume (68 s at 60 Hz)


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

    def checkpoint(self) -> tuple[dict[str, Any], list[np.ndarray]]:
        """The State of these partitions (all a step carries over, sim.state): (scalars as
        JSON values, its arrays sliced to `vertex_range`): positions [m] and velocities
        [m/s], shape (n, 3), model dtype; for a float32 state the positions' float64 copy
        (scalar ``exact_positions``); with BDF2's history, its positions and velocities
        one step back, float64, and its dt as scalar ``history_dt``.

        With the set-up (scene + edits) this decides every later frame: the solvers'
        own arrays are scratch, rewritten each step.
        """
        a, b = self.vertex_range
        st = self.state
        scalars: dict[str, Any] = {
            "time": float(st.time),
            "base_pos": [float(v) for v in st.base_pos],
            "base_quat": [float(v) for v in st.base_quat],
            "frame_index": int(self.frame_index),
            "pending_frames": int(self._pending_frames),
            "steps": int(self.stats.steps),
            "resets": int(self.stats.nonfinite_resets + self.stats.runaway_resets),
            "vertex_range": [a, b],
            "vertex_count": int(self.model.vertex_count),
        }
        if st.vertex_pos_exact.size:
            scalars["exact_positions"] = True
        if st.history_dt:
            scalars["history_dt"] = st.history_dt
        return scalars, [array[a:b].copy() for array in _carried_arrays(st, scalars)]

    def restore(
        self,
        scalars: dict[str, Any],
        positions: np.ndarray,
        velocities: np.ndarray,
        *carried: np.ndarray,
    ) -> None:
        """Take the State of a `checkpoint` (made with the same set-up); ValueError when its
        vertex layout or dtype is not this simulation's, or the carried arrays do not fit."""
        a, b = self.vertex_range
        st = self.state
        shape = (b - a, 3)
        if (
            list(scalars.get("vertex_range", ())) != [a, b]
            or int(scalars.get("vertex_count", -1)) != self.model.vertex_count
            or positions.shape != shape
            or velocities.shape != shape
            or positions.dtype != st.vertex_pos.dtype
            or velocities.dtype != st.vertex_vel.dtype
            or bool(scalars.get("exact_positions")) != bool(st.vertex_pos_exact.size)
            or 2 + len(carried) != checkpoint_array_count(scalars)
            or any(h.shape != shape or h.dtype != np.float64 for h in carried)
        ):
            raise ValueError(
                f"checkpoint of vertices {scalars.get('vertex_range')} of "
                f"{scalars.get('vertex_count')} ({positions.dtype}, {positions.shape}) does "
                f"not fit vertices [{a}, {b}) of {self.model.vertex_count} "
                f"({st.vertex_pos.dtype}) with {len(carried)} carried arrays: another set-up"
            )
        st.forget()
        st.time = float(scalars["time"])
        st.base_pos = np.array(scalars["base_pos"], dtype=np.float64)
        st.base_quat = np.array(scalars["base_quat"], dtype=np.float64)
        if "history_dt" in scalars:
            st.history_dt = float(scalars["history_dt"])
            if st.history_pos.shape != st.vertex_pos.shape:
                st.history_pos = np.zeros((len(st.vertex_pos), 3))
                st.history_vel = np.zeros((len(st.vertex_pos), 3))
        for array, part in zip(
            _carried_arrays(st, scalars), (positions, velocities, *carried), strict=True
        ):
            array[a:b] = part
        self.frame_index = int(scalars["frame_index"])
        self._pending_frames = int(scalars["pending_frames"])
        self.stats.steps = int(scalars["steps"])
        # a checkpoint carries the guard's resets of both kinds as one count
        self.stats.nonfinite_resets, self.stats.runaway_resets = int(scalars["resets"]), 0


def _carried_arrays(state: State, scalars: dict[str, Any]) -> list[np.ndarray]:
    """The State's per-vertex arrays a checkpoint with these scalars carries, in blob order."""
    arrays = [state.vertex_pos, state.vertex_vel]
    if scalars.get("exact_positions"):
        arrays.append(state.vertex_pos_exact)
    if "history_dt" in scalars:
        arrays += [state.history_pos, state.history_vel]
    return arrays


def checkpoint_array_count(scalars: dict[str, Any]) -> int:
    """How many arrays a checkpoint with these scalars carries (see
    `SimulationPartial.checkpoint`): the State's positions and velocities, the float64 copy
    of a float32 state's positions, BDF2's two history arrays."""
    return 2 + bool(scalars.get("exact_positions")) + 2 * ("history_dt" in scalars)


class Worker:
    """Steps partitions [first, end) of a scene whenever the coordinator ticks.

    One thread (`run`) handles ticks and resume messages in the order they arrive; Zenoh
    callbacks only queue them. See the module docstring for the protocol and the faults.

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
        self.resumes = 0
        self.wants_resume: str | None = None  # the coordinator session it cannot follow yet
        self._held: dict[int, dict[str, Any]] = {}  # that session's ticks, kept meanwhile
        self._log = RefusalLog(10.0)
        # Callbacks: the coordinator sends tick n+1 only after part n arrived (or after it
        # gave up on this worker), so few ticks wait here; a resume is one message.
        self._inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._part_pub = session.declare_publisher(
            self.keys.part(first),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._checkpoint_pub = session.declare_publisher(
            self.keys.checkpoint(first),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._tick_sub = session.declare_subscriber(
            self.keys.tick, lambda s: self._inbox.put(("tick", s.payload.to_bytes()))
        )
        self._resume_sub = session.declare_subscriber(
            self.keys.resume(first), lambda s: self._inbox.put(("resume", s.payload.to_bytes()))
        )
        self._announce = session.declare_queryable(self.keys.worker(first), self._on_announce)

    def _warm_other_integrators(self) -> None:
        """Compile the kernels of the integrators this scene does not start with, now: an
        ``integrator`` command must not stall a tick for a cold compile (seconds on a loaded
        machine, longer than the coordinator waits)."""
        current = self.spec.simulation.integrator
        sim_log = logging.getLogger("hairsim.sim")
        sim_log.disabled = True  # their stability warnings are not about this run
        try:
            for integrator in ("implicit", "pbd", "explicit"):
                if integrator == current:
                    continue
                try:
                    spec = self.spec.with_simulation(integrator=integrator)
                    SimulationPartial(spec, self.first, self.end).warm_up()
                except Exception:  # a head start only: a failure costs time later, no more
                    log.debug("warm-up of %s kernels failed", integrator, exc_info=True)
        finally:
            sim_log.disabled = False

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
            "wants_resume": self.wants_resume,
            "resumes": self.resumes,
        }

    def _on_announce(self, query: zenoh.Query) -> None:
        query.reply(self.keys.worker(self.first), json.dumps(self.describe()))

    def run(self, stop: threading.Event) -> None:
        """Serve ticks and resumes until `stop` is set."""
        while not stop.is_set():
            try:
                kind, data = self._inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                if kind == "tick":
                    self.handle_tick(data)
                else:
                    self.handle_resume(data)
            except Exception:
                if self._log.refused(f"{kind} failed"):
                    log.exception("worker %d-%d: %s failed", self.first, self.end - 1, kind)

    def handle_tick(self, data: bytes) -> None:
        """Step (or resend, or hold) for one tick message."""
        tick = json.loads(data)
        if tick.get("fingerprint") != self.fingerprint:
            self._log.refused(
                f"tick: scene fingerprint {tick.get('fingerprint')!r} is not this worker's "
                f"{self.fingerprint!r} (start workers with the server's scene and options)"
            )
            return
        self._follow(tick)

    def _follow(self, tick: dict[str, Any]) -> None:
        session, seq = str(tick["session"]), int(tick["seq"])
        if session != self.coordinator and seq == 1:  # a new coordinator: from the scene
            if self.last_seq > 0 or self.wants_resume is not None:
                log.warning("new coordinator %s: restarting from the initial state", session)
                self.sim = SimulationPartial(self.spec, self.first, self.end)
            self.coordinator, self.last_seq, self.last_part = session, 0, None
            self.wants_resume, self._held = None, {}
        if session != self.coordinator or self.wants_resume == session:
            self._hold(session, seq, tick)
        elif seq == self.last_seq + 1:
            self._step(tick)
        elif seq == self.last_seq:
            if self.last_part is not None:
                self._part_pub.put(self.last_part)  # the coordinator retries: same answer
        elif seq > self.last_seq:  # ticks were lost (the router was down): out of step
            self._hold(session, seq, tick)

    def _hold(self, session: str, seq: int, tick: dict[str, Any]) -> None:
        """Keep a tick this worker cannot step yet, and ask (in its announcement) to be
        resumed by that coordinator."""
        if self.wants_resume != session:
            log.warning(
                "worker %d-%d: coordinator %s is at tick %d, this worker at %s tick %d: "
                "waiting to be resumed from its checkpoint",
                self.first, self.end - 1, session, seq, self.coordinator, self.last_seq,
            )  # fmt: skip
            self.wants_resume, self._held = session, {}
        self._held[seq] = tick
        if len(self._held) > MAX_HELD_TICKS:
            del self._held[min(self._held)]

    def _step(self, tick: dict[str, Any]) -> None:
        seq, session = int(tick["seq"]), str(tick["session"])
        # re-validated (anyone on the bus may put on tick), all before any is applied
        edits = [Edit.from_json(edit) for edit in tick.get("edits", [])]
        for edit in edits:
            self.sim.submit(edit)
        frame = self.sim.step_frame()
        measures = None
        if tick.get("measure"):
            m = self.sim.measure()
            measures = (m["max_stretch"], m["max_speed"], m["max_penetration"],
                        m.get("solver_residual", math.nan))  # fmt: skip
        part = encode_part(self.sim, frame, seq=seq, measures=measures, session=session)
        self._part_pub.put(part)
        self.last_seq, self.last_part = seq, part
        self.ticks += 1
        if tick.get("checkpoint"):
            scalars, arrays = self.sim.checkpoint()
            header = {"session": session, "tick": seq, "first": self.first, "end": self.end}
            self._checkpoint_pub.put(pack_blob({**header, "state": scalars}, arrays))

    def handle_resume(self, data: bytes) -> None:
        """Rebuild from a checkpoint, re-step the ticks since, then go on with those held."""
        header, arrays = unpack_blob(data)
        session = str(header.get("session"))
        if (header.get("first"), header.get("end")) != (self.first, self.end) or header.get(
            "fingerprint"
        ) != self.fingerprint:
            self._log.refused("resume: for another range or scene")
            return
        if session != self.wants_resume:
            return  # a duplicate, or for a coordinator this worker follows already
        t0 = time.perf_counter()
        # no longer asking (the coordinator would send it again while this re-steps); if
        # this fails, the next tick it cannot follow asks again
        self.wants_resume = None
        tick, to = int(header["tick"]), int(header["to"])
        sim = SimulationPartial(self.spec, self.first, self.end)
        for edit in header["config"]:
            sim.apply(Edit.from_json(edit))
        if header.get("state") is not None:
            sim.restore(header["state"], *arrays)
        frame = None
        edits = header.get("edits", {})
        for seq in range(tick + 1, to + 1):
            for edit in edits.get(str(seq), []):
                sim.submit(Edit.from_json(edit))
            frame = sim.step_frame()
        self.sim, self.coordinator, self.last_seq = sim, session, to
        self.last_part = None
        if frame is not None:
            self.last_part = encode_part(sim, frame, seq=to, session=session)
        self.resumes += 1
        held, self._held = self._held, {}
        log.warning(
            "worker %d-%d: resumed coordinator %s at tick %d: checkpoint of tick %d restored "
            "and %d ticks re-stepped in %.2f s",
            self.first, self.end - 1, session, to, tick, to - tick, time.perf_counter() - t0,
        )  # fmt: skip
        for seq in sorted(held):
            if seq > self.last_seq:
                self._follow(held[seq])

    def close(self) -> None:
        for entity in (
            self._announce,
            self._resume_sub,
            self._tick_sub,
            self._checkpoint_pub,
            self._part_pub,
        ):
            try:
                entity.undeclare()
            except Exception:
                pass
