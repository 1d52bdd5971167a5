"""The real-time loop: one Simulation, its own thread, a fixed frame rate, honest timing.

The loop steps the simulation once per frame period (`Simulation.frame_dt` = dt x substeps,
1/60 s by default), so simulated time keeps pace with wall time. A short hiccup (at most
`catch_up_frames` periods, 0.1 s at 60 Hz) is made up by running the missed frames at once; when frames
take longer than their period the loop does not try to catch up (no spiral of death): it
starts each next frame at once and the real-time factor it reports drops below one.

Controls reach the simulation through one queue (DESIGN §3):

    any thread: submit_command(JSON) --server.commands--> Edit, {"ok": true, "seq": n}
                                                     or {"ok": false, "error": ...}
                                          |
    loop thread: drain queue -> Simulation.submit(edit, seq=n) -> step_frame()
                 -> Frame(edits=((n, edit), ...)) -> Frame(control_seq=n) -> listeners
                 -> encode once -> FanOut.offer(frame, payload) -> every sink (drop, never block)

Accepted commands are numbered 1, 2, ... (``seq``); every frame carries the number of the
last command applied before it (`Frame.control_seq`), which is how a client measures
control-to-frame latency; the frame the simulation returns says which edits it applied
(`Frame.edits`, with their numbers). ``record`` commands go to the `recorder` callback (the recording
service plugs in there), never to the simulation. Refused commands are answered with the
reason and logged at most once per reason per `log_interval` seconds.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from server.commands import MAX_PAYLOAD_BYTES, Command, parse_command, parse_payload
from server.sinks import FanOut
from sim.control import Edit, EditError
from sim.frame import WIRE_VERSION, Frame, WireDtype, encode_frame
from sim.simulation import StepStats

__all__ = ["Loop", "RefusalLog", "Stepper", "TokenBucket", "applied_settings", "info_json"]

log = logging.getLogger("hairsim.loop")

Recorder = Callable[[dict[str, Any]], dict[str, Any]]
ControlListener = Callable[[int, Edit, int], None]


class Stepper(Protocol):
    """What the loop needs from a simulation: `sim.simulation.Simulation` is one, and so is
    `server.coordinator.SimulationDistributed` (frames assembled from workers)."""

    spec: Any  # sim.scene.SceneSpec
    model: Any  # sim.model.Model
    base: Any  # sim.bases.Base (surface_vertices/faces/colors, may be None)
    stats: StepStats

    @property
    def frame_dt(self) -> float:
        """[s] simulated time per frame (dt x substeps)."""
        ...

    def submit(self, edit: Edit, *, seq: int | None = None) -> int:
        """Queue an edit numbered `seq`; applied at the start of the next frame."""
        ...

    def step_frame(self) -> Frame:
        """Apply the submitted edits, advance one frame (unless paused) and return it, with
        the edits applied (`Frame.edits`: normally all that were submitted; after a failed
        frame of a distributed simulation, some wait for the next one)."""
        ...

    def measure(self) -> dict[str, float]:
        """max_stretch, max_speed [m/s], max_penetration [m] now."""
        ...

    def warm_up(self) -> float:
        """Compile kernels; returns [s] it took."""
        ...


class TokenBucket:
    """Rate limit: `rate` tokens per second, at most `burst` saved up. Thread-safe."""

    def __init__(self, rate: float, burst: float) -> None:
        if not rate > 0 or not burst >= 1:
            raise ValueError(f"rate must be > 0 and burst >= 1, got {rate}, {burst}")
        self.rate = float(rate)
        self.burst = float(burst)
        self._tokens = float(burst)
        self._t = time.monotonic()
        self._lock = threading.Lock()

    def take(self) -> bool:
        """Take one token if there is one; False means over the limit."""
        with self._lock:
            now = time.monotonic()
            self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate)
            self._t = now
            if self._tokens >= 1.0:
                self._tokens -= 1.0
                return True
            return False


class RefusalLog:
    """Logs refused commands at most once per reason per `interval` seconds.

    The reason's category (the text before its first ':' — the key path, such as
    ``wind.velocity[0]``) is what is rate-limited, so a flood of distinct values for the
    same key makes one line, which also says how many were suppressed. At most
    `max_categories` categories are tracked; beyond that everything shares one.
    """

    def __init__(self, interval: float = 10.0, *, max_categories: int = 256) -> None:
        self.interval = interval
        self.max_categories = max_categories
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()
        self.logged = 0

    def refused(self, reason: str) -> bool:
        """Record one refusal; returns True if it was logged now."""
        category = reason.split(":", 1)[0][:60]
        now = time.monotonic()
        with self._lock:
            if category not in self._last and len(self._last) >= self.max_categories:
                category = "(other)"
            if now - self._last.get(category, -math.inf) < self.interval:
                self._suppressed[category] += 1
                return False
            self._last[category] = now
            suppressed = self._suppressed.pop(category, 0)
            self.logged += 1
        more = f" ({suppressed} more like it since the last report)" if suppressed else ""
        log.warning("refused command: %s%s", reason[:300], more)
        return True


def _json_safe(value: Any) -> Any:
    """TOML values -> JSON values (dates and times become ISO strings)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def info_json(
    sim: Any, *, name: str, wire_dtype: str = "float32", info_seq: int = 0
) -> dict[str, Any]:
    """The `info` object of a simulation (DESIGN §4), as plain JSON values.

    `sim` needs ``model``, ``spec``, ``base`` and ``frame_dt`` (a `Stepper` has them).

    Keys: name, scene (the scene file parsed, as JSON), scene_name, scene_text,
    wire_version, wire_dtype, frame_rate [Hz], dt [s], substeps, integrator, strand_count,
    vertex_count, strand_offsets (S+1), colors (S x 3 linear RGB 0..1),
    partition_strand_offsets and partition_vertex_offsets (P+1), guides (the simulated
    strands, which the frames carry) and drawn_strands (with their followers),
    followers (with [hair] followers: what rebuilds them bit for bit from a float32
    frame, `sim.followers.followers_from_info`), scene_source (the scene file's path, for
    the relative paths in scene_text), surface (vertices [m]
    and faces in the base frame, per-face colours; or null), simulation (the effective
    solver settings: integrator, dt, substeps, dtype, partitions, iterations,
    length_tolerance, collision_iterations; what a recording needs to re-simulate), info_seq
    (raised whenever any of this changes).
    """
    model, spec, base = sim.model, sim.spec, sim.base
    try:
        scene = _json_safe(tomllib.loads(spec.text)) if spec.text else {}
    except tomllib.TOMLDecodeError:
        scene = {}
    surface = None
    if base is not None and getattr(base, "surface_vertices", None) is not None:
        colors = getattr(base, "surface_colors", None)
        surface = {
            "vertices": np.round(np.asarray(base.surface_vertices, float), 6).tolist(),
            "faces": np.asarray(base.surface_faces, dtype=np.int64).tolist(),
            "colors": None if colors is None else np.round(np.asarray(colors, float), 4).tolist(),
        }
    simulation = spec.simulation
    followers = getattr(sim, "followers", None)
    binding = None if followers is None else followers.binding
    drawn = int(model.strand_count) + (0 if binding is None else binding.follower_count)
    extra = {} if binding is None else {"followers": binding.to_info()}
    return {
        "name": name,
        "scene": scene,
        "scene_name": spec.name,
        "scene_text": spec.text,
        "wire_version": WIRE_VERSION,
        "wire_dtype": wire_dtype,
        "frame_rate": 1.0 / sim.frame_dt,
        "dt": simulation.dt,
        "substeps": simulation.substeps,
        "integrator": simulation.integrator,
        "strand_count": int(model.strand_count),
        "vertex_count": int(model.vertex_count),
        "strand_offsets": np.asarray(model.strand_offsets).tolist(),
        "colors": np.round(np.asarray(model.strand_color, dtype=float), 4).tolist(),
        "guides": int(model.strand_count),
        "drawn_strands": drawn,
        **extra,
        "scene_source": None if spec.source is None else str(spec.source),
        "partition_strand_offsets": np.asarray(model.partition_strand_offsets).tolist(),
        "partition_vertex_offsets": np.asarray(model.partition_vertex_offsets).tolist(),
        "surface": surface,
        "simulation": {
            "integrator": simulation.integrator,
            "dt": simulation.dt,
            "substeps": simulation.substeps,
            "dtype": simulation.dtype,
            "partitions": simulation.partitions,
            "iterations": simulation.iterations,
            "order": simulation.order,
            "length_tolerance": simulation.length_tolerance,
            "collision_iterations": simulation.collision_iterations,
        },
        "info_seq": info_seq,
    }


def applied_settings(sim: Any) -> dict[str, Any]:
    """The applied settings of a simulation (``spec`` and ``control``), in the vocabulary
    of the commands: what the view's controls show, and the ``settings`` queryable."""
    spec, c = sim.spec, sim.control
    hair = spec.hair
    return {
        "wind": {"velocity": [float(v) for v in c.wind_velocity], "turbulence": c.turbulence},
        "gravity": [float(v) for v in c.gravity],
        "hair": {
            "bend_stiffness": hair.bend_stiffness,
            "stretch_stiffness": hair.stretch_stiffness,
            "damping": hair.damping,
            "drag": hair.drag,
            "mass_per_length": hair.mass_per_length,
            "color": [float(v) for v in hair.color],
            "length": hair.length,
            "segments": hair.segments,
        },
        "integrator": spec.simulation.integrator,
        "substeps": spec.simulation.substeps,
        "dt": spec.simulation.dt,
        "paused": bool(c.paused),
        "base": {
            "position": [float(v) for v in c.base_pos],
            "orientation": [float(v) for v in c.base_quat],
            "scripted": bool(c.base_scripted),
        },
        "scripted_motion": spec.base.motion.kind != "none",
        "base_kind": spec.base.kind,
    }


class Loop:
    """A simulation run in real time on its own thread, publishing every frame to `sinks`.

    Args:
        sim: the simulation (`sim.simulation.Simulation` or anything with its interface,
            see `Stepper`); the loop is its only user from now on. Call ``sim.warm_up()``
            first (or pass ``warm_up=True``) so the first frame does not compile kernels.
        name: the service name (key prefix ``hairsim/<name>/``); default the scene's name.
        wire_dtype: dtype of the encoded frames given to sinks ("float32" is exact).
        recorder: ``on_record({"record": {...}}) -> reply`` for ``record`` commands (None:
            refused); the server's, never the simulation's (see server.commands).
        command_rate: [1/s] accepted commands per second (token bucket, all clients).
        command_burst: commands that may arrive at once before the rate applies.
        max_payload: [bytes] largest command payload accepted.
        max_queue: commands waiting for the next frame at most; more are refused.
        log_interval: [s] a refusal reason (or a loop error) is logged at most this often.
        measure_interval: [s] how often the loop measures stretch, speed and penetration.
        paused_republish: [s] while paused and unchanged, the frame is re-sent this often
            (so a viewer that joins late sees it); 0 re-sends every period.
        catch_up_frames: a loop delayed by at most this many frame periods (a hiccup of the
            machine) runs the missed frames at once to get back on schedule; further
            behind, it drops the backlog and goes on from now, reporting rtf < 1.
        warm_up: call ``sim.warm_up()`` now.

    Attributes:
        sinks: where frames go (`FanOut`); add and remove sinks at any time.
        recorder: the ``record`` command handler; may be set later.
    """

    def __init__(
        self,
        sim: Stepper,
        *,
        name: str | None = None,
        wire_dtype: WireDtype = "float32",
        recorder: Recorder | None = None,
        command_rate: float = 100.0,
        command_burst: int = 200,
        max_payload: int = MAX_PAYLOAD_BYTES,
        max_queue: int = 1000,
        log_interval: float = 10.0,
        measure_interval: float = 1.0,
        paused_republish: float = 1.0,
        catch_up_frames: int = 6,
        warm_up: bool = False,
    ) -> None:
        self.sim = sim
        self.name = name or sim.spec.name
        self.wire_dtype: WireDtype = wire_dtype
        self.recorder = recorder
        self.sinks = FanOut(log_interval=log_interval)
        self.max_payload = int(max_payload)
        self.max_queue = int(max_queue)
        self.measure_interval = float(measure_interval)
        self.paused_republish = float(paused_republish)
        self.catch_up_frames = max(1, int(catch_up_frames))
        self._bucket = TokenBucket(command_rate, command_burst)
        self._refusals = RefusalLog(log_interval)
        self._error_log = RefusalLog(log_interval)
        self._queue: collections.deque[tuple[int, Edit]] = collections.deque()
        self._queue_lock = threading.Lock()
        self._listeners: list[ControlListener] = []
        self._seq = 0  # last accepted command's number
        self._control_seq = 0  # last applied command's number
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._sim_lock = threading.Lock()
        self._samples: collections.deque[tuple[float, float, float, float]] = collections.deque(
            maxlen=4096
        )  # (wall [s], sim time [s], step wall [s], publish wall [s]) per frame
        self._samples_lock = threading.Lock()
        self._info: dict[str, Any] | None = None
        self._info_key: tuple[int, int] | None = None
        self._info_lock = threading.Lock()
        self._measures: dict[str, float] = {
            "max_stretch": 0.0,
            "max_speed": 0.0,
            "max_penetration": 0.0,
        }
        self._last_measure = -math.inf
        self._last_frame: Frame | None = None
        self._last_published_index = -1
        self._last_publish = -math.inf
        self._started = time.monotonic()
        self.info_seq = 0
        self.frames = 0  # loop iterations
        self.frames_published = 0
        self.late_frames = 0  # iterations that ended after their deadline
        self.skipped_periods = 0  # frame periods given up when too far behind
        self.errors = 0
        self.commands_accepted = 0
        self.commands_refused = 0
        self.last_refusal = ""
        if warm_up:
            sim.warm_up()
        self._period = float(sim.frame_dt)

    # -- controls ----------------------------------------------------------------------
    def submit_command(self, command: Any) -> dict[str, Any]:
        """Validate one command and queue it for the next frame; any thread.

        Args:
            command: a JSON payload (bytes or str) or an already decoded object.

        Returns:
            ``{"ok": true, "seq": n}`` (n numbers accepted commands; the first frame with
            ``control_seq >= n`` is simulated with it applied), the recorder's reply for a
            ``record`` command, or ``{"ok": false, "error": reason}``.
        """
        if not self._bucket.take():
            return self.refuse(
                f"rate limit: more than {self._bucket.rate:g} commands/s "
                f"(burst {self._bucket.burst:g}); try again later"
            )
        try:
            parsed = self._parse(command)
        except EditError as exc:
            return self.refuse(str(exc))
        reply: dict[str, Any] = {"ok": True}
        if parsed.record is not None:
            reply = self._record({"record": parsed.record})
            if not reply.get("ok", False):
                with self._queue_lock:
                    self.commands_refused += 1
                    self.last_refusal = str(reply.get("error", ""))
                return reply
        edit = parsed.edit
        if edit is None:
            return reply
        reply = {**reply, **self._enqueue(edit)}
        if reply.get("ok") and (edit.dt is not None or edit.integrator is not None):
            check = getattr(self.sim, "check_stability", None)
            warnings = check(edit.integrator, edit.dt) if check else []
            if warnings:  # accepted (a study may want it), but said, and the guard holds it
                reply["warning"] = warnings[0]
                log.warning("accepted command %s: %s", edit.to_json(), warnings[0])
        return reply

    def _parse(self, command: Any) -> Command:
        """A payload (bytes, str: within `max_payload`) or a decoded object -> Command."""
        if isinstance(command, bytes | bytearray | memoryview):
            data = bytes(command[: self.max_payload + 1])
            if len(command) > self.max_payload:
                raise EditError(f"payload of {len(command)} bytes exceeds {self.max_payload}")
            return parse_payload(data)
        if isinstance(command, str):
            if len(command) > self.max_payload:
                raise EditError(f"payload of {len(command)} characters exceeds {self.max_payload}")
            return parse_payload(command)
        return parse_command(command)

    def _record(self, command: dict[str, Any]) -> dict[str, Any]:
        recorder = self.recorder
        if recorder is None:
            return {"ok": False, "error": "record: this server has no recorder"}
        handler = getattr(recorder, "on_record", recorder)  # a callback or an object with one
        try:
            reply = handler(command)
        except Exception as exc:
            log.exception("recorder failed on %s", command)
            return {"ok": False, "error": f"record: {exc}"}
        if not isinstance(reply, dict):
            return {"ok": False, "error": f"record: recorder replied {reply!r}"}
        return reply

    def _enqueue(self, edit: Edit) -> dict[str, Any]:
        with self._queue_lock:
            full = len(self._queue) >= self.max_queue
            if not full:
                self._seq += 1
                seq = self._seq
                self._queue.append((seq, edit))
                self.commands_accepted += 1
        if full:
            return self.refuse(f"queue full: {self.max_queue} commands wait for the loop")
        return {"ok": True, "seq": seq}

    def refuse(self, reason: str) -> dict[str, Any]:
        """Count and log (rate-limited) a refused command; returns the reply to send."""
        with self._queue_lock:
            self.commands_refused += 1
            self.last_refusal = reason
        self._refusals.refused(reason)
        return {"ok": False, "error": reason}

    def pause(self) -> None:
        """Pause the simulation (the loop keeps running and answering commands)."""
        self._enqueue(Edit(pause=True))

    def resume(self) -> None:
        """Resume after `pause`."""
        self._enqueue(Edit(pause=False))

    def add_control_listener(self, listener: ControlListener) -> None:
        """Call ``listener(seq, edit, frame_index)`` on the loop thread for each command as it
        is applied (``frame_index`` is the frame simulated with it). Must return at once."""
        self._listeners.append(listener)

    def remove_control_listener(self, listener: ControlListener) -> None:
        """Stop calling a listener added with `add_control_listener`."""
        self._listeners = [x for x in self._listeners if x is not listener]

    # -- running -----------------------------------------------------------------------
    @property
    def running(self) -> bool:
        """True while the loop's thread runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def period(self) -> float:
        """[s] wall time per frame the loop aims for (= simulated time per frame)."""
        return self._period

    @property
    def last_frame(self) -> Frame | None:
        """The latest frame (published or not)."""
        return self._last_frame

    def start(self) -> None:
        """Start the loop thread (idempotent)."""
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"loop-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> bool:
        """Stop the thread (waits up to `timeout` [s] for the frame in progress) and close
        every sink. Returns True if the thread ended in time."""
        self._stop.set()
        ended = True
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
            ended = not thread.is_alive()
        self.sinks.close()
        return ended

    def run_frames(self, count: int) -> Frame | None:
        """Run `count` frames now on the caller's thread, without pacing (deterministic
        headless use: same commands before the same frames give the same frames).
        Returns the last frame."""
        if self.running:
            raise RuntimeError("run_frames: the loop thread is running; stop() it first")
        frame = None
        for _ in range(int(count)):
            frame = self._iterate()
        return frame

    def _run(self) -> None:
        deadline = time.perf_counter()
        while not self._stop.is_set():
            try:
                self._iterate()
            except Exception:
                self.errors += 1
                if self._error_log.refused("loop error"):
                    log.exception("loop: frame failed (%d errors so far)", self.errors)
            deadline += self._period
            now = time.perf_counter()
            if deadline > now:
                self._stop.wait(deadline - now)
            else:
                self.late_frames += 1
                if now - deadline > self.catch_up_frames * self._period:
                    self.skipped_periods += round((now - deadline) / self._period)
                    deadline = now  # too far behind: drop the backlog, never spiral

    def _drain(self) -> list[tuple[int, Edit]]:
        with self._queue_lock:
            items = list(self._queue)
            self._queue.clear()
        return items

    def _iterate(self) -> Frame:
        """One frame: hand queued commands to the simulation, step, publish."""
        for seq, edit in self._drain():
            self.sim.submit(edit, seq=seq)  # pings too: they take the very path of every command
        t0 = time.perf_counter()
        with self._sim_lock:
            frame = self.sim.step_frame()
        step_wall = time.perf_counter() - t0
        applied = frame.edits  # what the simulation applied in this frame, numbered
        if applied:
            self._control_seq = max(seq for seq, _ in applied)
            if any(edit.changes_model for _, edit in applied):  # colours, offsets, ...
                self.info_seq += 1
                self._period = float(self.sim.frame_dt)
            for seq, edit in applied:
                for listener in self._listeners:
                    try:
                        listener(seq, edit, frame.index)
                    except Exception:
                        if self._error_log.refused("control listener"):
                            log.exception("control listener failed")
        frame = dataclasses.replace(frame, control_seq=self._control_seq)
        self._last_frame = frame
        self.frames += 1
        now = time.monotonic()
        if now - self._last_measure >= self.measure_interval:
            self._last_measure = now
            with self._sim_lock:
                self._measures = self.sim.measure()
        publish_wall = 0.0
        changed = frame.index != self._last_published_index or bool(applied)
        if changed or now - self._last_publish >= self.paused_republish:
            t1 = time.perf_counter()
            payload = encode_frame(frame, dtype=self.wire_dtype)
            self.sinks.offer(frame, payload)
            publish_wall = time.perf_counter() - t1  # a sink that blocks the loop shows here
            self.frames_published += 1
            self._last_published_index = frame.index
            self._last_publish = now
        with self._samples_lock:
            self._samples.append((time.perf_counter(), float(frame.time), step_wall, publish_wall))
        return frame

    # -- reports -----------------------------------------------------------------------
    def stats(self, window: float = 1.0) -> dict[str, Any]:
        """Loop figures over the last `window` seconds, as JSON values.

        fps (frames per wall second), target_fps, real_time_factor (simulated seconds per
        wall second; < 1 when the loop cannot keep up), ms_per_frame (wall time of one
        frame's substeps), ms_per_step (per solver step), ms_publish (median wall time of a
        frame's encoding and hand-over to the sinks), strands, vertices (with [hair]
        followers also guides, drawn_strands), max_stretch
        (largest |l/L - 1|), max_speed [m/s], max_penetration [m], solver_residual (an
        iterating solver's: Simulation.measure; all measured every `measure_interval`), resets (non-finite strand resets), frame (index), time
        (simulated [s]), paused, dropped_frames (by all sinks), frames_published,
        late_frames, skipped_periods (periods given up when too far behind), control_seq (last applied command), commands_accepted,
        commands_refused, last_refusal, sinks, errors, info_seq, uptime_s.
        """
        with self._samples_lock:
            samples = list(self._samples)
        fps = rtf = ms_frame = ms_publish = 0.0
        if samples:
            t_end = samples[-1][0]
            recent = [s for s in samples if s[0] >= t_end - window] or samples[-1:]
            if len(recent) >= 2 and recent[-1][0] > recent[0][0]:
                span = recent[-1][0] - recent[0][0]
                fps = (len(recent) - 1) / span
                rtf = (recent[-1][1] - recent[0][1]) / span
            ms_frame = 1e3 * float(np.mean([s[2] for s in recent]))
            ms_publish = 1e3 * float(np.median([s[3] for s in recent]))
        sim = self.sim
        substeps = int(sim.spec.simulation.substeps)
        frame = self._last_frame
        paused = bool(getattr(getattr(sim, "control", None), "paused", False))
        out = {
            "name": self.name,
            "scene": sim.spec.name,
            "frame": int(frame.index) if frame else 0,
            "time": float(frame.time) if frame else 0.0,
            "fps": fps,
            "target_fps": 1.0 / self._period,
            "real_time_factor": rtf,
            "ms_per_frame": ms_frame,
            "ms_per_step": ms_frame / max(substeps, 1),
            "ms_publish": ms_publish,
            "integrator": sim.spec.simulation.integrator,
            "substeps": substeps,
            "dt": float(sim.spec.simulation.dt),
            "strands": int(sim.model.strand_count),
            "vertices": int(sim.model.vertex_count),
            **_follower_stats(sim),
            # a blow-up that overflows (inf) reads as the largest float: stats stay valid JSON
            **{k: min(float(v), sys.float_info.max) for k, v in self._measures.items()},
            "resets": int(sim.stats.nonfinite_resets + sim.stats.runaway_resets),
            "steps": int(sim.stats.steps),
            "paused": paused,
            "dropped_frames": int(self.sinks.dropped),
            "frames_published": self.frames_published,
            "late_frames": self.late_frames,
            "skipped_periods": self.skipped_periods,
            "control_seq": self._control_seq,
            "commands_accepted": self.commands_accepted,
            "commands_refused": self.commands_refused,
            "last_refusal": self.last_refusal,
            "sinks": self.sinks.describe(),
            "errors": self.errors,
            "info_seq": self.info_seq,
            "uptime_s": time.monotonic() - self._started,
        }
        status = getattr(sim, "status", None)
        if callable(status):
            out["workers"] = status()
        return out

    def settings(self) -> dict[str, Any]:
        """The applied settings (`applied_settings`), read between or during frames: an
        edit being applied shows on the next read."""
        return applied_settings(self.sim)

    def info(self) -> dict[str, Any]:
        """The `info` object (see `info_json`); cached until the model or scene changes."""
        with self._sim_lock:
            key = (id(self.sim.model), id(self.sim.spec))
            if self._info is not None and self._info_key == key:
                return self._info
            snapshot = _Snapshot(
                self.sim.model, self.sim.spec, self.sim.base, float(self.sim.frame_dt),
                getattr(self.sim, "followers", None),
            )  # fmt: skip
        info = info_json(snapshot, name=self.name, wire_dtype=self.wire_dtype)
        info["info_seq"] = self.info_seq
        with self._info_lock:
            self._info, self._info_key = info, key
        return info

    def info_bytes(self) -> bytes:
        """`info` as UTF-8 JSON."""
        return json.dumps(self.info(), separators=(",", ":")).encode()


def _follower_stats(sim: Any) -> dict[str, Any]:
    """guides and drawn_strands of a simulation with [hair] followers; nothing without
    (the loop publishes guides: the followers are drawn by whoever rebuilds them)."""
    followers = getattr(sim, "followers", None)
    if followers is None:
        return {}
    S = int(sim.model.strand_count)
    return {"guides": S, "drawn_strands": S + followers.binding.follower_count}


@dataclasses.dataclass
class _Snapshot:
    """The parts of a simulation that `info_json` reads, taken under the loop's lock."""

    model: Any
    spec: Any
    base: Any
    frame_dt: float
    followers: Any  # sim.followers.Followers or None
