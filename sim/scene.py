"""Scene files: TOML -> validated SceneSpec in SI units.

Every error names the key (dotted path) and the bad value. Scenes may carry extra keys
and tables for other tools; an unknown key or table that looks like a misspelling of a
known one (``lenght``, ``[simulaton]``) is refused, any other is ignored with a warning
and listed in ``SceneSpec.unknown_keys`` (``hairsim check`` fails on them).
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "ANGLE_SLACK",
    "EDIT_DENSITY_RANGE",
    "EDIT_DT_RANGE",
    "EDIT_HAIR_RANGES",
    "EDIT_MAX_GRAVITY",
    "EDIT_MAX_POSITION",
    "EDIT_MAX_QUATERNION",
    "EDIT_MAX_WIND",
    "EDIT_MIN_QUATERNION_NORM",
    "EDIT_SEGMENTS_RANGE",
    "EDIT_STEP_RANGE",
    "EDIT_SUBSTEPS_RANGE",
    "HAIR_PRESETS",
    "INTEGRATORS",
    "MAX_DT",
    "MAX_SEGMENTS",
    "MAX_SUBSTEPS",
    "MIN_DT",
    "SCENES_DIR",
    "TURBULENCE_RANGE",
    "BaseSpec",
    "HairSpec",
    "Integrator",
    "InteractionSpec",
    "MotionSpec",
    "SceneError",
    "SceneSpec",
    "SimulationSpec",
    "WindSpec",
    "load_scene",
    "parse_scene",
    "resolve_scene_path",
]

Integrator = Literal["explicit", "implicit", "pbd"]
INTEGRATORS: tuple[Integrator, ...] = ("explicit", "implicit", "pbd")
# each integrator's default iterations: pbd's Newton iterations (docs/ACCURACY.md, "pbd's
# direct solve": 2 meet its targets), implicit's projections (explicit has none)
ITERATIONS: dict[Integrator, int] = {"explicit": 4, "implicit": 4, "pbd": 2}
SCENES_DIR = Path(__file__).resolve().parent.parent / "assets" / "scenes"
MIN_DT = 1e-7  # [s] smallest solver step, of a scene and of a "dt" edit
MAX_DT = 1.0  # [s] largest solver step of a scene
MAX_SUBSTEPS = 100_000  # solver steps per frame at most
MAX_SEGMENTS = 4096  # segments per strand of a scene at most
MAX_FOLLOWERS = 256  # hair.followers at most (the vertex budget, sim/followers.py, binds first)
# [base] sdf_max_cells: the most nodes a signed-distance grid may have (8 bytes each; the
# build's time grows with them: docs/BENCHMARKS.md, "Collision"), default and range
SDF_MAX_CELLS = 8_000_000
SDF_MAX_CELLS_RANGE = (64, 1_000_000_000)
TURBULENCE_RANGE = (0.0, 1.0)  # [0..1] gust strength, of a scene and of a "wind" edit

# The ranges of a live edit (sim.control.Edit, the control commands of DESIGN §4), their
# one home. They are tighter than a scene's: an edit arrives while the service runs, and
# must neither stall it (a frame of 100 000 substeps, a 4096-segment rebuild) nor throw
# the hair out of reach in one frame; a scene may ask for more, knowingly.
EDIT_DT_RANGE = (MIN_DT, 0.1)  # [s] "dt"
EDIT_SUBSTEPS_RANGE = (1, 1000)  # "substeps"
EDIT_STEP_RANGE = (1, 1000)  # frames of one "step" while paused
EDIT_MAX_WIND = 100.0  # [m/s] |each component| of "wind.velocity"
EDIT_MAX_GRAVITY = 1000.0  # [m/s^2] |each component| of "gravity"
EDIT_MAX_POSITION = 1000.0  # [m] |each component| of "base.position"
EDIT_MAX_QUATERNION = 1e6  # |each component| of "base.orientation" (normalised when applied)
EDIT_MIN_QUATERNION_NORM = 1e-9  # a shorter "base.orientation" has no direction
# "hair" properties, (low, high) inclusive, SI (units as HairSpec's)
EDIT_HAIR_RANGES: dict[str, tuple[float, float]] = {
    "bend_stiffness": (0.0, 1e-2),
    "stretch_stiffness": (1e-6, 1e6),
    "damping": (0.0, 1e4),
    "drag": (0.0, 1e2),
    "mass_per_length": (1e-9, 1e2),
    "length": (1e-3, 10.0),
}
EDIT_SEGMENTS_RANGE = (1, 256)  # "hair.segments"
EDIT_DENSITY_RANGE = (0.01, 10.0)  # "hair.density": strands relative to the scene's count

# [rad] an angle range that overshoots its bound by less than this is read as reaching it:
# theta = [0, 6.2832] (2 pi rounded up by 7e-6) means all the way round
ANGLE_SLACK = 1e-4
_PLAIN_KEY = re.compile(r"^[A-Za-z0-9_-]+$")

# Physical presets [SI]. "human": one real human hair (Robbins, Chemical and Physical
# Behavior of Human Hair: E ~ 4 GPa, r ~ 35 um -> EI ~ 4e-9 N m^2, EA ~ 13 N, ~5e-6 kg/m).
# "wisp": a clump of ~100 hairs drawn as one strand; bending of a loose clump adds (~100x),
# stretch is kept soft enough for large steps; heavier per length.
HAIR_PRESETS: dict[str, dict[str, float]] = {
    "human": {
        "mass_per_length": 5e-6,
        "bend_stiffness": 4e-9,
        "stretch_stiffness": 13.0,
        "damping": 0.0,
        "drag": 1e-4,
    },
    "wisp": {
        "mass_per_length": 5e-4,
        "bend_stiffness": 4e-7,
        "stretch_stiffness": 50.0,
        "damping": 0.5,
        "drag": 2e-3,
    },
}


class SceneError(ValueError):
    """A scene file or table that cannot be used; the message names the key."""


@dataclass(frozen=True)
class SimulationSpec:
    integrator: Integrator = "implicit"
    dt: float = 1.0 / 60.0  # [s] solver step
    substeps: int = 1  # solver steps per frame; frame time = dt * substeps
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)  # [m/s^2]
    dtype: Literal["float32", "float64"] = "float32"
    partitions: int = 8
    # iterations per step: pbd's Newton iterations, implicit's stretch projections
    # (a scene that gives none gets its integrator's: ITERATIONS)
    iterations: int = 4
    order: int = 1  # implicit's order in time: 1 backward Euler, 2 BDF2
    length_tolerance: float = 0.01  # post-step |l/l0 - 1| bound; 0 disables the projection
    collision_iterations: int = 3  # push-outs per vertex at most (each then a length step)

    @property
    def frame_dt(self) -> float:
        return self.dt * self.substeps


@dataclass(frozen=True)
class WindSpec:
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m/s]
    turbulence: float = 0.0  # [0..1] gust strength relative to max(|velocity|, 1 m/s)
    gust_length: float = 0.5  # [m] spatial scale of the gust field
    gust_period: float = 2.0  # [s] temporal scale of the gust field
    seed: int = 0


@dataclass(frozen=True)
class HairSpec:
    length: float = 0.3  # [m]
    segments: int = 32
    mass_per_length: float = 5e-6  # [kg/m]
    bend_stiffness: float = 4e-9  # EI [N m^2]
    stretch_stiffness: float = 13.0  # EA [N]
    damping: float = 0.0  # [1/s], force = -damping * m * v
    drag: float = 1e-4  # [N s/m per m of hair], force = -drag * l * (v - v_air)
    root: Literal["clamped", "spring"] = "clamped"
    curvature: float = 0.0  # [1/m] rest curvature (0: straight)
    torsion: float = 0.0  # [1/m] rest torsion (with curvature: a helix, i.e. curly hair)
    color: tuple[float, float, float] = (0.35, 0.22, 0.12)  # linear RGB 0..1
    file: Path | None = None  # strands from a .tfx or .hair groom (rest shape = file shape)
    # a groom's rest: "sag_free" (its shape in equilibrium under gravity, sim.sagfree) or
    # "as_authored" (the file's shape has zero elastic energy, so it sags); no groom: None
    rest: Literal["sag_free", "as_authored"] | None = None
    poles: dict[str, dict[str, Any]] = field(default_factory=dict)  # property -> pole values
    # drawn follower strands per simulated guide (sim/followers.py; 0: none), how far their
    # tips draw toward the guide [0, 1] and their largest sideways tip noise [m]
    followers: int = 0
    follower_clump: float = 0.0
    follower_noise: float = 0.0


@dataclass(frozen=True)
class MotionSpec:
    """A scripted rigid motion of the base (position and orientation against time)."""

    kind: Literal["none", "nod", "shake", "spin", "path"] = "none"
    amplitude: float = 0.5  # [rad] for nod/shake; [m] unused for spin
    frequency: float = 1.0  # [Hz] (spin: turns per second)
    points: tuple[tuple[float, float, float], ...] = ()  # path: [m] waypoints, looped
    speed: float = 1.0  # path: [m/s]


@dataclass(frozen=True)
class BaseSpec:
    kind: Literal["explicit", "ellipsoid", "mesh"] = "explicit"
    # explicit
    roots: tuple[tuple[float, float, float], ...] = ()
    directions: tuple[tuple[float, float, float], ...] = ()
    # ellipsoid
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    semi_axes: tuple[float, float, float] = (0.09, 0.11, 0.12)
    phi: tuple[float, float] = (0.0, 0.6 * math.pi)
    theta: tuple[float, float] = (0.0, 2.0 * math.pi)
    density_expr: str | None = None
    # mesh
    path: Path | None = None
    hair_materials: tuple[str, ...] | None = None
    materials: dict[str, dict[str, Any]] = field(default_factory=dict)
    density: float | None = None  # [1/m^2]
    collision_path: Path | None = None
    # explicit with a groom, mesh: the file units -> m and the up axis of the mesh and the
    # groom together (a Y-up file is turned Z-up: (x, y, z) -> (x, -z, y))
    scale: float = 1.0
    up: Literal["y", "z"] = "z"
    sdf_max_cells: int = SDF_MAX_CELLS  # nodes a collision = "sdf" grid may have at most
    # shared
    strand_count: int | None = None
    collision: Literal["none", "ellipsoid", "bsp", "sdf"] = "none"
    margin: float = 0.003  # [m]
    seed: int = 0
    motion: MotionSpec = field(default_factory=MotionSpec)


@dataclass(frozen=True)
class InteractionSpec:
    """[interaction]: hair-hair volume and friction on a grid (sim/interaction.py); an
    empty table takes these defaults, an absent one turns the stage off."""

    volume: float = 1.0  # [0..1] stiffness of the push out of over-dense cells (0: none)
    density: float | None = None  # [kg/m^3] target; None: the hair's density at its roots
    friction: float = 0.1  # [0..1] share of relative velocity removed per 1/60 s
    cell: float | None = None  # [m] grid spacing; None: the median rest segment length


@dataclass(frozen=True)
class SceneSpec:
    name: str
    simulation: SimulationSpec
    wind: WindSpec
    hair: HairSpec
    base: BaseSpec
    interaction: InteractionSpec | None = None  # None: no hair-hair stage
    source: Path | None = None  # the scene file
    text: str = ""  # the scene file's text, as given
    warnings: tuple[str, ...] = ()
    unknown_keys: tuple[str, ...] = ()  # dotted names of ignored keys and tables (also warned)

    def with_simulation(self, **changes: Any) -> SceneSpec:
        return replace(self, simulation=replace(self.simulation, **changes))

    def with_hair(self, **changes: Any) -> SceneSpec:
        return replace(self, hair=replace(self.hair, **changes))

    def with_wind(self, **changes: Any) -> SceneSpec:
        return replace(self, wind=replace(self.wind, **changes))


def _key_name(name: str) -> str:
    """A key as it goes into a message: as it is if it is a plain name, else quoted (a
    quoted TOML key may hold a newline, which would split the one-line error)."""
    return name if _PLAIN_KEY.match(name) else repr(name)


class _Table:
    """A TOML table being read: every read is checked, leftovers are reported."""

    def __init__(self, data: Any, path: str, warnings: list[str], unknown: list[str]) -> None:
        if not isinstance(data, dict):
            raise SceneError(f"{path}: expected a table, got {type(data).__name__} {data!r}")
        self.data = data
        self.path = path
        self.used: set[str] = set()
        self.warnings = warnings
        self.unknown = unknown  # dotted names of the keys and tables ignored, shared

    def key(self, name: str) -> str:
        name = _key_name(name)
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = None) -> Any:
        self.used.add(name)
        return self.data.get(name, default)

    def number(
        self,
        name: str,
        default: float | None,
        *,
        low: float | None = None,
        high: float | None = None,
        low_open: bool = False,
    ) -> float:
        value = self.raw(name, default)
        if value is None:
            raise SceneError(f"{self.key(name)}: missing (a number is required)")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SceneError(f"{self.key(name)}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise SceneError(f"{self.key(name)}: must be finite, got {value!r}")
        if low is not None and (value < low or (low_open and value == low)):
            bound = ">" if low_open else ">="
            raise SceneError(f"{self.key(name)}: must be {bound} {low:g}, got {value:g}")
        if high is not None and value > high:
            raise SceneError(f"{self.key(name)}: must be <= {high:g}, got {value:g}")
        return value

    def integer(self, name: str, default: int | None, *, low: int, high: int) -> int:
        value = self.raw(name, default)
        if value is None:
            raise SceneError(f"{self.key(name)}: missing (an integer is required)")
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(f"{self.key(name)}: expected an integer, got {value!r}")
        if not low <= value <= high:
            raise SceneError(f"{self.key(name)}: must be in [{low}, {high}], got {value}")
        return value

    def choice(self, name: str, default: str, choices: tuple[str, ...]) -> str:
        value = self.raw(name, default)
        if value not in choices:
            raise SceneError(
                f"{self.key(name)}: unknown value {value!r}; expected one of "
                + ", ".join(repr(c) for c in choices)
            )
        return value

    def string(self, name: str, default: str | None) -> str | None:
        value = self.raw(name, default)
        if value is not None and not isinstance(value, str):
            raise SceneError(f"{self.key(name)}: expected a string, got {value!r}")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise SceneError(f"{self.key(name)}: expected true or false, got {value!r}")
        return value

    def vector(self, name: str, default: Any, size: int = 3) -> tuple[float, ...]:
        value = self.raw(name, default)
        return _vector(value, self.key(name), size)

    def vectors(self, name: str, size: int = 3) -> tuple[tuple[float, ...], ...]:
        value = self.raw(name, [])
        if not isinstance(value, list):
            raise SceneError(f"{self.key(name)}: expected a list of [x, y, z], got {value!r}")
        return tuple(_vector(v, f"{self.key(name)}[{i}]", size) for i, v in enumerate(value))

    def table(self, name: str) -> _Table:
        return _Table(self.raw(name, {}), self.key(name), self.warnings, self.unknown)

    def finish(self, known_tables: tuple[str, ...] = ()) -> None:
        """Refuse a near-miss of a known name (a typo), warn about any other leftover."""
        known = sorted(self.used | set(known_tables))
        for extra in sorted(set(self.data) - self.used - set(known_tables)):
            what = "table" if isinstance(self.data[extra], dict) else "key"
            close = difflib.get_close_matches(extra, known, n=1, cutoff=0.75)
            if close:
                raise SceneError(
                    f"{self.key(extra)}: unknown {what}; did you mean {self.key(close[0])!r}?"
                )
            self.warnings.append(f"{self.key(extra)}: unknown {what}, ignored")
            self.unknown.append(self.key(extra))


def _vector(value: Any, key: str, size: int) -> tuple[float, ...]:
    if (
        not isinstance(value, list | tuple)
        or len(value) != size
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        raise SceneError(f"{key}: expected a list of {size} numbers, got {value!r}")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise SceneError(f"{key}: must be finite, got {value!r}")
    return out


def _path(value: str | None, key: str, base_dir: Path | None) -> Path | None:
    if value is None:
        return None
    p = Path(value)
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    if not p.exists():
        raise SceneError(f"{key}: file not found: {p}")
    if not p.is_file():
        raise SceneError(f"{key}: not a file: {p}")
    return p


def _angle_range(
    t: _Table, name: str, default: tuple[float, float], *, low: float, high: float, span: float
) -> tuple[float, float]:
    """An angle range [lo, hi] [rad] within [low, high] spanning at most ``span``; an
    overshoot below ANGLE_SLACK (a bound written with a few digits) is clamped to the bound."""
    given = t.vector(name, list(default), 2)
    lo, hi = given
    if low - ANGLE_SLACK < lo < low:
        lo = low
    if high < hi < high + ANGLE_SLACK:
        hi = high
    if not lo < hi:  # after the clamp: [-5e-5, -1e-5] becomes empty
        raise SceneError(f"{t.key(name)}: expected [low, high] with low < high, got {list(given)}")
    if not (low <= lo and hi <= high):
        raise SceneError(f"{t.key(name)}: must lie in [{low:g}, {high:g}], got {list(given)}")
    if span < hi - lo < span + ANGLE_SLACK:
        hi = lo + span
    if hi - lo > span:
        raise SceneError(f"{t.key(name)}: spans {hi - lo:.6g} rad, more than {span:.6g}")
    return lo, hi


HAIR_KEYS = (
    "length",
    "segments",
    "mass_per_length",
    "bend_stiffness",
    "stretch_stiffness",
    "damping",
    "drag",
)


def _parse_hair(t: _Table, base_dir: Path | None) -> HairSpec:
    preset_name = t.string("preset", None)
    preset: dict[str, float] = {}
    if preset_name is not None:
        if preset_name not in HAIR_PRESETS:
            raise SceneError(
                f"{t.key('preset')}: unknown preset {preset_name!r}; expected one of "
                + ", ".join(repr(p) for p in HAIR_PRESETS)
            )
        preset = HAIR_PRESETS[preset_name]
    d = HairSpec()
    for old in ("file_scale", "file_up"):
        if t.has(old):
            raise SceneError(
                f"{t.key(old)}: replaced by [base] scale and up (the units and up axis of "
                "the mesh and the groom together)"
            )

    def num(name: str, **kw: Any) -> float:
        return t.number(name, preset.get(name, getattr(d, name)), **kw)

    poles: dict[str, dict[str, Any]] = {}
    pole_table = t.table("poles")
    for prop in list(pole_table.data):
        sub = pole_table.table(prop)
        if prop not in (*HAIR_KEYS, "color", "curvature"):
            raise SceneError(f"{sub.path}: not a hair property that can vary by position")
        values = {}
        for pole in ("top", "bottom", "left", "right", "front", "back"):
            if prop == "color":
                values[pole] = sub.vector(pole, None)
            else:
                values[pole] = sub.number(pole, None, low=0.0)
        sub.finish()
        poles[prop] = values
    pole_table.finish(tuple(poles))

    groom = _path(t.string("file", None), t.key("file"), base_dir)
    return HairSpec(
        length=num("length", low=0.0, low_open=True),
        segments=t.integer("segments", d.segments, low=1, high=MAX_SEGMENTS),
        mass_per_length=num("mass_per_length", low=0.0, low_open=True),
        bend_stiffness=num("bend_stiffness", low=0.0),
        stretch_stiffness=num("stretch_stiffness", low=0.0, low_open=True),
        damping=num("damping", low=0.0),
        drag=num("drag", low=0.0),
        root=t.choice("root", d.root, ("clamped", "spring")),  # type: ignore[arg-type]
        curvature=num("curvature", low=0.0),
        torsion=t.number("torsion", d.torsion),
        color=t.vector("color", list(d.color)),  # type: ignore[arg-type]
        file=groom,
        rest=_rest(t, groom),  # type: ignore[arg-type]
        poles=poles,
        followers=t.integer("followers", d.followers, low=0, high=MAX_FOLLOWERS),
        follower_clump=t.number("follower_clump", d.follower_clump, low=0.0, high=1.0),
        follower_noise=t.number("follower_noise", d.follower_noise, low=0.0),
    )


def _rest(t: _Table, groom: Path | None) -> str | None:
    """hair.rest: a groom's, "sag_free" unless given; refused without one."""
    if groom is None:
        if t.has("rest"):
            raise SceneError(
                f"{t.key('rest')}: is a groom's (hair.file); procedural hair rests as grown"
            )
        return None
    return t.choice("rest", "sag_free", ("sag_free", "as_authored"))


def _parse_motion(t: _Table) -> MotionSpec:
    d = MotionSpec()
    kind = t.choice("kind", d.kind, ("none", "nod", "shake", "spin", "path"))
    spec = MotionSpec(
        kind=kind,  # type: ignore[arg-type]
        amplitude=t.number("amplitude", d.amplitude),
        frequency=t.number("frequency", d.frequency, low=0.0),
        points=t.vectors("points"),  # type: ignore[arg-type]
        speed=t.number("speed", d.speed, low=0.0, low_open=True),
    )
    if kind == "path" and len(spec.points) < 2:
        raise SceneError(f"{t.key('points')}: a path needs at least 2 points")
    t.finish()
    return spec


def _units(t: _Table) -> dict[str, Any]:
    """[base] scale and up: the units and up axis of the mesh and the groom together."""
    return {
        "scale": t.number("scale", 1.0, low=0.0, low_open=True),
        "up": t.choice("up", "z", ("y", "z")),
    }


def _parse_base(t: _Table, base_dir: Path | None, *, groom: bool) -> BaseSpec:
    if not t.has("kind"):
        raise SceneError(f"{t.key('kind')}: missing; expected 'explicit', 'ellipsoid' or 'mesh'")
    kind = t.choice("kind", "explicit", ("explicit", "ellipsoid", "mesh"))
    d = BaseSpec()
    motion = _parse_motion(t.table("motion"))
    common: dict[str, Any] = {
        "kind": kind,
        "margin": t.number("margin", d.margin, low=0.0),
        "seed": t.integer("seed", 0, low=0, high=2**63 - 1),
        "motion": motion,
    }
    if kind == "explicit":
        if not groom:
            for key in ("scale", "up"):
                if t.has(key):
                    raise SceneError(
                        f"{t.key(key)}: an explicit base takes it only with a groom "
                        "(hair.file): its roots are in metres, Z-up"
                    )
        if not t.has("roots") and not groom:
            raise SceneError(f"{t.key('roots')}: missing (explicit base lists root positions)")
        roots = t.vectors("roots")
        if not roots and not groom:
            raise SceneError(f"{t.key('roots')}: needs at least one root")
        directions = t.vectors("directions") if t.has("directions") else ((0.0, 0.0, -1.0),)
        if len(directions) == 1:
            directions = directions * len(roots)
        if roots and len(directions) != len(roots):
            raise SceneError(
                f"{t.key('directions')}: {len(directions)} directions for {len(roots)} roots"
            )
        for i, v in enumerate(directions):
            if math.sqrt(sum(c * c for c in v)) < 1e-12:
                raise SceneError(f"{t.key('directions')}[{i}]: zero direction")
        spec = BaseSpec(
            roots=roots,  # type: ignore[arg-type]
            directions=directions,  # type: ignore[arg-type]
            collision=t.choice("collision", "none", ("none",)),  # type: ignore[arg-type]
            **_units(t),
            **common,
        )
    elif kind == "ellipsoid":
        semi = t.vector("semi_axes", list(d.semi_axes))
        if min(semi) <= 0:
            raise SceneError(f"{t.key('semi_axes')}: must be positive, got {list(semi)}")
        phi = _angle_range(t, "phi", d.phi, low=0.0, high=math.pi, span=math.pi)
        # theta may start anywhere (e.g. [pi - 0.3, 2 pi + 0.3] wraps round the back)
        theta = _angle_range(t, "theta", d.theta, low=-math.inf, high=math.inf, span=2.0 * math.pi)
        spec = BaseSpec(
            center=t.vector("center", list(d.center)),  # type: ignore[arg-type]
            semi_axes=semi,  # type: ignore[arg-type]
            phi=phi,  # type: ignore[arg-type]
            theta=theta,  # type: ignore[arg-type]
            density_expr=t.string("density", None),
            strand_count=t.integer("strand_count", 1000, low=1, high=10_000_000),
            collision=t.choice("collision", "ellipsoid", ("none", "ellipsoid")),  # type: ignore[arg-type]
            **common,
        )
    else:
        path = _path(t.string("path", None), t.key("path"), base_dir)
        if path is None:
            raise SceneError(f"{t.key('path')}: missing (a mesh base needs a mesh file)")
        materials = t.raw("hair_materials", None)
        if materials is not None and (
            not isinstance(materials, list)
            or not materials
            or not all(isinstance(m, str) for m in materials)
        ):
            raise SceneError(
                f"{t.key('hair_materials')}: expected a non-empty list of names, got {materials!r}"
            )
        mat_props: dict[str, dict[str, Any]] = {}
        mat_table = t.table("materials")
        for name in list(mat_table.data):
            sub = mat_table.table(name)
            props: dict[str, Any] = {}
            for key in (*HAIR_KEYS[:1], *HAIR_KEYS[2:], "density"):
                if sub.has(key):
                    props[key] = sub.number(key, None, low=0.0)
            if sub.has("color"):
                props["color"] = sub.vector("color", None)
            sub.finish()
            mat_props[name] = props
        mat_table.finish(tuple(mat_props))
        has_count, has_density = t.has("strand_count"), t.has("density")
        if groom:
            for key in ("strand_count", "density", "hair_materials"):
                if t.has(key):
                    raise SceneError(
                        f"{t.key(key)}: the groom (hair.file) gives the strands and their roots"
                    )
        elif has_count == has_density:
            raise SceneError(
                f"{t.path}: give exactly one of 'strand_count' and 'density' for a mesh base "
                "(or a groom, hair.file, for its strands)"
            )
        spec = BaseSpec(
            path=path,
            hair_materials=tuple(materials) if materials is not None else None,
            materials=mat_props,
            strand_count=t.integer("strand_count", None, low=1, high=10_000_000)
            if has_count
            else None,
            density=t.number("density", None, low=0.0, low_open=True) if has_density else None,
            collision=t.choice("collision", "bsp", ("none", "bsp", "sdf")),  # type: ignore[arg-type]
            collision_path=_path(
                t.string("collision_path", None), t.key("collision_path"), base_dir
            ),
            sdf_max_cells=t.integer(
                "sdf_max_cells",
                SDF_MAX_CELLS,
                low=SDF_MAX_CELLS_RANGE[0],
                high=SDF_MAX_CELLS_RANGE[1],
            ),
            **_units(t),
            **common,
        )
    t.finish(("motion", "materials"))
    return spec


def _parse_interaction(t: _Table) -> InteractionSpec:
    d = InteractionSpec()
    spec = InteractionSpec(
        volume=t.number("volume", d.volume, low=0.0, high=1.0),
        density=t.number("density", None, low=0.0, low_open=True) if t.has("density") else None,
        friction=t.number("friction", d.friction, low=0.0, high=1.0),
        cell=t.number("cell", None, low=0.0, low_open=True) if t.has("cell") else None,
    )
    t.finish()
    return spec


def parse_scene(
    data: dict[str, Any], *, name: str = "scene", source: Path | None = None, text: str = ""
) -> SceneSpec:
    """Validate a parsed TOML document; raises SceneError naming the bad key."""
    warnings: list[str] = []
    unknown: list[str] = []
    root = _Table(data, "", warnings, unknown)
    base_dir = source.parent if source is not None else None

    st = root.table("simulation")
    d = SimulationSpec()
    integrator = st.choice("integrator", d.integrator, INTEGRATORS)
    substeps_given = st.has("substeps")
    substeps = st.integer("substeps", 1, low=1, high=MAX_SUBSTEPS)
    frame_rate = st.number("frame_rate", 60.0, low=0.0, low_open=True)
    if st.has("dt"):
        dt = st.number("dt", None, low=MIN_DT, high=MAX_DT)
        if not substeps_given:
            # a tiny dt or frame rate would make a frame of millions of steps (or 1/0)
            per_frame = 1.0 / (frame_rate * dt) if frame_rate * dt > 0 else math.inf
            if not per_frame < MAX_SUBSTEPS + 0.5:
                raise SceneError(
                    f"simulation.dt: {dt:g} s at {frame_rate:g} frames/s makes more than "
                    f"{MAX_SUBSTEPS} substeps per frame"
                )
            substeps = max(1, round(per_frame))
        elif st.has("frame_rate") and abs(dt * substeps * frame_rate - 1.0) > 1e-6:
            raise SceneError(
                f"simulation.frame_rate: {frame_rate:g} Hz disagrees with dt x substeps = "
                f"{dt * substeps:g} s; give two of dt, substeps, frame_rate"
            )
    else:
        dt = 1.0 / (frame_rate * substeps)
        if not MIN_DT <= dt <= MAX_DT:
            raise SceneError(
                f"simulation.frame_rate: {frame_rate:g} frames/s with {substeps} substeps "
                f"makes dt = {dt:g} s; dt must be in [{MIN_DT:g}, {MAX_DT:g}] s"
            )
    order = st.integer("order", d.order, low=1, high=2)
    if order != 1 and integrator != "implicit":
        raise SceneError(
            f"simulation.order: {order} is for the implicit integrator (BDF2), not {integrator}"
        )
    sim = SimulationSpec(
        integrator=integrator,  # type: ignore[arg-type]
        dt=dt,
        substeps=substeps,
        gravity=st.vector("gravity", list(d.gravity)),  # type: ignore[arg-type]
        dtype=st.choice("dtype", d.dtype, ("float32", "float64")),  # type: ignore[arg-type]
        partitions=st.integer("partitions", d.partitions, low=1, high=4096),
        iterations=st.integer("iterations", ITERATIONS[integrator], low=1, high=1000),
        order=order,
        length_tolerance=st.number("length_tolerance", d.length_tolerance, low=0.0, high=1.0),
        collision_iterations=st.integer(
            "collision_iterations", d.collision_iterations, low=1, high=100
        ),
    )
    st.finish()

    wt = root.table("wind")
    dw = WindSpec()
    wind = WindSpec(
        velocity=wt.vector("velocity", list(dw.velocity)),  # type: ignore[arg-type]
        turbulence=wt.number(
            "turbulence", dw.turbulence, low=TURBULENCE_RANGE[0], high=TURBULENCE_RANGE[1]
        ),
        gust_length=wt.number("gust_length", dw.gust_length, low=0.0, low_open=True),
        gust_period=wt.number("gust_period", dw.gust_period, low=0.0, low_open=True),
        seed=wt.integer("seed", 0, low=0, high=2**63 - 1),
    )
    wt.finish()

    ht = root.table("hair")
    hair = _parse_hair(ht, base_dir)
    ht.finish(("poles",))

    if not root.has("base"):
        raise SceneError("base: missing table (kind = 'explicit' | 'ellipsoid' | 'mesh')")
    base = _parse_base(root.table("base"), base_dir, groom=hair.file is not None)
    if hair.poles and base.kind != "ellipsoid":
        raise SceneError("hair.poles: pole values need an ellipsoid base")

    interaction = _parse_interaction(root.table("interaction")) if root.has("interaction") else None

    # Unknown top-level tables ([interactoin], or another tool's) are warned about like
    # unknown keys; a near-miss of a known one is a typo.
    root.finish(("interaction",))
    return SceneSpec(
        name=name,
        simulation=sim,
        wind=wind,
        hair=hair,
        base=base,
        interaction=interaction,
        source=source,
        text=text,
        warnings=tuple(warnings),
        unknown_keys=tuple(unknown),
    )


def resolve_scene_path(scene: str | Path) -> Path:
    """A scene file path, or the name of a shipped scene in assets/scenes/."""
    p = Path(scene)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise SceneError(f"scene file not found: {p}")
        return p
    shipped = SCENES_DIR / f"{scene}.toml"
    if not shipped.exists():
        names = sorted(q.stem for q in SCENES_DIR.glob("*.toml"))
        raise SceneError(f"unknown scene {str(scene)!r}; shipped scenes: {', '.join(names)}")
    return shipped


def load_scene(scene: str | Path) -> SceneSpec:
    """Load and validate a scene file (or a shipped scene by name)."""
    path = resolve_scene_path(scene)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read scene file: {exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML: {exc}") from exc
    return parse_scene(data, name=path.stem, source=path, text=text)
