"""Peers on the same chart: hairsim beside PyElastica and MuJoCo 4's 1D flex rod.

    hairsim bench peers [--quick] [--out DIR]

Needs the optional extras (``uv sync --extra peers`` or ``pip install 'hairsim[peers]'``);
without them it exits with status 2 and names the missing package.

One real human hair in every code (L = 0.2 m, 32 segments, EI 4e-9 N m^2, EA 13 N,
5e-6 kg/m, g = 9.81 m/s^2, clamped horizontally at the root); the parameter mapping is
the pure functions below (``pyelastica_params``, ``mujoco_params``), written down in
docs/ACCURACY.md ("Peers").

Cases:
- ``cantilever``: the static sag (Gamma = 98), damping 5 /s (critical for the first
  mode), run for ``SETTLE_S``; tip error against the elastica (tests/reference/elastica.py).
- ``released``: released from horizontal, no damping, T = 0.2 s; tip error against a
  hairsim run converged in space and time (explicit, 128 segments, half its stable step),
  read at the same material points: a continuum reference, so that every code's error
  includes its own discretisation at 32 segments, not only its time stepping.

Both peers clamp with a short ghost edge held behind the root (GHOST_FRACTION), MuJoCo's
edge constraints are made as stiff as it allows, and it runs with island discovery off
(its cheapest: on, as in its defaults, 100 rods in one model cost 4.6x more). Its 100
strands are timed in one model and as 100 one-rod models (the cheaper counts), and in
one model with its defaults, kept beside ('its defaults'). Every code runs on one thread;
hairsim's 100 strands are timed on 2 threads as well (its engine is parallel over strand
partitions, the peers step on one), reported beside, never in place of, the one-thread
ratios. hairsim's BDF2 also runs in float32 ('/f32').

Per row: tip error / L, wall time per simulated second for 1 and for 100 strands (the
100-strand runs step for COST_S simulated seconds or a bounded wall time, whichever comes
first, and the cost is the wall time over the simulated time reached; where that is less
than the case's own time the JSON marks it extrapolated), and
per code the stable step (largest dt of a bounded search that stays finite and bounded on
the released case). Writes peers.json and peers.png in DIR.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

EXTRAS = {"elastica": "pyelastica", "mujoco": "mujoco"}  # import name -> PyPI name
INSTALL = "uv sync --extra peers  (or: pip install 'hairsim[peers]')"
REFERENCE_BUDGET_S = 600.0  # [s] of wall time for each reference run
SETTLE_S = 6.0  # [s] simulated time to rest for the cantilever (e^-15 of the first mode)
RELEASED_S = 0.2  # [s]
COST_S = SETTLE_S  # [s] simulated for a 100-strand cost (or until its wall budget is spent)
STATIC_DAMPING = 5.0  # [1/s]
DT_CAP = 1.0 / 60.0  # [s] the stable-step search looks no further than one frame
STRAND_SPACING = 0.005  # [m] between roots along y
POISSON_ELASTICA = 0.5  # PyElastica's default (incompressible), G = E / 3
POISSON_MUJOCO = 0.3  # MuJoCo needs nu < 0.5; it only sets torsion, which a planar sag never loads
ELASTICA_INERTIA_SCALE = 1e4  # static case only: see _static_pyelastica
# The peers clamp a rod by fixing its first edge. A ghost edge this fraction of a segment
# long, pinned behind the root, gives the root vertex a bending cell of (1 + 1/20) l / 2,
# close to hairsim's half cell (docs/ACCURACY.md: a full cell costs 2.4 % at 32 segments).
GHOST_FRACTION = 0.05


@dataclass(frozen=True)
class Hair:
    """One strand's physics, in hairsim's parameters [SI]."""

    length: float = 0.2  # [m]
    segments: int = 32
    bend_stiffness: float = 4e-9  # EI [N m^2]
    stretch_stiffness: float = 13.0  # EA [N]
    mass_per_length: float = 5e-6  # mu [kg/m]
    gravity: float = 9.81  # [m/s^2], along -z
    damping: float = 0.0  # [1/s], force = -damping * m * v


HAIR = Hair()


# -- parameter mapping (pure: no peer is imported) ----------------------------------------
def hair_radius(hair: Hair) -> float:
    """Radius [m] of the solid circular section with both EI and EA: EI/EA = r^2 / 4."""
    return 2.0 * math.sqrt(hair.bend_stiffness / hair.stretch_stiffness)


def second_moment(radius: float) -> float:
    """I = pi r^4 / 4 [m^4] of a solid circle."""
    return math.pi * radius**4 / 4.0


def gamma(hair: Hair) -> float:
    """Gamma = mu g L^3 / EI, the cantilever's one dimensionless number."""
    return hair.mass_per_length * hair.gravity * hair.length**3 / hair.bend_stiffness


def pyelastica_params(hair: Hair) -> dict[str, float]:
    """CosseratRod.straight_rod and damper arguments for ``hair``: a ghost element and
    the strand's segments; the ghost's two nodes and its director are held."""
    r = hair_radius(hair)
    area = math.pi * r * r
    young = hair.stretch_stiffness / area  # = EI / I by the choice of r
    ghost = GHOST_FRACTION * hair.length / hair.segments
    return {
        "n_elements": hair.segments + 1,
        "ghost_length": ghost,
        "base_length": hair.length + ghost,
        "base_radius": r,
        "density": hair.mass_per_length / area,
        "youngs_modulus": young,
        "shear_modulus": young / (2.0 * (1.0 + POISSON_ELASTICA)),
        "uniform_damping_constant": hair.damping,  # v *= exp(-c dt): force -c m v exactly
        "gravity": hair.gravity,
    }


def mujoco_params(hair: Hair) -> dict[str, float]:
    """flexcomp (dim 1) attributes and per-body edits for ``hair``.

    MuJoCo's rod has no stretch law: edges are equality constraints (made stiff, see
    ``_mujoco_xml``). A short ghost edge behind the root is pinned to the world
    (``pin id="0 1"``) so that the clamp holds the root tangent and the free rod is L long.
    flexcomp gives every vertex mass/npoint; the tip is set to half a segment's mass after
    compiling (lumped masses mu l_vor, as in hairsim and PyElastica).
    """
    r = hair_radius(hair)
    seg = hair.length / hair.segments
    m_vertex = hair.mass_per_length * seg
    return {
        "radius": r,
        "young": hair.bend_stiffness / second_moment(r),
        "poisson": POISSON_MUJOCO,
        "spacing": seg,
        "ghost_length": GHOST_FRACTION * seg,
        "count": hair.segments + 2,  # ghost vertex + root + segments
        "flexcomp_mass": m_vertex * (hair.segments + 2),
        "vertex_mass": m_vertex,
        "tip_mass": m_vertex / 2.0,
        "vertex_damping": hair.damping * m_vertex,  # dof damping [N s/m] = c m
        "tip_damping": hair.damping * m_vertex / 2.0,
        "gravity": hair.gravity,
    }


def bend_stiffness_of(young: float, radius: float) -> float:
    """EI [N m^2] a peer's modulus and radius give."""
    return young * second_moment(radius)


def stretch_stiffness_of(young: float, radius: float) -> float:
    """EA [N]."""
    return young * math.pi * radius**2


def mass_per_length_of(density: float, radius: float) -> float:
    """mu [kg/m] from a density [kg/m^3] and radius."""
    return density * math.pi * radius**2


def missing_extras() -> list[str]:
    """PyPI names of the peer packages that cannot be imported here."""
    return [pypi for mod, pypi in EXTRAS.items() if importlib.util.find_spec(mod) is None]


# -- runners: one interface over the three codes -------------------------------------------
class Runner(Protocol):
    dt: float
    time: float

    def step(self, steps: int) -> None: ...
    def positions(self) -> np.ndarray: ...  # [m], (strands, vertices, 3), root first


def _roots(strands: int) -> list[list[float]]:
    return [[0.0, STRAND_SPACING * i, 0.0] for i in range(strands)]


class RunHairsim:
    def __init__(
        self, hair: Hair, integrator: str, dt: float, strands: int, dtype: str = "float64"
    ) -> None:
        """integrator: a hairsim integrator, or 'bdf2' (implicit with order 2)."""
        from bench import scheme_keys
        from sim.scene import parse_scene
        from sim.simulation import Simulation

        doc = {
            "simulation": {**scheme_keys(integrator), "dt": dt, "dtype": dtype,
                           "length_tolerance": 0.0,
                           "gravity": [0.0, 0.0, -hair.gravity]},
            "hair": {"length": hair.length, "segments": hair.segments,
                     "mass_per_length": hair.mass_per_length,
                     "bend_stiffness": hair.bend_stiffness,
                     "stretch_stiffness": hair.stretch_stiffness,
                     "damping": hair.damping, "drag": 0.0},
            "base": {"kind": "explicit", "roots": _roots(strands),
                     "directions": [[1.0, 0.0, 0.0]]},
        }  # fmt: skip
        self.sim = Simulation(parse_scene(doc, name="peers"))
        self.sim.warm_up()
        self.dt, self.strands, self.n = dt, strands, hair.segments + 1

    @property
    def time(self) -> float:
        return float(self.sim.state.time)

    def step(self, steps: int) -> None:
        self.sim.advance(steps)

    def positions(self) -> np.ndarray:
        x = self.sim.state.vertex_pos.astype(np.float64)
        return x.reshape(self.strands, self.n, 3)

    def blew_up(self) -> bool:
        s = self.sim.stats
        return s.nonfinite_resets + s.runaway_resets > 0


class RunElastica:
    """PyElastica CosseratRod strands, PositionVerlet. ``inertia_scale`` multiplies the
    rods' rotational inertia (statics do not depend on it)."""

    def __init__(self, hair: Hair, dt: float, strands: int, *, inertia_scale: float = 1.0) -> None:
        import elastica as ea

        class Collection(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping):
            pass

        p = pyelastica_params(hair)
        self.sim, self.rods = Collection(), []
        logging.disable(logging.WARNING)  # each hair-thin rod warns that its inertia is tiny
        for root in _roots(strands):
            x = np.zeros((3, p["n_elements"] + 1))
            x[0] = np.concatenate(
                ([-p["ghost_length"]], np.linspace(0.0, hair.length, hair.segments + 1))
            )
            x[1] = root[1]
            rod = ea.CosseratRod.straight_rod(
                p["n_elements"], x[:, 0].copy(), np.array([1.0, 0.0, 0.0]),
                np.array([0.0, 0.0, 1.0]), p["base_length"], p["base_radius"], p["density"],
                youngs_modulus=p["youngs_modulus"], shear_modulus=p["shear_modulus"], position=x,
            )  # fmt: skip
            rod.mass_second_moment_of_inertia *= inertia_scale
            rod.inv_mass_second_moment_of_inertia /= inertia_scale
            self.sim.append(rod)
            self.sim.constrain(rod).using(
                ea.FixedConstraint, constrained_position_idx=(0, 1), constrained_director_idx=(0,)
            )
            self.sim.add_forcing_to(rod).using(
                ea.GravityForces, acc_gravity=np.array([0.0, 0.0, -p["gravity"]])
            )
            if p["uniform_damping_constant"] > 0:
                self.sim.dampen(rod).using(
                    ea.AnalyticalLinearDamper,
                    uniform_damping_constant=p["uniform_damping_constant"], time_step=dt,
                )  # fmt: skip
            self.rods.append(rod)
        logging.disable(logging.NOTSET)
        self.sim.finalize()
        self.stepper = ea.PositionVerlet()
        self.dt, self.time = dt, 0.0

    def step(self, steps: int) -> None:
        t, dt, stepper, sim = self.time, self.dt, self.stepper, self.sim
        for _ in range(steps):
            t = stepper.step(sim, t, dt)
        self.time = float(t)

    def positions(self) -> np.ndarray:
        return np.stack([rod.position_collection.T[1:] for rod in self.rods])  # no ghost


def _points(ghost_x: float, seg: float, segments: int, y: float) -> str:
    xs = [ghost_x, *(i * seg for i in range(segments + 1))]
    return " ".join(f"{x!r} {y!r} 0" for x in xs)


def _mujoco_xml(hair: Hair, dt: float, strands: int) -> str:
    p = mujoco_params(hair)
    seg = p["spacing"]
    edges = " ".join(f"{i} {i + 1}" for i in range(p["count"] - 1))
    # edge constraints: time constant 2 dt (the least MuJoCo allows) and impedance 0.9999
    # (its maximum): the default (0.02 s, 0.9..0.95) lets a hanging hair stretch ~80 %
    flex = "".join(
        f"""
    <flexcomp name="h{i}" type="direct" dim="1" radius="{p["radius"]!r}"
              mass="{p["flexcomp_mass"]!r}" element="{edges}"
              point="{_points(-p["ghost_length"], seg, hair.segments, root[1])}">
      <edge equality="true" solref="{2 * dt!r} 1" solimp="0.9999 0.9999 0.001 0.5 2"/>
      <elasticity young="{p["young"]!r}" poisson="{p["poisson"]}"/>
      <pin id="0 1"/>
      <contact contype="0" conaffinity="0"/>
    </flexcomp>"""
        for i, root in enumerate(_roots(strands))
    )
    return f"""<mujoco>
  <option timestep="{dt!r}" integrator="discrete" solver="Newton" gravity="0 0 {-p["gravity"]!r}"/>
  <worldbody>{flex}
  </worldbody>
</mujoco>"""


class RunMujoco:
    """MuJoCo 4 1D flexcomp rods (discrete elastic rods, edge equality constraints),
    the ``discrete`` (implicit) integrator with the Newton solver. ``one_model``: all
    strands in one model (what a scene with contacts needs); otherwise one model of one rod
    stepped once per strand. ``islands``: MuJoCo's island discovery, on in its defaults but
    off here unless asked for: it makes a step of 100 independent rods in one model ~4.6x
    dearer (one rod: ~7 %); off, one model costs what 100 one-rod models do."""

    def __init__(
        self, hair: Hair, dt: float, strands: int, *, one_model: bool = True, islands: bool = False
    ) -> None:
        import mujoco

        self.mj = mujoco
        self.m = mujoco.MjModel.from_xml_string(_mujoco_xml(hair, dt, strands if one_model else 1))
        if not islands:
            self.m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND
        self.datas = [mujoco.MjData(self.m) for _ in range(1 if one_model else strands)]
        self._set_masses(mujoco_params(hair))
        self.dt, self.strands, self.n = dt, strands, hair.segments + 1

    def _set_masses(self, p: dict[str, float]) -> None:
        m = self.m
        for f in range(m.nflex):
            bodies = m.flex_vertbodyid[m.flex_vertadr[f] : m.flex_vertadr[f] + m.flex_vertnum[f]]
            for k, b in enumerate(bodies[2:], start=2):  # 0, 1 are pinned to the world
                tip = k == len(bodies) - 1
                m.body_mass[b] = p["tip_mass"] if tip else p["vertex_mass"]
                for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                    m.dof_damping[m.jnt_dofadr[j]] = (
                        p["tip_damping"] if tip else p["vertex_damping"]
                    )
        for d in self.datas:
            self.mj.mj_setConst(m, d)
            self.mj.mj_forward(m, d)

    @property
    def time(self) -> float:
        return float(self.datas[0].time)

    def step(self, steps: int) -> None:
        for d in self.datas:
            self.mj.mj_step(self.m, d, steps)

    def positions(self) -> np.ndarray:
        x = np.concatenate([np.asarray(d.flexvert_xpos, dtype=np.float64) for d in self.datas])
        return x.reshape(self.strands, self.n + 1, 3)[:, 1:]  # drop the ghost vertex


# -- measures -------------------------------------------------------------------------------
def advance(run: Runner, t_end: float, wall_budget: float) -> tuple[float, float]:
    """Step to t_end or until wall_budget [s] is spent; (wall [s], simulated [s])."""
    chunk, t_start, w0 = 1, run.time, time.perf_counter()
    while run.time < t_end - 0.5 * run.dt:
        c0 = time.perf_counter()
        run.step(min(chunk, max(1, round((t_end - run.time) / run.dt))))
        if time.perf_counter() - w0 > wall_budget:
            break
        if time.perf_counter() - c0 < 0.1:  # grow the chunk while a chunk is short
            chunk *= 2
    return time.perf_counter() - w0, run.time - t_start


def max_stretch(x: np.ndarray, seg: float) -> float:
    """Largest |l / l0 - 1| over all segments of (strands, vertices, 3) positions."""
    return float(np.max(np.abs(np.linalg.norm(np.diff(x, axis=1), axis=2) / seg - 1.0)))


def healthy(run: Runner, hair: Hair) -> bool:
    """Finite, within reach of the root, and not stretched past 50 %."""
    x = run.positions()
    if not np.all(np.isfinite(x)) or (isinstance(run, RunHairsim) and run.blew_up()):
        return False
    reach = np.linalg.norm(x - x[:, :1], axis=2).max()
    return bool(reach < 1.5 * hair.length and max_stretch(x, hair.length / hair.segments) < 0.5)


def make(code: str, hair: Hair, dt: float, strands: int) -> Any:
    """code: 'hairsim-<integrator>' (or 'hairsim-bdf2': implicit with order 2; with
    '@<segments>': that many segments instead; with '/f32': float32), 'pyelastica' or
    'mujoco'."""
    if code.startswith("hairsim-"):
        name, _, dtype = code.removeprefix("hairsim-").partition("/")
        integrator, _, segments = name.partition("@")
        hair = replace(hair, segments=int(segments)) if segments else hair
        return RunHairsim(hair, integrator, dt, strands, {"": "float64", "f32": "float32"}[dtype])
    if code == "pyelastica":
        return RunElastica(hair, dt, strands)
    return RunMujoco(hair, dt, strands)


def _survives(code: str, hair: Hair, dt: float) -> bool:
    """One strand released from horizontal stays healthy over min(0.2 s, 20,000 steps)."""
    run = make(code, hair, dt, 1)
    t_end = min(RELEASED_S, 20_000 * dt)
    chunk = max(1, round(t_end / dt / 20))
    while run.time < t_end - 0.5 * dt:
        run.step(chunk)
        if not healthy(run, hair):
            return False
    return True


def stable_step(code: str, hair: Hair, *, bisections: int = 4) -> dict[str, Any]:
    """Largest healthy dt, at most DT_CAP: the cap, else down by factors of 4 from it to a
    healthy dt, then ``bisections`` geometric bisections. At most 1 + 12 + bisections runs."""
    if _survives(code, hair, DT_CAP):
        return {"stable_dt": DT_CAP, "unstable_dt": None, "at_cap": True}
    hi, lo = DT_CAP, None
    for _ in range(12):
        if _survives(code, hair, hi / 4):
            lo = hi / 4
            break
        hi /= 4
    if lo is None:
        return {"stable_dt": None, "unstable_dt": hi, "at_cap": False}
    for _ in range(bisections):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if _survives(code, hair, mid) else (lo, mid)
    return {"stable_dt": lo, "unstable_dt": hi, "at_cap": False}


# -- the study ------------------------------------------------------------------------------
def _log(msg: str, t0: float) -> None:
    print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)


def _released_reference(hair: Hair) -> dict[str, Any]:
    """hairsim explicit at 128 and 64 segments, half the stable step, read at the 33
    material points of the 32-segment strand; the 128-64 gap over 3 (second order in
    space) estimates the reference's own error."""
    from sim.simulation import stable_dt

    out = {}
    for n in (64, 128):
        h = replace(hair, segments=n)
        probe = RunHairsim(h, "explicit", 2e-7, 1)
        dt = 0.5 * stable_dt(probe.sim.model)
        run = RunHairsim(h, "explicit", dt, 1)
        _, simulated = advance(run, RELEASED_S, REFERENCE_BUDGET_S)
        if simulated < RELEASED_S - dt:
            raise RuntimeError(f"reference at {n} segments not done in {REFERENCE_BUDGET_S} s")
        out[n] = (run.positions()[0][:: n // hair.segments], dt)
    gap = float(np.linalg.norm(out[128][0][-1] - out[64][0][-1]) / hair.length)
    return {"positions": out[128][0], "dt": out[128][1], "error_estimate": gap / 3.0}


def _tip_error(case: str, x: np.ndarray, ref: Any, hair: Hair) -> float:
    if case == "cantilever":
        return float(np.linalg.norm(x[-1, [0, 2]] - ref) / hair.length)
    return float(np.linalg.norm(x[-1] - ref[-1]) / hair.length)


def _cost(
    code: str, hair: Hair, dt: float, strands: int, t_case: float, budget: float, **kw: bool
) -> dict:
    """Wall time per simulated second of ``strands`` strands, stepped for COST_S (the
    released hair goes on swinging past its T) or until ``budget`` [s] is spent; it counts
    as extrapolated where the run did not reach the case's own simulated time t_case."""
    run = RunMujoco(hair, dt, strands, **kw) if kw else make(code, hair, dt, strands)
    wall, simulated = advance(run, COST_S, budget)
    return {"wall_per_sim_s": wall / simulated, "simulated_s": simulated,
            "extrapolated": simulated < t_case - 0.5 * dt}  # fmt: skip


def _row(code: str, case: str, hair: Hair, dt: float, ref: Any, budgets: dict) -> dict:
    t_end = SETTLE_S if case == "cantilever" else RELEASED_S
    run = make(code, hair, dt, 1)
    wall, simulated = advance(run, t_end, budgets["error"])
    done = simulated >= t_end - 0.5 * dt
    x = run.positions()
    seg = hair.length / (x.shape[1] - 1)  # a '@<segments>' row has its own
    row = {
        "code": code, "case": case, "dt": dt,
        "tip_error": _tip_error(case, x[0], ref, hair) if done else None,
        "max_stretch": max_stretch(x, seg),
        "strands_1": {"wall_per_sim_s": wall / simulated, "simulated_s": simulated,
                      "extrapolated": not done},
        "strands_100": _cost(code, hair, dt, 100, t_end, budgets["cost"]),
    }  # fmt: skip
    if code.startswith("hairsim"):  # the Numba engine on the machine's 2 cores
        import numba

        numba.set_num_threads(2)
        try:
            row["strands_100_threads_2"] = _cost(code, hair, dt, 100, t_end, budgets["cost"])
        finally:
            numba.set_num_threads(1)
    if code == "mujoco":  # its cheapest way counts; all three are kept
        row["strands_100_no_islands"] = row["strands_100"]  # one model, island discovery off
        for key, kw in (("one_rod", {"one_model": False}), ("default", {"islands": True})):
            row[f"strands_100_{key}"] = _cost(code, hair, dt, 100, t_end, budgets["cost"], **kw)
        row["strands_100"] = min(row["strands_100_no_islands"], row["strands_100_one_rod"],
                                 key=lambda c: c["wall_per_sim_s"])  # fmt: skip
    return row


def _static_pyelastica(
    hair: Hair, cost_row: dict, tip: np.ndarray, settle: float, budget: float
) -> dict:
    """PyElastica's hair-thickness step (~4e-8 s) cannot reach rest in a bounded run, so its
    equilibrium comes from a run with the rods' rotational inertia x1e4 (statics do not
    depend on inertia; the step then rises to the translational limit, ~3e-6 s), and its
    cost is that of the real rods at their own step (``cost_row``, the released case)."""
    run = RunElastica(hair, 2.5e-6, 1, inertia_scale=ELASTICA_INERTIA_SCALE)
    _, simulated = advance(run, settle, budget)
    x = run.positions()
    return {
        "code": "pyelastica", "case": "cantilever", "dt": cost_row["dt"],
        "tip_error": _tip_error("cantilever", x[0], tip, hair) if simulated >= settle - 1e-5
                     else None,
        "max_stretch": max_stretch(x, hair.length / hair.segments),
        "strands_1": cost_row["strands_1"], "strands_100": cost_row["strands_100"],
        "note": f"equilibrium from a run with rotational inertia x{ELASTICA_INERTIA_SCALE:g}, "
                f"dt 2.5e-6 s, {settle:g} s; cost of the real rods at dt {cost_row['dt']:.3g} s",
    }  # fmt: skip


def _configs(quick: bool, stable: dict) -> list[tuple[str, float]]:
    """Steps from DT_CAP down by factors of 2 for the implicit codes (hairsim's two orders
    and MuJoCo), of 4 for pbd; explicit near its stable step."""
    fine = tuple(DT_CAP / 2**k for k in range(3 if quick else 7))
    coarse = fine[::2]
    out = [(f"hairsim-{i}", dt) for i in ("implicit", "bdf2", "bdf2/f32") for dt in fine]
    out += [("hairsim-pbd", dt) for dt in coarse]
    out.append(("hairsim-explicit", 0.9 * stable["hairsim-explicit"]["stable_dt"]))
    out += [("mujoco", dt) for dt in fine if dt <= stable["mujoco"]["stable_dt"]]
    return out


def _logged_row(
    code: str, case: str, hair: Hair, dt: float, ref: Any, budgets: dict, t0: float
) -> dict:
    _log(f"{case}: {code} dt={dt:.3g}", t0)
    row = _row(code, case, hair, dt, ref, budgets)
    err = row["tip_error"]
    _log(f"  tip error {'-' if err is None else f'{err:.2e}'}, wall/sim s: "
         f"1 strand {row['strands_1']['wall_per_sim_s']:.3g}, "
         f"100 strands {row['strands_100']['wall_per_sim_s']:.3g}", t0)  # fmt: skip
    return row


def study(quick: bool) -> dict[str, Any]:
    import numba

    from tests.reference.elastica import cantilever_tip

    numba.set_num_threads(1)  # every code on one thread: the peers step one thread each
    t0 = time.perf_counter()
    hair = HAIR
    budgets = {"error": 120.0 if quick else 600.0, "cost": 2.0 if quick else 4.0}
    _log("warming PyElastica's kernels", t0)
    RunElastica(hair, 1e-8, 1).step(2)
    stable = {}
    codes = ("hairsim-explicit", "hairsim-implicit", "hairsim-bdf2", "hairsim-pbd")
    for code in (*codes, "pyelastica", "mujoco"):
        _log(f"stable step: {code}", t0)
        stable[code] = stable_step(code, hair, bisections=3 if quick else 4)
        _log(f"  {stable[code]}", t0)
    _log("released: reference (hairsim explicit, 128 and 64 segments)", t0)
    ref = _released_reference(hair)
    _log(f"  reference error estimate {ref['error_estimate']:.2e}", t0)
    static = replace(hair, damping=STATIC_DAMPING)
    tip = np.array(cantilever_tip(gamma(static))) * hair.length
    pe_dt = 0.8 * stable["pyelastica"]["stable_dt"]
    # at 64 segments BDF2's error falls below the 32-segment floor (about 3.5e-3 of L)
    deeper = [("hairsim-bdf2@64", DT_CAP / 2**k) for k in (2, 4)]
    released = _configs(quick, stable) + deeper + [("pyelastica", pe_dt)]
    rows = [_logged_row(code, "released", hair, dt, ref["positions"], budgets, t0)
            for code, dt in released]  # fmt: skip
    # hairsim's 32-segment rows stop at 1.49e-3 on the cantilever: a 64-segment row shows
    # what equal or lower error costs it when a peer lands below that
    finer = [("hairsim-implicit@64", DT_CAP), ("hairsim-bdf2@64", DT_CAP)]
    rows += [_logged_row(code, "cantilever", static, dt, tip, budgets, t0)
             for code, dt in _configs(quick, stable) + finer]  # fmt: skip
    _log("cantilever: pyelastica (inertia-scaled equilibrium)", t0)
    rows.append(
        _static_pyelastica(
            static, rows[len(released) - 1], tip, 4.0 if quick else SETTLE_S, budgets["error"]
        )
    )
    return {
        "hair": hair.__dict__, "gamma": gamma(hair), "static_damping": STATIC_DAMPING,
        "settle_s": SETTLE_S, "released_s": RELEASED_S, "stable": stable,
        "reference": {"released": {"code": "hairsim-explicit", "segments": 128,
                                   "dt": ref["dt"], "error_estimate": ref["error_estimate"]},
                      "cantilever": "elastica (tests/reference/elastica.py)"},
        "rows": rows, "ratios": ratios(rows), "wall_s": time.perf_counter() - t0,
        "date": time.strftime("%Y-%m-%d", time.gmtime()), "threads": 1,
        "versions": _versions(),
    }  # fmt: skip


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    return {name: version(name) for name in ("pyelastica", "mujoco", "numba", "numpy")}


def ratios(rows: list[dict]) -> list[dict]:
    """Per peer row: the cheapest hairsim row (100 strands) at equal or lower tip error in
    the same case, and peer cost / hairsim cost (MuJoCo at its cheapest: one model with
    island discovery off, or one model of one rod per strand; ``speedup_default`` against
    its 100 rods in one model with MuJoCo's default settings, as the issue's study ran it)."""
    out = []
    for peer in rows:
        if peer["code"].startswith("hairsim") or peer["tip_error"] is None:
            continue
        ours = [r for r in rows if r["code"].startswith("hairsim") and r["case"] == peer["case"]
                and r["tip_error"] is not None and r["tip_error"] <= peer["tip_error"]]  # fmt: skip
        best = min(ours, key=lambda r: r["strands_100"]["wall_per_sim_s"], default=None)
        cost = peer["strands_100"]["wall_per_sim_s"]
        out.append({
            "case": peer["case"], "peer": peer["code"], "peer_dt": peer["dt"],
            "peer_error": peer["tip_error"], "peer_cost": cost,
            "hairsim": None if best is None else best["code"],
            "hairsim_dt": None if best is None else best["dt"],
            "hairsim_error": None if best is None else best["tip_error"],
            "hairsim_cost": None if best is None else best["strands_100"]["wall_per_sim_s"],
            "speedup": None if best is None else cost / best["strands_100"]["wall_per_sim_s"],
        })  # fmt: skip
        default = peer.get("strands_100_default")
        if default is not None:
            out[-1]["peer_cost_default"] = default["wall_per_sim_s"]
            out[-1]["speedup_default"] = (
                None
                if best is None
                else default["wall_per_sim_s"] / best["strands_100"]["wall_per_sim_s"]
            )
        two = None if best is None else best.get("strands_100_threads_2")
        if two is not None:  # the same hairsim row on 2 threads; the peer on its one
            out[-1]["hairsim_cost_threads_2"] = two["wall_per_sim_s"]
            out[-1]["speedup_threads_2"] = cost / two["wall_per_sim_s"]
            if default is not None:
                out[-1]["speedup_default_threads_2"] = (
                    default["wall_per_sim_s"] / two["wall_per_sim_s"]
                )
    return out


RATIO_KEYS = ("speedup", "speedup_default", "speedup_threads_2", "speedup_default_threads_2")


def summarize(runs: list[dict]) -> list[dict]:
    """The ratios of several runs' results (each computed within its run), per case, peer
    and peer step: median, least and most of each of RATIO_KEYS over the runs that have
    it, and the hairsim rows matched."""
    groups: dict[tuple, list[dict]] = {}
    for results in runs:
        for q in results["ratios"]:
            groups.setdefault((q["case"], q["peer"], q["peer_dt"]), []).append(q)
    out = []
    for (case, peer, dt), qs in groups.items():
        row: dict[str, Any] = {"case": case, "peer": peer, "peer_dt": dt, "runs": len(qs),
                               "hairsim": sorted({f"{q['hairsim']} {_dt(q['hairsim_dt'])}"
                                                  for q in qs if q["hairsim"]})}  # fmt: skip
        for key in RATIO_KEYS:
            vals = sorted(q[key] for q in qs if q.get(key) is not None)
            if vals:
                row[key] = {"median": float(np.median(vals)), "min": vals[0], "max": vals[-1]}
        out.append(row)
    return out


def _summary_table(summary: list[dict]) -> str:
    """summarize's rows as a Markdown table (ratios as median (least-most))."""

    def cell(r: dict, key: str) -> str:
        v = r.get(key)
        return "–" if v is None else f"{v['median']:.3g}× ({v['min']:.3g}–{v['max']:.3g})"

    lines = ["| case | peer | peer dt [s] | runs | one thread each | MuJoCo's defaults | "
             "hairsim on 2 threads | MuJoCo's defaults | hairsim rows matched |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in summary:
        lines.append(f"| {r['case']} | {r['peer']} | {_dt(r['peer_dt'])} | {r['runs']} | "
                     + " | ".join(cell(r, k) for k in RATIO_KEYS)
                     + f" | {', '.join(r['hairsim'])} |")  # fmt: skip
    return "\n".join(lines)


def _dt(dt: float) -> str:
    """A step as 1/N where it is one, else to 3 digits."""
    n = round(1.0 / dt)
    return f"1/{n}" if abs(n * dt - 1.0) < 1e-9 else f"{dt:.3g}"


def _ratio_text(q: dict) -> str:
    """A ratio of ``ratios`` in words: against MuJoCo at its cheapest (in bold), then its
    defaults, then the same with hairsim on 2 threads."""
    if q["speedup"] is None:
        return "no hairsim row that accurate"
    text = f"**{q['speedup']:.3g}×** ({q['hairsim'].removeprefix('hairsim-')} at "
    text += f"{_dt(q['hairsim_dt'])})"
    if q.get("speedup_default") is not None:
        text += f"; its defaults {q['speedup_default']:.3g}×"
    if q.get("speedup_threads_2") is not None:
        text += f"; hairsim on 2 threads {q['speedup_threads_2']:.3g}×"
        if q.get("speedup_default_threads_2") is not None:
            text += f" (its defaults {q['speedup_default_threads_2']:.3g}×)"
    return text


def _rows_table(results: dict, case: str) -> str:
    """One run's rows of ``case`` as a Markdown table, with each peer's ratio."""
    ratio = {(q["peer"], q["peer_dt"]): q for q in results["ratios"] if q["case"] == case}

    def cost(c: dict | None) -> str:
        if c is None:
            return ""
        return f"{c['wall_per_sim_s']:.3g}" + (" (extrap.)" if c.get("extrapolated") else "")

    lines = ["| code | dt [s] | tip error / L | stretch | wall / sim s, 1 strand | "
             "wall / sim s, 100 strands | the same on 2 threads | "
             "peer / hairsim at ≤ error (100 strands) |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in results["rows"]:
        if r["case"] != case:
            continue
        err = "–" if r["tip_error"] is None else f"{r['tip_error']:.2e}"
        hundred = cost(r["strands_100"])
        if "strands_100_default" in r:
            hundred = (f"{hundred}: one-rod models {cost(r['strands_100_one_rod'])}, one model "
                       f"{cost(r['strands_100_no_islands'])}; its defaults "
                       f"{cost(r['strands_100_default'])}")  # fmt: skip
        q = ratio.get((r["code"], r["dt"]))
        cell = "" if q is None else _ratio_text(q)
        lines.append(f"| {r['code']} | {_dt(r['dt'])} | {err} | {r['max_stretch']:.1e} | "
                     f"{cost(r['strands_1'])} | {hundred} | {cost(r.get('strands_100_threads_2'))}"
                     f" | {cell} |")  # fmt: skip
    return "\n".join(lines)


def summary_main(paths: list[str]) -> int:
    """Print the first run's rows (per case) and summarize's table over the peers.json
    files at ``paths``, as Markdown."""
    runs = []
    for path in paths:
        try:
            runs.append(json.loads(Path(path).read_text()))
        except (OSError, ValueError) as exc:
            print(f"hairsim bench peers --summarize: cannot read {path}: {exc}", file=sys.stderr)
            return 2
        if "ratios" not in runs[-1] or "rows" not in runs[-1]:
            print(f"hairsim bench peers --summarize: {path} has no 'rows' and 'ratios': not "
                  "a peers.json", file=sys.stderr)  # fmt: skip
            return 2
    for case in dict.fromkeys(r["case"] for r in runs[0]["rows"]):
        print(f"{case}, {paths[0]}:\n\n{_rows_table(runs[0], case)}\n")
    print(f"ratios over {len(runs)} run(s):\n\n{_summary_table(summarize(runs))}")
    return 0


STYLE = {
    "hairsim-implicit": ("tab:blue", "o"), "hairsim-bdf2": ("tab:orange", "o"),
    "hairsim-pbd": ("tab:green", "o"), "hairsim-bdf2@64": ("gold", "^"),
    "hairsim-bdf2/f32": ("tab:olive", "v"),
    "hairsim-explicit": ("tab:red", "o"), "mujoco": ("tab:purple", "s"),
    "pyelastica": ("tab:brown", "D"), "hairsim-implicit@64": ("tab:cyan", "^"),
}  # fmt: skip


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    titles = {"released": f"released hair, T = {RELEASED_S:g} s (vs 128-segment reference)",
              "cantilever": f"cantilever at rest, Gamma = {results['gamma']:.0f} (vs elastica)"}  # fmt: skip
    for ax, case in zip(axes, ("released", "cantilever"), strict=True):
        for code, (color, marker) in STYLE.items():
            rows = sorted((r for r in results["rows"] if r["code"] == code and r["case"] == case
                           and r["tip_error"] is not None), key=lambda r: r["dt"])  # fmt: skip
            if not rows:
                continue
            ax.loglog([r["strands_100"]["wall_per_sim_s"] for r in rows],
                      [max(r["tip_error"], 1e-9) for r in rows], marker=marker, color=color,
                      label=code, linestyle="-" if len(rows) > 1 else "none")  # fmt: skip
            for r in rows:
                ax.annotate(f"{r['dt']:.2g}", (r["strands_100"]["wall_per_sim_s"],
                            max(r["tip_error"], 1e-9)), fontsize=6, xytext=(3, 3),
                            textcoords="offset points")  # fmt: skip
            default = [r for r in rows if "strands_100_default" in r]
            if default:  # MuJoCo's 100 rods in one model with its defaults (island discovery)
                ax.loglog([r["strands_100_default"]["wall_per_sim_s"] for r in default],
                          [max(r["tip_error"], 1e-9) for r in default], marker=marker,
                          color=color, linestyle="--", fillstyle="none",
                          label=f"{code}, one model, its defaults")  # fmt: skip
        ax.set_xlabel("wall time per simulated second, 100 strands [s]")
        ax.set_ylabel("tip error / L")
        ax.set_title(titles[case], fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("hairsim and its peers, one real hair (labels: dt [s])", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _print(results: dict) -> None:
    print(f"\n{'case':>10} {'code':>17} {'dt [s]':>9} {'tip err/L':>10} {'stretch':>8} "
          f"{'wall/sim 1':>10} {'wall/sim 100':>12}")  # fmt: skip
    for r in results["rows"]:
        err = "-" if r["tip_error"] is None else f"{r['tip_error']:.2e}"
        print(f"{r['case']:>10} {r['code']:>17} {r['dt']:>9.3g} {err:>10} "
              f"{r['max_stretch']:>8.1e} {r['strands_1']['wall_per_sim_s']:>10.3g} "
              f"{r['strands_100']['wall_per_sim_s']:>12.3g}")  # fmt: skip
    print("\nstable step [s]:", {k: v["stable_dt"] for k, v in results["stable"].items()})
    print("\npeer / hairsim wall time at equal or lower tip error (100 strands):")
    for q in results["ratios"]:
        who = _ratio_text(q).replace("**", "")
        print(f"  {q['case']:>10} {q['peer']:>10} dt {_dt(q['peer_dt'])}: {who}")


def main(*, quick: bool = False, out_dir: str = "docs/img", as_json: bool = False) -> int:
    missing = missing_extras()
    if missing:
        print(f"hairsim bench peers needs the optional packages {', '.join(missing)}, "
              f"which are not installed; install them with: {INSTALL}", file=sys.stderr)  # fmt: skip
        return 2
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # tests.reference
    results = study(quick)
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    (d / "peers.json").write_text(json.dumps(results, indent=1))
    plot(results, d / "peers.png")
    if as_json:
        print(json.dumps(results))
    else:
        _print(results)
        print(f"\nwrote {d / 'peers.json'} and {d / 'peers.png'}")
    return 0
