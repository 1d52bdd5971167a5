"""Simulation: the one place where a frame is made.

Stage order of a frame (written down once):
    1. drain the control queue (`submit`: edits apply between frames, never half-way; the
       frame carries the ones it applied, `Frame.edits`)
    2. air velocity from wind and the gust field
    3. for each substep of h = dt:
         a. base pose at the end of the substep -> world roots and root frames
         b. solver step (roots kinematic)
         b'. with [interaction]: hair-hair volume and friction on a grid (sim/interaction.py),
            after which, without a collider, the stage does c and d itself
         c. collision and lengths, strand by strand, root to tip: each vertex alternates
            push-out (in the base frame) and length step, at most collision_iterations
            pushes; the velocity takes the position change / h
         d. guard: a strand with a non-finite value is reset to its rest pose and counted
       Without a collider the solver does c (one length projection) and d for each strand
       in its own pass, right after stepping that strand: the same stages in the same order.
       With one, the collider does c and d (`Collider.resolve`, one pass per strand for
       each of the ellipsoid, the BSP and the SDF): again the same stages. Without a
       collider and with the base at rest, the solver runs every substep of a strand
       (b, c, d each time) in one pass while the strand is in cache.
    4. Frame(index, time, positions): the guides
    5. with [hair] followers, where they are asked for (`follower_pos`, `measure`): the
       follower strands from the frame's guides (sim/followers.py; drawn, never
       simulated), once per frame; a view rebuilds its own from the frames before its
       splines, so a loop that only publishes frames never pays for them
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from sim.bases import build_base
from sim.builder import build, build_followers, build_model, rest_state
from sim.control import AppliedEdit, Control, Edit, HairEdit, quat_slerp, quat_to_matrix
from sim.followers import Followers
from sim.frame import Frame
from sim.interaction import HairInteraction
from sim.kernels.constraints import find_runaway_strands, measure_strands, place_roots
from sim.kernels.sdf import measure_mesh_penetration
from sim.kernels.wind import compute_air_velocity, gust_modes
from sim.model import Model
from sim.scene import MotionSpec, SceneSpec
from sim.solvers import Solver, StepInputs, make_solver

__all__ = ["Simulation", "StepStats", "base_motion_pose", "stable_dt"]

log = logging.getLogger("hairsim.sim")

TOPOLOGY_KEYS = ("length", "segments")
# a base pose change larger than this within one frame is a teleport, not a motion: the
# hair is carried along rigidly instead of being dragged through the base
TELEPORT_DISTANCE = 0.25  # [m] per frame (15 m/s at 60 frames/s)
TELEPORT_ANGLE = math.pi / 3  # [rad] per frame
# the guard resets a strand that is non-finite, or finite but blown up: a vertex faster
# than this (hair in a storm on a fast head moves at tens of m/s), or stretched past 100 %
RUNAWAY_SPEED = 1000.0  # [m/s]
# a solve is converged when its last iteration moves no vertex by more than this share of
# its segment (Solver.residual; docs/ACCURACY.md, "pbd's direct solve": what scenes reach)
RESIDUAL_LIMIT = 0.1
PROBE_SECONDS = 0.25  # [s] of a pbd scene's start taken (and undone) to see it converge
PROPERTY_KEYS = ("mass_per_length", "bend_stiffness", "stretch_stiffness", "damping", "drag")


@dataclass
class StepStats:
    frames: int = 0
    steps: int = 0
    nonfinite_resets: int = 0  # strands the guard reset for a non-finite value
    runaway_resets: int = 0  # ... for a finite blow-up (see RUNAWAY_SPEED)
    solver_failures: int = 0
    # how far the solver's iterations were from converged (Solver.residual): the largest
    # over the last frame's steps and over the run (None: a solver that does not iterate)
    solver_residual: float | None = None
    max_solver_residual: float | None = None
    collisions: int = 0  # vertex push-outs, summed
    max_push: float = 0.0  # [m] largest push-out in the last frame
    step_seconds: float = 0.0  # wall time of the last frame's substeps
    wall_seconds: float = 0.0  # wall time of all frames
    collide_seconds: float = 0.0  # of which collision and length projection
    interaction_seconds: float = 0.0  # of which the hair-hair stage (sim/interaction.py)
    follower_seconds: float = 0.0  # wall time of the follower stage, the last time it ran
    warnings: list[str] = field(default_factory=list)


def stable_dt(model: Model) -> float:
    """Largest stable symplectic-Euler step [s]: 2 / omega_max from a Gershgorin bound on
    M^-1 K (stretch 2(k_{j-1} + k_j), bending ~16 c / l^2 per row) and the damping limit
    h < 2 m / c. Exact for a uniform chain's stretch modes."""
    m = model.vertex_mass.astype(np.float64)
    k = model.segment_stretch_k.astype(np.float64)
    c = model.vertex_bend_k.astype(np.float64)
    L = model.segment_rest_length.astype(np.float64)
    k_prev = np.zeros_like(k)
    k_prev[1:] = k[:-1]
    k_prev[model.strand_offsets[:-1]] = 0.0
    l_safe = np.where(L > 0, L, np.inf)
    free = model.vertex_inv_mass > 0
    rows = 2 * (k + k_prev) + 16 * c / l_safe**2
    w2 = np.max(rows[free] / m[free])
    damp = (model.vertex_drag + model.vertex_damping).astype(np.float64)
    limit = 2.0 / math.sqrt(w2)
    if np.any(damp[free] > 0):
        limit = min(limit, float(np.min(2 * m[free] / np.maximum(damp[free], 1e-300))))
    return limit


def _axis_quat(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    s = math.sin(angle / 2)
    return np.array([math.cos(angle / 2), axis[0] * s, axis[1] * s, axis[2] * s])


def base_motion_pose(
    motion: MotionSpec, t: float, origin: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Scripted base pose (position [m], quaternion) at time t [s]."""
    w = 2 * math.pi * motion.frequency
    if motion.kind == "nod":
        return origin.copy(), _axis_quat((1.0, 0.0, 0.0), motion.amplitude * math.sin(w * t))
    if motion.kind == "shake":
        return origin.copy(), _axis_quat((0.0, 0.0, 1.0), motion.amplitude * math.sin(w * t))
    if motion.kind == "spin":
        return origin.copy(), _axis_quat((0.0, 0.0, 1.0), w * t)
    if motion.kind == "path":
        pts = np.asarray(motion.points, dtype=np.float64)
        seg = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
        total = float(np.sum(seg))
        d = (motion.speed * t) % total if total > 0 else 0.0
        for i, ls in enumerate(seg):
            if d <= ls or i == len(seg) - 1:
                u = d / ls if ls > 0 else 0.0
                p = pts[i] + u * (pts[(i + 1) % len(pts)] - pts[i])
                return origin + p, np.array([1.0, 0.0, 0.0, 0.0])
            d -= ls
    return origin.copy(), np.array([1.0, 0.0, 0.0, 0.0])


class Simulation:
    """Model + State + Control + solver; ``submit`` edits, ``step_frame`` advances."""

    def __init__(self, spec: SceneSpec) -> None:
        self.spec = spec
        self.model, self.state, self.base = build(spec)
        self._scene_strand_count = self.model.strand_count
        self.control = Control(
            gravity=np.asarray(spec.simulation.gravity, dtype=np.float64),
            wind_velocity=np.asarray(spec.wind.velocity, dtype=np.float64),
            turbulence=spec.wind.turbulence,
            base_pos=self.base.initial_pos.copy(),
            base_scripted=spec.base.motion.kind != "none",
        )
        self.stats = StepStats()
        self.frame_index = 0
        self._last_reset_log = -1e9
        self._pending_frames = 0  # frames to advance while paused ("step" commands)
        self._queue: queue.SimpleQueue[AppliedEdit] = queue.SimpleQueue()
        self._seq = 0  # the last sequence number given to a submitted edit
        self._seq_lock = threading.Lock()
        self._modes = gust_modes(spec.wind.seed, spec.wind.gust_length, spec.wind.gust_period)
        self._instant = 0  # raised whenever the positions may have changed (follower_pos)
        self._set_model(self.model)
        self.stats.warnings.extend(spec.warnings)
        self.stats.warnings.extend(self.base.warnings)
        self.stats.warnings.extend(self._push_roots_out())
        self._bind_followers()
        self.stats.warnings.extend(self.check_stability())
        for w in self.stats.warnings:
            log.warning("%s", w)

    # -- set-up -------------------------------------------------------------------------
    def _set_model(self, model: Model) -> None:
        self.model = model
        V, S, P = model.vertex_count, model.strand_count, model.partition_count
        sim = self.spec.simulation
        self.solver: Solver = make_solver(
            sim.integrator, model, iterations=sim.iterations, order=sim.order
        )
        self.state.forget()  # a new solver (or model) starts with no memory of past steps
        self.air_vel = np.zeros((V, 3), dtype=model.dtype)
        self.root_pos = np.zeros((S, 3))
        self.root_frame = np.zeros((S, 3, 3))
        self._roots_pose = b""  # base pose root_pos / root_frame were placed at
        self._bad = np.zeros(S, dtype=np.uint8)
        self._depth = np.zeros(P)
        self._count = np.zeros(P, dtype=np.int64)
        self._stretch = np.zeros(P)
        self._speed = np.zeros(P)
        ia = self.spec.interaction  # the hair-hair stage, bound to this model (or none)
        self.interaction = None if ia is None else HairInteraction(
            model, ia, length_tolerance=sim.length_tolerance
        )  # fmt: skip

    def _bind_followers(self) -> None:
        """The follower stage of the current model (None without [hair] followers)."""
        m = self.model
        binding = build_followers(self.spec, self.base, m)
        self.followers = None if binding is None else Followers(
            binding, m.strand_offsets, m.partition_strand_offsets, self.base.collider, m.dtype
        )  # fmt: skip
        self._followed: tuple[int, int] | None = None  # the instant they were computed at

    @property
    def follower_pos(self) -> np.ndarray | None:
        """[m] (V_f, 3) the followers of the current instant (stage 5), world frame,
        computed on the first ask after a frame; None without followers. The array is
        reused: copy it to keep it."""
        if self.followers is None:
            return None
        st = self.state
        key = (id(st), self._instant)
        if key != self._followed:
            t0 = time.perf_counter()
            self.followers.compute(st.vertex_pos, st.base_pos, st.base_quat)
            self.stats.follower_seconds = time.perf_counter() - t0
            self._followed = key
        return self.followers.positions

    def _push_roots_out(self) -> list[str]:
        """Roots that start inside the collision surface are moved out (with their
        strands' rest shapes) and counted: a root cannot be pushed while simulating."""
        if self.base.collider is None:
            return []
        m = self.model
        margin = self.spec.base.margin
        surface = self.base.collider.surface
        if surface is not None:
            # a mesh: its triangles say where the surface is (a collider's own surface,
            # such as an SDF's level set, is off it by the collider's error)
            roots = m.strand_root_local.astype(np.float64)
            closest, signed = surface.closest(roots)
            depth = np.maximum(-signed, 0.0)
            bad = np.flatnonzero(depth > margin * 1.01 + 1e-6)  # deeper than the margin band
            shift = closest - roots  # onto the surface itself
        else:
            roots = m.strand_root_local.astype(m.dtype)
            moved = roots.copy()
            one = np.array([0, len(roots)], dtype=np.int64)
            push, count = np.zeros(1), np.zeros(1, dtype=np.int64)
            self.base.collider.collide(
                moved, np.ones(len(roots), dtype=m.dtype), one, np.eye(3), np.zeros(3), push,
                count,
            )  # fmt: skip
            shift = (moved - roots).astype(np.float64)
            dist = np.linalg.norm(shift, axis=1)
            depth = dist - margin
            # within the margin band is where roots belong; deeper is inside the body
            bad = np.flatnonzero(dist > margin * 1.01 + 1e-6)
            shift[bad] *= (depth[bad] / dist[bad])[:, None]  # onto the surface itself
        if len(bad) == 0:
            return []
        for s in bad:
            a, b = m.strand_offsets[s], m.strand_offsets[s + 1]
            m.vertex_rest_local[a:b] += shift[s]
            m.strand_root_local[s] += shift[s]
        self.state = rest_state(m, self.state.base_pos, self.state.base_quat)
        return [
            f"{len(bad)} root(s) started inside the collision surface (by up to "
            f"{float(depth[bad].max()):.3g} m) and were moved out with their strands"
        ]

    def check_stability(self, integrator: str | None = None, dt: float | None = None) -> list[str]:
        """Warnings about the chosen step (or the one an edit would choose): explicit past
        its stability limit."""
        sim = self.spec.simulation
        integrator = sim.integrator if integrator is None else integrator
        dt = sim.dt if dt is None else dt
        if integrator != "explicit":
            return []
        limit = stable_dt(self.model)
        if dt > limit:
            return [
                f"explicit integrator: dt = {dt:.3g} s exceeds its stability limit "
                f"{limit:.3g} s (from stiffness and mass); the run will blow up and strands "
                f"will be reset: use dt <= {limit:.3g} s, more substeps, or 'implicit'/'pbd'"
            ]
        return []

    @property
    def frame_dt(self) -> float:
        return self.spec.simulation.dt * self.spec.simulation.substeps

    # -- controls -----------------------------------------------------------------------
    def submit(self, edit: Edit, *, seq: int | None = None) -> int:
        """Queue an edit for the next frame (any thread); returns its sequence number.

        Args:
            edit: the edit (`sim.control.Edit.from_json` makes one of a JSON command).
            seq: its number where the caller numbers edits (the service's loop numbers
                accepted commands 1, 2, ... and replies with the number); None: one more
                than the last number given.
        """
        if not isinstance(edit, Edit):
            raise TypeError(
                f"Simulation.submit: expected a sim.control.Edit, got {type(edit).__name__} "
                "(Edit.from_json validates a JSON command)"
            )
        with self._seq_lock:
            self._seq = self._seq + 1 if seq is None else max(self._seq, int(seq))
            number = self._seq if seq is None else int(seq)
            self._queue.put(AppliedEdit(number, edit))
        return number

    def apply_submitted(self) -> tuple[AppliedEdit, ...]:
        """Apply every queued edit now, in the order submitted; returns them (the first
        stage of `step_frame`, which is the only other caller)."""
        applied = []
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return tuple(applied)
            self.apply(item.edit)
            applied.append(item)

    def apply(self, edit: Edit) -> None:
        """Apply one edit now (between frames only), in a fixed order: wind, gravity, base,
        pause, step, solver settings, hair, reset."""
        c = self.control
        if edit.wind is not None:
            if edit.wind.velocity is not None:
                c.wind_velocity = np.asarray(edit.wind.velocity, dtype=np.float64)
            if edit.wind.turbulence is not None:
                c.turbulence = float(edit.wind.turbulence)
        if edit.gravity is not None:
            c.gravity = np.asarray(edit.gravity, dtype=np.float64)
        if edit.base is not None:
            b = edit.base
            if b.position is not None:
                c.base_pos = np.asarray(b.position, dtype=np.float64)
            if b.orientation is not None:
                q = np.asarray(b.orientation, dtype=np.float64)
                c.base_quat = q / np.linalg.norm(q)
            c.base_scripted = bool(b.scripted)
        if edit.pause is not None:
            c.paused = edit.pause
        if edit.step is not None:
            self._pending_frames += edit.step
        settings = {"integrator": edit.integrator, "substeps": edit.substeps, "dt": edit.dt}
        solver = {k: v for k, v in settings.items() if v is not None}
        if solver:
            self.spec = self.spec.with_simulation(**solver)
            self._set_model(self.model)
        if edit.hair is not None:
            self._apply_hair(edit.hair)
        if edit.reset:
            self.reset()

    def _apply_hair(self, edit: HairEdit) -> None:
        if edit.density is not None:
            self._rebuild_density(edit.density)
        hair = edit.changes()
        if not hair:
            return
        old = self.spec.hair
        self.spec = self.spec.with_hair(**hair)
        props = self.base.properties
        for key in (*PROPERTY_KEYS, "length"):
            if key in hair and getattr(old, key) != 0:
                # relative first: new / old overflows for a tiny (subnormal) old value
                props[key] = props[key] / getattr(old, key) * hair[key]
            elif key in hair:
                props[key] = np.full_like(props[key], hair[key])
        if "color" in hair:
            props["color"] = np.tile(
                np.asarray(hair["color"], dtype=np.float64), (len(props["color"]), 1)
            )
        model = build_model(self.spec, self.base)
        self._set_model(model)
        self._bind_followers()
        if any(k in hair for k in TOPOLOGY_KEYS):
            self.reset()  # new vertices: the strands restart at rest, the clock goes on

    def _rebuild_density(self, factor: float) -> None:
        """Regrow the hair with factor x the scene's strand count (same seed, same base
        pose); an explicit base has a fixed list of roots, so it keeps them."""
        if self.spec.base.kind == "explicit":
            log.warning("hair.density: an explicit base lists its roots; nothing to regrow")
            return
        count = max(1, round(self._scene_strand_count * factor))
        self.spec = replace(self.spec, base=replace(self.spec.base, strand_count=count))
        self.base = build_base(self.spec.base, self.spec.hair)
        self._set_model(build_model(self.spec, self.base))
        self._bind_followers()
        self.reset()

    def reset(self) -> None:
        """Every strand of the current model back to its rest pose at the current base
        pose, at rest; the simulated time goes on (a frame's time never steps back)."""
        t = self.state.time
        self.state = rest_state(self.model, self.state.base_pos, self.state.base_quat)
        self.state.time = t
        self._instant += 1

    # -- stepping -----------------------------------------------------------------------
    def _target_pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        c = self.control
        if c.base_scripted:
            return base_motion_pose(self.spec.base.motion, t, self.base.initial_pos)
        return c.base_pos, c.base_quat

    def step_frame(self) -> Frame:
        """Apply the submitted edits, then advance one frame (``substeps`` solver steps)
        unless paused; returns the Frame, which carries the edits applied (`Frame.edits`)."""
        applied = self.apply_submitted()
        if not self.control.paused or self._pending_frames > 0:
            if self.control.paused:
                self._pending_frames -= 1
            self.advance(self.spec.simulation.substeps)
            self.frame_index += 1
        return self.frame(edits=applied)

    def frame(self, *, edits: tuple[AppliedEdit, ...] = ()) -> Frame:
        """The current instant as a Frame (positions copied), carrying `edits`."""
        return Frame(
            index=self.frame_index,
            time=self.state.time,
            positions=self.state.vertex_pos.copy(),
            strand_count=self.model.strand_count,
            base_pos=self.state.base_pos.copy(), base_quat=self.state.base_quat.copy(),
            edits=edits,
        )  # fmt: skip

    def advance(self, steps: int) -> None:
        """``steps`` solver steps of dt with collision, constraints and the guard."""
        t0 = time.perf_counter()
        m, st, c = self.model, self.state, self.control
        h = self.spec.simulation.dt
        sim = self.spec.simulation
        amp = c.turbulence * max(float(np.linalg.norm(c.wind_velocity)), 1.0)
        compute_air_velocity(
            m.partition_vertex_offsets, st.vertex_pos, c.wind_velocity, amp,
            self._modes, st.time, self.air_vel,
        )  # fmt: skip
        p0, q0 = st.base_pos.copy(), st.base_quat.copy()
        p1, q1 = self._target_pose(st.time + h * steps)
        if self._is_teleport(p0, q0, p1, q1):
            self._carry_hair(p0, q0, p1, q1)
            p0, q0 = st.base_pos.copy(), st.base_quat.copy()
        inputs = StepInputs(c.gravity, self.air_vel, self.root_pos, self.root_frame)
        collider = self.base.collider
        self.stats.max_push = 0.0
        # without a collider and with the base at rest the solver runs every step of a
        # strand in one pass while the strand is in cache (same steps, same order)
        resting = not self.control.base_scripted and self._pose_key(p0, q0) == self._pose_key(
            p1, q1
        )
        interaction = self.interaction
        alone = collider is None and interaction is None  # nothing between the solver's stages
        chunk = steps if alone and resting and steps > 0 else 1
        residual: float | None = None
        for k in range(0, steps, chunk):
            u = (k + chunk) / steps
            if self.control.base_scripted:
                bp, bq = self._target_pose(st.time + h)
            else:
                bp, bq = p0 + u * (p1 - p0), quat_slerp(q0, q1, u)
            R = quat_to_matrix(bq)
            pose = self._pose_key(bp, bq)
            if pose != self._roots_pose:  # a resting base keeps its roots: no kernel launch
                place_roots(
                    m.strand_root_local, m.strand_frame_local, R, bp, self.root_pos,
                    self.root_frame,
                )  # fmt: skip
                self._roots_pose = pose
            # without a collider the solver finishes each strand in its own pass (c, d)
            finish = alone
            bad = self.solver.step(
                st, inputs, h,
                length_tolerance=sim.length_tolerance if finish else 0.0,
                bad=self._bad if finish else None, steps=chunk,
            )  # fmt: skip
            if self.solver.residual is not None:
                residual = max(residual or 0.0, self.solver.residual)
            st.base_pos, st.base_quat = np.asarray(bp, dtype=np.float64), bq
            if interaction is not None:  # hair-hair, then (without a collider) c and d
                ti = time.perf_counter()
                interaction.step(st, h)
                if collider is None:
                    bad = interaction.constrain(st, h, sim.length_tolerance, self._bad)
                self.stats.interaction_seconds += time.perf_counter() - ti
            if collider is not None:  # stages c and d
                tc = time.perf_counter()
                bad = collider.resolve(
                    m, st, R, np.asarray(bp, dtype=np.float64), sim.collision_iterations,
                    sim.length_tolerance, 1.0 / h, self._depth, self._count, self._bad,
                )  # fmt: skip
                self.stats.collisions += int(self._count.sum())
                self.stats.max_push = max(self.stats.max_push, float(self._depth.max()))
                self.stats.collide_seconds += time.perf_counter() - tc
            if bad:
                self._reset_strands(np.flatnonzero(self._bad), R, bp, runaway=False)
            for _ in range(chunk):
                st.time += h
            self.stats.steps += chunk
        if steps and find_runaway_strands(
            m.strand_offsets, m.partition_strand_offsets, m.strand_length, self.root_pos,
            st.vertex_pos, st.vertex_vel, RUNAWAY_SPEED, self._bad,
        ):  # fmt: skip
            self._reset_strands(np.flatnonzero(self._bad), R, bp, runaway=True)
        self.stats.frames += 1
        self.stats.solver_failures = self.solver.failures
        if residual is not None:
            self.stats.solver_residual = residual
            self.stats.max_solver_residual = max(self.stats.max_solver_residual or 0.0, residual)
        dt_wall = time.perf_counter() - t0
        self.stats.step_seconds = dt_wall
        self.stats.wall_seconds += dt_wall
        self._instant += 1

    @staticmethod
    def _pose_key(p: np.ndarray, q: np.ndarray) -> bytes:
        """A base pose as bytes: equal keys, equal roots."""
        return np.asarray(p, dtype=np.float64).tobytes() + np.asarray(q).tobytes()

    def _is_teleport(self, p0, q0, p1, q1) -> bool:
        """A base jump too large to be motion within one frame (a teleport)."""
        turn = 2 * math.acos(min(1.0, abs(float(np.dot(q0, q1)))))
        return bool(np.linalg.norm(p1 - p0) > TELEPORT_DISTANCE or turn > TELEPORT_ANGLE)

    def _carry_hair(self, p0, q0, p1, q1) -> None:
        """Move every strand rigidly with a teleported base (positions and velocities)."""
        st = self.state
        R0, R1 = quat_to_matrix(q0), quat_to_matrix(q1)
        R = R1 @ R0.T
        pos = st.vertex_pos.astype(np.float64)
        st.vertex_pos[:] = (pos - p0) @ R.T + p1
        st.vertex_vel[:] = st.vertex_vel.astype(np.float64) @ R.T
        st.base_pos, st.base_quat = np.asarray(p1, dtype=np.float64).copy(), np.asarray(q1).copy()
        st.forget()
        log.info("base teleported by %.3g m: hair carried along", float(np.linalg.norm(p1 - p0)))

    def _reset_strands(
        self, strands: np.ndarray, R: np.ndarray, p: np.ndarray, *, runaway: bool
    ) -> None:
        """Strands back to rest at the base pose (R, p), counted as non-finite or runaway."""
        m, st = self.model, self.state
        for s in strands:
            a, b = m.strand_offsets[s], m.strand_offsets[s + 1]
            st.vertex_pos[a:b] = m.vertex_rest_local[a:b] @ R.T + p
            st.vertex_vel[a:b] = 0.0
        if runaway:
            self.stats.runaway_resets += len(strands)
        else:
            self.stats.nonfinite_resets += len(strands)
        st.forget()
        now = time.monotonic()
        if now - self._last_reset_log > 5.0:  # rate-limited: a blow-up must not flood the log
            log.warning(
                "reset %d strand(s) with %s (%d non-finite, %d blown up so far)",
                len(strands), "a finite blow-up" if runaway else "non-finite values",
                self.stats.nonfinite_resets, self.stats.runaway_resets,
            )  # fmt: skip
            self._last_reset_log = now

    def warm_up(self) -> float:
        """Compile (or load from cache) every kernel this scene uses by taking one step
        and undoing it; returns the seconds it took. pbd takes the first PROBE_SECONDS
        instead and warns if its iterations did not converge there (probe_warning)."""
        t0 = time.perf_counter()
        saved, stats = self.state.copy(), replace(self.stats, warnings=list(self.stats.warnings))
        probe = self.spec.simulation.integrator == "pbd"
        frames = max(1, round(PROBE_SECONDS / self.frame_dt)) if probe else 0
        self.advance(1)
        for _ in range(frames):
            self.advance(self.spec.simulation.substeps)
        self.measure()
        warning = self.probe_warning(self.stats.max_solver_residual, frames * self.frame_dt)
        self.state, self.stats = saved, stats  # a State's copy is all a step carries over
        self._instant += 1
        if warning is not None:
            log.warning("%s", warning)
            self.stats.warnings.append(warning)
        return time.perf_counter() - t0

    def probe_warning(self, residual: float | None, seconds: float) -> str | None:
        """The warning for a solver whose last iterations still moved vertices by more
        than RESIDUAL_LIMIT of a segment (Solver.residual) over ``seconds``, with what to
        change; None if it converged (or does not iterate)."""
        if residual is None or residual <= RESIDUAL_LIMIT:
            return None
        sim = self.spec.simulation
        what = "Newton iteration" if sim.integrator == "pbd" else "stretch projection"
        return (
            f"{sim.integrator}: the solve does not converge at {sim.iterations} iterations and "
            f"dt = {sim.dt:.3g} s: its last {what} still moved vertices by up to "
            f"{residual:.2g} of a segment (limit {RESIDUAL_LIMIT:g}) in {seconds:.3g} s; "
            "raise [simulation] iterations or lower dt"
        )

    # -- measures -----------------------------------------------------------------------
    def _penetration(
        self, vertex_pos: np.ndarray, inv_mass: np.ndarray, partition_vertex_offsets: np.ndarray
    ) -> float:
        """[m] the largest depth of a free vertex below the collision surface: for a mesh,
        exactly against its triangles, whichever collider stepped the hair; 0 without a
        collider."""
        st = self.state
        collider = self.base.collider
        if collider is None:
            return 0.0
        R = quat_to_matrix(st.base_quat)
        depth = np.zeros(len(partition_vertex_offsets) - 1)
        surface = collider.surface
        if surface is not None:
            b = surface.bsp
            measure_mesh_penetration(
                vertex_pos, inv_mass, partition_vertex_offsets, R,
                np.asarray(st.base_pos, dtype=np.float64), b.node_plane, b.node_front,
                b.node_back, b.cell_origin, b.cell_inv_size, b.cell_node, surface.tri,
                surface.node_lo, surface.node_hi, surface.node_child, surface.node_start,
                surface.node_count, surface.order, depth,
            )  # fmt: skip
            return float(depth.max())
        probe = vertex_pos.copy()
        count = np.zeros(len(depth), dtype=np.int64)
        collider.collide(
            probe, inv_mass, partition_vertex_offsets, R, st.base_pos, depth, count
        )  # fmt: skip
        # the collider moves points to `margin` outside its surface: depth below the
        # surface itself is what it moved beyond that margin
        return max(0.0, float(depth.max()) - self.spec.base.margin)

    def measure(self) -> dict[str, float]:
        """max_stretch (largest |l/L - 1|), max_speed [m/s], max_penetration [m] (largest
        depth of a vertex below the collision surface: for a mesh, exactly against its
        triangles, whichever collider stepped the hair); with collision = "sdf" also
        sdf_error_max, sdf_error_median [m] (the grid's zero level set against the mesh,
        measured at build) and sdf_resolution, sdf_spacing [m]; with an iterating solver
        (pbd, implicit with its projection) solver_residual, the largest over the last
        frame's steps of what its last iteration left (Solver.residual); with [interaction] also
        max_density and target_density [kg/m^3] (the grid's largest node density in the
        last step, and the target); with [hair] followers follower_max_penetration [m],
        measured alike on the followers of this instant (`follower_pos`)."""
        m, st = self.model, self.state
        measure_strands(
            m.strand_offsets, m.partition_strand_offsets, m.segment_rest_length,
            st.vertex_pos, st.vertex_vel, self._stretch, self._speed,
        )  # fmt: skip
        collider = self.base.collider
        penetration = self._penetration(
            st.vertex_pos, m.vertex_inv_mass, m.partition_vertex_offsets
        )
        out: dict[str, float] = {}
        fit = collider.fit if collider is not None else None
        if fit is not None:  # the SDF grid's own error, measured when it was built
            out = {
                "sdf_error_max": fit.error_max,
                "sdf_error_median": fit.error_median,
                "sdf_resolution": fit.resolution,
                "sdf_spacing": fit.grid.spacing,
            }
        follower_pos = self.follower_pos
        if self.followers is not None and follower_pos is not None:
            f = self.followers
            out["follower_max_penetration"] = self._penetration(
                follower_pos, f.inv_mass, f.binding.partition_vertex_offsets
            )
        out = {
            "max_stretch": float(self._stretch.max()),
            "max_speed": float(self._speed.max()),
            "max_penetration": penetration,
            **out,
        }
        if self.stats.solver_residual is not None:
            out["solver_residual"] = self.stats.solver_residual
        if self.interaction is not None:
            out["max_density"] = self.interaction.max_density
            out["target_density"] = self.interaction.target_density
        return out
