"""Fuzzing with hypothesis: control messages, scene files, mesh files, MCAP recordings.

Every input must be refused with a message that names the problem, or handled: never an
uncaught exception, a crash, a hang or a running simulation left corrupted.

Targets (the names in the report):

    commands.parse       server.commands.parse_payload on arbitrary bytes and JSON
    commands.leaf        a valid command with one value replaced: the refusal names the key
    loop.control         a real Loop (small ellipsoid scene, collisions) fed through the
                         Zenoh control queryable in batches, valid commands interleaved
    scene.parse          mutated shipped scenes through sim.scene.load_scene + a few frames
    scene.text           byte-level damage to the scene text (invalid TOML, invalid UTF-8)
    scene.cli            `hairsim run FILE --seconds 0.01 --json` in process
    mesh.load            damaged OBJ/PLY/GLB/glTF bytes through sim.bases.mesh.load_mesh
    mesh.obj             generated OBJ text (degenerate/out-of-range faces, NaN, no MTL)
    mesh.scene           generated closed meshes as mesh bases with BSP and SDF colliders
    mcap.read            a real recording truncated / bit-flipped / overwritten, read back
    mcap.verify          the same through `hairsim replay F --verify`

Profiles: "ci" (the default: bounded, derandomized, so CI is reproducible) and "long"
(HYPOTHESIS_PROFILE=long, see scripts/fuzz). Each test's example count is a fraction of
the profile's max_examples. The tried/refused/accepted counts per target are printed at
the end of the module and written as JSON to $HAIRSIM_FUZZ_REPORT when that is set.

To keep each example fast, scene mutations clamp the sizes that only cost time (strand
count, segments, substeps, ...), and mesh scenes use a small closed sphere instead of the
shipped meshes (the mesh targets fuzz the mesh files themselves).
"""

from __future__ import annotations

import collections
import contextlib
import datetime
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.bus import Bus, open_session, query_json
from server.cli import main
from server.commands import MAX_PAYLOAD_BYTES, Command, parse_command, parse_payload
from server.loop import Loop
from server.mcap_format import build_info
from server.record import SinkMcap
from server.record_control import RecordControl
from server.recording import RecordingError, read_recording
from sim.bases.groom import Groom, write_hair
from sim.bases.mesh import MeshError, check_closed, load_mesh
from sim.control import Edit, EditError
from sim.frame import Frame, FrameDecodeError
from sim.scene import EDIT_HAIR_RANGES, SCENES_DIR, SceneError, load_scene, parse_scene
from sim.simulation import RUNAWAY_SPEED, Simulation
from tests.data import data_file

ROOT = Path(__file__).resolve().parents[2]
HAIRSIM = [sys.executable, "-c", "import sys; from server.cli import main; sys.exit(main())"]

# -- profiles and counts ----------------------------------------------------------------

_QUIET = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
settings.register_profile(
    "ci",
    max_examples=100,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=_QUIET,
    print_blob=True,
)
settings.register_profile(
    "long", max_examples=2000, deadline=None, suppress_health_check=_QUIET, print_blob=True
)
PROFILE_NAME = os.environ.get("HYPOTHESIS_PROFILE", "ci")
PROFILE = settings.get_profile(PROFILE_NAME)


def examples(share: float) -> settings:
    """Settings of the chosen profile with `share` x its max_examples for one test."""
    return settings(PROFILE, max_examples=max(1, round(share * PROFILE.max_examples)))


COUNTS: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)


def tally(target: str, outcome: str) -> None:
    """Count one input of `target`: outcome "refused" or "accepted"."""
    COUNTS[target]["tried"] += 1
    COUNTS[target][outcome] += 1


@pytest.fixture(scope="module", autouse=True)
def fuzz_report(pytestconfig: pytest.Config) -> Iterator[None]:
    yield
    rows = {
        k: {"tried": c["tried"], "refused": c["refused"], "accepted": c["accepted"]}
        | ({"guard_resets": c["guard_resets"]} if "guard_resets" in c else {})
        for k, c in sorted(COUNTS.items())
    }
    report = {"profile": PROFILE_NAME, "max_examples": PROFILE.max_examples, "targets": rows}
    path = os.environ.get("HAIRSIM_FUZZ_REPORT")
    if path:
        Path(path).write_text(json.dumps(report, indent=2) + "\n")
    lines = [f"fuzz inputs ({PROFILE_NAME} profile): tried / refused / accepted"]
    for k, r in rows.items():
        extra = ", ".join(f"{x}: {r[x]}" for x in r if x not in ("tried", "refused", "accepted"))
        lines.append(f"  {k:<16} {r['tried']:>6} / {r['refused']:>6} / {r['accepted']:>6}")
        lines[-1] += f"   ({extra})" if extra else ""
    capture = pytestconfig.pluginmanager.get_plugin("capturemanager")
    with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
        print("\n" + "\n".join(lines), file=sys.stderr)


# -- shared value strategies -------------------------------------------------------------

HUGE_INT_LITERALS = ["1" + "0" * 400, "-" + "9" * 330, "1" + "0" * 5000]
WILD_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-308, 5e-324, -0.0, 0.0]


def wild_scalars() -> st.SearchStrategy[Any]:
    return st.one_of(
        st.sampled_from([*WILD_FLOATS, 0, -1, 1, 2**63, -(2**63), 10**30, True, False, None]),
        st.floats(),
        st.integers(),
        st.text(max_size=12),
    )


def wild_values() -> st.SearchStrategy[Any]:
    return st.one_of(
        wild_scalars(),
        st.lists(wild_scalars(), max_size=5),
        st.dictionaries(st.text(max_size=6), wild_scalars(), max_size=3),
    )


def finite_everywhere(obj: Any) -> bool:
    if isinstance(obj, dict):
        return all(finite_everywhere(v) for v in obj.values())
    if isinstance(obj, list):
        return all(finite_everywhere(v) for v in obj)
    if isinstance(obj, float):
        return math.isfinite(obj)
    return True


def offsets(low: int, high: int) -> st.SearchStrategy[int]:
    """An offset in [low, high): hypothesis's own integers (which favour the ends and
    shrink) or a uniform draw (which reaches the middle of a file as often as its ends)."""
    uniform = st.randoms(use_true_random=False).map(lambda r: r.randrange(low, high))
    return st.one_of(st.integers(low, high - 1), uniform)


# -- 1. control messages -----------------------------------------------------------------


def _floats(low: float, high: float) -> st.SearchStrategy[float]:
    return st.one_of(st.sampled_from([low, high]), st.floats(low, high))


def _vec(size: int, bound: float) -> st.SearchStrategy[list[float]]:
    return st.lists(_floats(-bound, bound), min_size=size, max_size=size)


def _nonempty(strategy: st.SearchStrategy[dict[str, Any]]) -> st.SearchStrategy[dict[str, Any]]:
    return strategy.filter(bool)


HAIR_VALUES: dict[str, st.SearchStrategy[Any]] = {
    **{k: _floats(lo, hi) for k, (lo, hi) in EDIT_HAIR_RANGES.items()},
    "color": st.lists(_floats(0.0, 1.0), min_size=3, max_size=3),
    "segments": st.integers(1, 256),
    "density": _floats(0.01, 10.0),
}


def valid_commands() -> st.SearchStrategy[dict[str, Any]]:
    """Commands the parser accepts, extremes of every range included."""
    wind = _nonempty(
        st.fixed_dictionaries(
            {}, optional={"velocity": _vec(3, 100.0), "turbulence": _floats(0.0, 1.0)}
        )
    )
    hair = _nonempty(st.fixed_dictionaries({}, optional=HAIR_VALUES))
    quat = _vec(4, 1e6).filter(lambda q: math.sqrt(sum(c * c for c in q)) >= 1e-9)
    base = _nonempty(
        st.fixed_dictionaries(
            {},
            optional={"position": _vec(3, 1000.0), "orientation": quat, "scripted": st.booleans()},
        )
    )
    return st.one_of(
        wind.map(lambda t: {"wind": t}),
        _vec(3, 1000.0).map(lambda v: {"gravity": v}),
        hair.map(lambda t: {"hair": t}),
        base.map(lambda t: {"base": t}),
        st.sampled_from(
            [
                {"pause": True},
                {"pause": False},
                {"resume": True},
                {"reset": True},
                {"ping": True},
                {"integrator": "explicit"},
                {"integrator": "implicit"},
                {"integrator": "pbd"},
            ]
        ),
        st.integers(1, 1000).map(lambda n: {"step": n}),
        st.integers(1, 1000).map(lambda n: {"substeps": n}),
        _floats(1e-7, 0.1).map(lambda v: {"dt": v}),
        st.one_of(st.text(min_size=1, max_size=12), st.sampled_from(["fuzz.mcap", "../x"])).map(
            lambda name: {"record": {"start": name}}
        ),  # the server's recorder judges the name
        st.just({"record": {"stop": True}}),
    )


def json_values() -> st.SearchStrategy[Any]:
    keys = st.one_of(
        st.sampled_from(
            [
                "wind",
                "gravity",
                "hair",
                "base",
                "velocity",
                "turbulence",
                "pause",
                "step",
                "dt",
                "substeps",
                "record",
                "start",
                "stop",
                *HAIR_VALUES,
            ]
        ),
        st.text(max_size=8),
    )
    return st.recursive(
        st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=20)),
        lambda inner: st.one_of(
            st.lists(inner, max_size=5), st.dictionaries(keys, inner, max_size=5)
        ),
        max_leaves=25,
    )


def _literal(text: str) -> bytes:
    return text.encode()


def payloads() -> st.SearchStrategy[bytes]:
    """Bytes as they arrive on the control key: anything at all, mostly near-JSON."""
    valid = valid_commands().map(lambda c: json.dumps(c).encode())
    return st.one_of(
        st.binary(max_size=200),
        st.text(max_size=100).map(lambda t: t.encode("utf-8", "surrogatepass")),
        json_values().map(lambda v: json.dumps(v).encode()),  # NaN/Infinity literals too
        valid,
        st.tuples(valid, st.integers(0, 400), st.binary(min_size=1, max_size=8)).map(
            lambda t: t[0][: t[1]] + t[2] + t[0][t[1] :]
        ),  # a valid command with garbage spliced in
        st.tuples(
            st.sampled_from(["gravity", "dt", "step"]), st.sampled_from(HUGE_INT_LITERALS)
        ).map(
            lambda t: _literal(
                f'{{"{t[0]}": [{t[1]}, 0, 0]}}' if t[0] == "gravity" else f'{{"{t[0]}": {t[1]}}}'
            )
        ),
        st.tuples(
            st.sampled_from(["[", '{"a":', '{"wind":', '{"hair": [']), st.integers(1, 9000)
        ).map(lambda t: (t[0] * t[1]).encode()[:MAX_PAYLOAD_BYTES]),
        st.integers(MAX_PAYLOAD_BYTES - 30, MAX_PAYLOAD_BYTES + 40).map(
            lambda n: b'{"ping": true' + b" " * max(0, n - 14) + b"}"
        ),  # around the size limit
        st.tuples(valid_commands(), st.text(min_size=1, max_size=10), json_values()).map(
            lambda t: json.dumps({**t[0], t[1]: t[2]}).encode()
        ),  # unknown keys next to a valid one
    )


def check_edit(command: Command) -> None:
    """An accepted command's edit is finite and its JSON is itself a valid command that
    gives the same edit (workers and replays re-validate the edits they are given)."""
    assert command.edit is not None or command.record is not None
    if command.edit is not None:
        edit = command.edit.to_json()
        assert isinstance(edit, dict) and edit
        assert finite_everywhere(edit), edit
        assert Edit.from_json(json.loads(json.dumps(edit))) == command.edit
        assert parse_command(edit).edit == command.edit


@examples(3.0)
@given(payloads())
def test_fuzz_parse_payload_refuses_with_a_reason_or_accepts(payload: bytes) -> None:
    try:
        command = parse_payload(payload)
    except EditError as exc:
        reason = str(exc)
        assert reason and "\n" not in reason and len(reason) < 600, reason
        tally("commands.parse", "refused")
        return
    check_edit(command)
    tally("commands.parse", "accepted")


def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in _leaves(v, (*path, k))] or [path]
    if isinstance(obj, list):
        return [p for i, v in enumerate(obj) for p in _leaves(v, (*path, i))] or [path]
    return [path]


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    out = dict(obj) if isinstance(obj, dict) else list(obj)
    out[path[0]] = _set(out[path[0]] if path[1:] else None, path[1:], value)
    return out


def _key_path(path: tuple[Any, ...]) -> str:
    text = ""
    for p in path:
        text += f"[{p}]" if isinstance(p, int) else (f".{p}" if text else str(p))
    return text


@examples(2.0)
@given(valid_commands(), st.data())
def test_fuzz_a_bad_value_in_a_command_is_refused_naming_its_key(
    command: dict[str, Any], data: st.DataObject
) -> None:
    path = data.draw(st.sampled_from(_leaves(command)))
    value = data.draw(wild_values())
    mutated = _set(command, path, value)
    text = json.dumps(mutated)
    if len(text) > MAX_PAYLOAD_BYTES:
        return
    try:
        parsed = parse_payload(text)
    except EditError as exc:
        reason = str(exc)
        if not reason.endswith("is not a number JSON allows"):  # NaN literals: no key yet
            # the reason starts with the key path down to the bad value (or a parent of it)
            named = reason.split(":", 1)[0]
            assert _key_path(path).startswith(named), (reason, path)
        tally("commands.leaf", "refused")
        return
    check_edit(parsed)
    tally("commands.leaf", "accepted")


# The loop's scene: a small ellipsoid head (collisions) so every command is cheap.
LOOP_SCENE = """
[simulation]
integrator = "pbd"
frame_rate = 60
substeps = 2
[hair]
preset = "wisp"
length = 0.2
segments = 8
[base]
kind = "ellipsoid"
center = [0.0, 0.0, 0.0]
semi_axes = [0.08, 0.10, 0.115]
phi = [0.0, 2.0]
strand_count = 3
seed = 1
"""
# Through the control key like any client: back to the scene's settings, running.
BASELINE = {
    "integrator": "pbd",
    "substeps": 2,
    "dt": 1 / 120,
    "gravity": [0.0, 0.0, -9.81],
    "wind": {"velocity": [0.0, 0.0, 0.0], "turbulence": 0.0},
    "base": {"position": [0.0, 0.0, 0.0], "orientation": [1.0, 0.0, 0.0, 0.0], "scripted": False},
    "hair": {
        "length": 0.2,
        "segments": 8,
        "density": 1.0,
        "mass_per_length": 5e-4,
        "bend_stiffness": 4e-7,
        "stretch_stiffness": 50.0,
        "damping": 0.5,
        "drag": 2e-3,
    },
    "resume": True,
    "reset": True,
}


@pytest.fixture(scope="module")
def control_bus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Loop, Any, str]]:
    spec = parse_scene(tomllib.loads(LOOP_SCENE), name="fuzz", text=LOOP_SCENE)
    sim = Simulation(spec)
    loop = Loop(sim, name="fuzz", command_rate=1e6, command_burst=1e6, warm_up=True)
    loop.recorder = RecordControl(loop, directory=tmp_path_factory.mktemp("recordings"))
    session = open_session()  # peer, no endpoints: multicast scouting off, nothing bound
    bus = Bus(loop, session, name="fuzz", stats_interval=3600.0)
    yield loop, session, bus.keys.control
    loop.recorder.close()
    bus.close()
    session.close()
    loop.stop()


def _ask(session: Any, key: str, payload: bytes) -> dict[str, Any]:
    reply = query_json(session, key, payload, timeout=5.0)
    assert isinstance(reply, dict), reply
    if reply.get("ok") is True:
        assert isinstance(reply.get("seq", 0), int) or "recording" in reply, reply
    else:
        assert reply.get("ok") is False, reply
        assert isinstance(reply.get("error"), str) and reply["error"], reply
    return reply


def check_state(sim: Any) -> None:
    """Finite positions of the right shape; every segment and every strand's reach within
    the length tolerance, up to float32 rounding at the positions' distance from 0."""
    m, st_ = sim.model, sim.state
    pos = st_.vertex_pos.astype(np.float64)
    assert pos.shape == (m.vertex_count, 3)
    assert np.all(np.isfinite(pos)), "non-finite positions"
    tol = sim.spec.simulation.length_tolerance
    rest = m.segment_rest_length.astype(np.float64)
    seg_min = float(rest[rest > 0].min())
    extent = float(np.abs(pos).max()) + 1.0
    slack = 8 * float(np.finfo(m.dtype).eps) * extent / seg_min + 1e-5
    measures = sim.measure()
    assert measures["max_stretch"] <= tol + slack, (measures, tol, slack)
    off = m.strand_offsets
    for s in range(m.strand_count):
        reach = np.linalg.norm(pos[off[s] : off[s + 1]] - pos[off[s]], axis=1).max()
        assert reach <= m.strand_length[s] * (1 + tol) + 8 * slack * seg_min, (s, reach)


def run_batch(control_bus: tuple[Loop, Any, str], batch: list[bytes], target: str) -> None:
    """From the baseline, each payload through the control key and a frame after it; then
    the loop must step, and its state be finite with lengths kept."""
    loop, session, key = control_bus
    assert _ask(session, key, json.dumps(BASELINE).encode())["ok"]
    loop.run_frames(1)
    stats0 = loop.sim.stats
    resets = stats0.nonfinite_resets + stats0.runaway_resets
    for payload in batch:
        reply = _ask(session, key, payload)
        tally(target, "accepted" if reply["ok"] else "refused")
        frame = loop.run_frames(1)  # commands apply between frames, interleaved with the fuzz
        assert frame is not None and np.all(np.isfinite(frame.positions))
    assert _ask(session, key, b'{"resume": true}')["ok"]
    before = loop.last_frame.index
    frame = loop.run_frames(2)
    assert frame is not None and frame.index == before + 2, "the loop stopped stepping"
    assert frame.positions.shape == (loop.sim.model.vertex_count, 3)
    assert loop.errors == 0
    check_state(loop.sim)
    COUNTS[target]["guard_resets"] += (
        loop.sim.stats.nonfinite_resets + loop.sim.stats.runaway_resets - resets
    )
    stats = loop.stats()
    assert stats["frame"] == frame.index and stats["vertices"] == loop.sim.model.vertex_count
    info = json.loads(loop.info_bytes())
    assert info["strand_offsets"][-1] == loop.sim.model.vertex_count


@examples(0.5)
@given(
    st.lists(
        st.one_of(payloads(), valid_commands().map(lambda c: json.dumps(c).encode())),
        min_size=1,
        max_size=6,
    )
)
def test_fuzz_control_key_of_a_running_loop(
    control_bus: tuple[Loop, Any, str], batch: list[bytes]
) -> None:
    run_batch(control_bus, batch, "loop.control")


def _ends(low: float, high: float) -> st.SearchStrategy[float]:
    return st.sampled_from([low, high])


def extreme_commands() -> st.SearchStrategy[dict[str, Any]]:
    """Valid commands with every value at an end of its range."""
    vec = lambda n, b: st.lists(_ends(-b, b), min_size=n, max_size=n)  # noqa: E731
    hair = {k: _ends(lo, hi) for k, (lo, hi) in EDIT_HAIR_RANGES.items()}
    hair |= {"segments": _ends(1, 256), "density": _ends(0.01, 10.0)}
    return st.one_of(
        st.builds(
            lambda v, t: {"wind": {"velocity": v, "turbulence": t}}, vec(3, 100), _ends(0, 1)
        ),
        vec(3, 1000).map(lambda v: {"gravity": v}),
        _nonempty(st.fixed_dictionaries({}, optional=hair)).map(lambda h: {"hair": h}),
        vec(3, 1000).map(lambda v: {"base": {"position": v}}),
        st.sampled_from([[1e-9, 0, 0, 0], [1e6, -1e6, 1e6, -1e6], [0, 0, 0, 1e-9]]).map(
            lambda q: {"base": {"orientation": q}}
        ),
        st.sampled_from(["explicit", "implicit", "pbd"]).map(lambda n: {"integrator": n}),
        _ends(1e-7, 0.1).map(lambda v: {"dt": v}),
        _ends(1, 1000).map(lambda n: {"substeps": n}),
        st.just({"pause": True, "step": 1000}),
        st.just({"integrator": "explicit", "dt": 0.1}),  # far past explicit's stability limit
    )


@examples(0.2)
@given(st.lists(extreme_commands(), min_size=2, max_size=6))
def test_fuzz_extreme_valid_commands_keep_the_state_finite(
    control_bus: tuple[Loop, Any, str], batch: list[dict[str, Any]]
) -> None:
    """Accepted values at the ends of their ranges, combined: the guard may reset strands
    (and count them), but no NaN gets through and the loop keeps stepping."""
    run_batch(control_bus, [json.dumps(c).encode() for c in batch], "loop.extreme")


# -- 2. scene files ----------------------------------------------------------------------


def to_toml(doc: dict[str, Any]) -> str:
    """A TOML document of nested dicts (tables), lists, strings, numbers (nan/inf too),
    booleans and datetimes; enough for scene files. TOML has no null: a None is left out."""

    def string(v: str) -> str:  # JSON's escapes are TOML's, but for the astral plane and DEL
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")

    def key(k: str) -> str:
        return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else string(k)

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            if math.isnan(v):
                return "nan"
            if math.isinf(v):
                return "inf" if v > 0 else "-inf"
            return repr(v)
        if isinstance(v, str):
            return string(v)
        if isinstance(v, datetime.date | datetime.time):
            return v.isoformat()
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v if x is not None) + "]"
        if isinstance(v, dict):
            items = [f"{key(k)} = {value(x)}" for k, x in v.items() if x is not None]
            return "{" + ", ".join(items) + "}"
        raise TypeError(type(v))

    lines: list[str] = []

    def table(path: list[str], d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and v is not None}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if path and (scalars or not tables):
            lines.append(f"[{'.'.join(key(p) for p in path)}]")
        lines.extend(f"{key(k)} = {value(v)}" for k, v in scalars.items())
        for k, v in tables.items():
            table([*path, k], v)

    table([], doc)
    return "\n".join(lines) + "\n"


SHIPPED = sorted(SCENES_DIR.glob("*.toml"))
SPHERE = "sphere.obj"  # written next to the mutated scenes: a closed two-material mesh
SPHERE_GROOM = "sphere.hair"  # beside it: strands rooted on it, for a seed's groom on a mesh


def _sphere_obj() -> str:
    """An icosphere (radius 1, 80 faces) with materials "hair" (top half) and "body"."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=1)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in s.vertices.tolist()]
    for mat in ("hair", "body"):
        lines.append(f"usemtl {mat}")
        for face in s.faces:
            top = s.vertices[face][:, 2].mean() > 0
            if top == (mat == "hair"):
                lines.append("f " + " ".join(str(i + 1) for i in face))
    return "\n".join(lines) + "\n"


def _sphere_groom() -> Groom:
    """Eight straight strands of 4 points, rooted on vertices of the icosphere's top half
    and 0.5 (in its units) along its normals there."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=1)
    roots = ico.vertices[ico.vertices[:, 2] > 0][:8]
    t = np.linspace(0.0, 0.5, 4)[None, :, None]
    points = (roots[:, None, :] * (1.0 + t)).reshape(-1, 3)
    return Groom(points=points, strand_offsets=np.arange(len(roots) + 1) * 4)


def _seed_doc(path: Path) -> dict[str, Any]:
    doc = tomllib.loads(path.read_text())
    base = doc.get("base", {})
    if base.get("kind") == "mesh":
        base["path"] = SPHERE
        if "collision_path" in base:
            base["collision_path"] = SPHERE
        if "file" in doc.get("hair", {}):
            doc["hair"]["file"] = SPHERE_GROOM
    return doc


SEEDS = {p.stem: _seed_doc(p) for p in SHIPPED}

# Sizes that only cost time: (table, key) -> largest value kept. Values past what the
# parser accepts are left alone (they must be refused).
CLAMPS: dict[tuple[str, str], tuple[float, float]] = {
    ("base", "strand_count"): (6, 10_000_000),
    ("base", "density"): (10.0, math.inf),
    ("base", "scale"): (1.0, math.inf),
    ("hair", "segments"): (8, 4096),
    ("simulation", "substeps"): (4, 100_000),
    ("simulation", "iterations"): (8, 1000),
    ("simulation", "collision_iterations"): (3, 100),
    ("simulation", "frame_rate"): (240.0, math.inf),
}
LOW_FRAME_RATE = 10.0  # [Hz] a lower (positive) frame rate is raised to this: long frames


def clamp_sizes(doc: dict[str, Any]) -> dict[str, Any]:
    for (tab, k), (keep, accepted) in CLAMPS.items():
        t = doc.get(tab)
        if isinstance(t, dict) and k in t:
            v = t[k]
            if isinstance(v, int | float) and not isinstance(v, bool) and keep < v <= accepted:
                t[k] = type(v)(keep)
    sim = doc.get("simulation")
    if isinstance(sim, dict):  # a small dt makes many substeps (or, given, many frames)
        dt = sim.get("dt")
        if isinstance(dt, float | int) and not isinstance(dt, bool) and 1e-7 <= dt < 2e-3:
            sim["dt"] = 2e-3
        rate = sim.get("frame_rate")
        if isinstance(rate, float | int) and not isinstance(rate, bool) and 0 < rate < 10:
            sim["frame_rate"] = type(rate)(LOW_FRAME_RATE)
    return doc


def _doc_paths(doc: Any, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = [path] if path else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _doc_paths(v, (*path, k))
    return out


def _misspell(key: str, how: int) -> str:
    if len(key) < 2:
        return key + "x"
    i = how % (len(key) - 1)
    return [
        key[:i] + key[i + 1 :],
        key[:i] + key[i + 1] + key[i] + key[i + 2 :],
        key + "s",
        key.upper(),
        "zz_" + key,
    ][how % 5]


SCENE_VALUES = st.one_of(
    wild_values(),
    st.sampled_from(
        [
            0,
            0.0,
            -1,
            -0.5,
            1e300,
            1e-300,
            1e39,
            -1e39,
            10**30,
            "",
            "garbage",
            [0.0, 0.0],
            [math.nan, 0.0, 0.0],
            [1e300, 0.0, 0.0],
            [[0.0, 0.0, 0.0]],
            {},
            datetime.datetime(1979, 5, 27, 7, 32),
            "explicit",
            "mesh",
            "ellipsoid",
            "pbd",
            "implicit",
            "explicit",
            "bsp",
            "sdf",
            "none",
            "nod",
            "path",
            "wisp",
            "human",
        ]
    ),
)


@st.composite
def mutated_scenes(draw: st.DrawFn) -> tuple[str, dict[str, Any], list[tuple[str, ...]]]:
    """(seed name, mutated document, paths touched) from 1-3 mutations of a shipped scene."""
    name = draw(st.sampled_from(sorted(SEEDS)))
    doc = json.loads(json.dumps(SEEDS[name]))  # deep copy (scene seeds hold JSON types)
    touched: list[tuple[str, ...]] = []
    for _ in range(draw(st.integers(1, 3))):
        paths = _doc_paths(doc)
        op = draw(st.sampled_from(["drop", "rename", "set", "set", "add"]))
        if op == "add" or not paths:
            table = draw(st.sampled_from([(), ("simulation",), ("wind",), ("hair",), ("base",)]))
            key = draw(
                st.one_of(
                    st.sampled_from(
                        [
                            "lenght",
                            "segmnts",
                            "kind",
                            "dt",
                            "wind",
                            "strand_count",
                            "color",
                            "notes",
                        ]
                    ),
                    st.text(min_size=1, max_size=8),
                )
            )
            path = (*table, key)
        else:
            path = draw(st.sampled_from(paths))
        parent = doc
        for p in path[:-1]:
            if not isinstance(parent.get(p), dict):
                parent[p] = {}
            parent = parent[p]
        leaf = path[-1]
        if op == "drop":
            parent.pop(leaf, None)
        elif op == "rename" and leaf in parent:
            parent[_misspell(leaf, draw(st.integers(0, 50)))] = parent.pop(leaf)
        else:
            parent[leaf] = draw(SCENE_VALUES)
        touched.append(path)
    return name, clamp_sizes(doc), touched


def run_scene(spec: Any, frames: int = 3) -> None:
    """Build and step a few frames: finite, frame index advancing, lengths kept."""
    sim = Simulation(spec)
    for i in range(frames):
        frame = sim.step_frame()
        assert frame.index == i + 1
        assert np.all(np.isfinite(frame.positions)), "non-finite positions"
    assert frame.positions.shape == (sim.model.vertex_count, 3)


SCENE_MESSAGE = re.compile(r"^(simulation|wind|hair|base|\S+\.toml)[\w.\[\]'\"\- ]*: \S")


def check_scene_error(exc: SceneError) -> str:
    message = str(exc)
    assert message and "Traceback" not in message
    assert SCENE_MESSAGE.match(message) or message.split(":", 1)[0] in message, message
    return message


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("scenes")
    (d / SPHERE).write_text(_sphere_obj())
    write_hair(d / SPHERE_GROOM, _sphere_groom())
    return d


def test_scene_writer_round_trips_every_shipped_scene() -> None:
    for name, doc in SEEDS.items():
        assert tomllib.loads(to_toml(doc)) == doc, name


def _names_a_touched_key(message: str, touched: list[tuple[str, ...]]) -> bool:
    """A refusal of a scene mutated at `touched` names one of those keys or its table."""
    head = message.split(": ", 1)[0]
    for path in touched:
        if path[0] in head or any(str(p) in message for p in path):
            return True
    return False


@examples(1.5)
@given(mutated_scenes())
def test_fuzz_mutated_scenes_are_refused_naming_the_key_or_run(
    scene_dir: Path, mutation: tuple[str, dict[str, Any], list[tuple[str, ...]]]
) -> None:
    name, doc, touched = mutation
    path = scene_dir / f"{name}.toml"
    path.write_text(to_toml(doc))
    try:
        spec = load_scene(path)
        run_scene(spec)
    except SceneError as exc:
        message = check_scene_error(exc)
        assert _names_a_touched_key(message, touched), (message, touched)
        tally("scene.parse", "refused")
        return
    tally("scene.parse", "accepted")


LINE_EDITS = ["drop_line", "copy_line", "move_line"]  # whole lines: often still TOML
BYTE_EDITS = ["cut", "insert", "delete", "overwrite"]


@examples(1.0)
@given(
    st.sampled_from(sorted(SEEDS)),
    st.sampled_from([LINE_EDITS, LINE_EDITS + BYTE_EDITS]).flatmap(
        lambda ops: st.lists(
            st.tuples(
                st.sampled_from(ops), st.integers(0, 10_000), st.binary(min_size=1, max_size=6)
            ),
            min_size=1,
            max_size=4,
        )
    ),
)
def test_fuzz_damaged_scene_text_is_refused_or_runs(
    scene_dir: Path, name: str, edits: list[tuple[str, int, bytes]]
) -> None:
    data = bytearray(to_toml(clamp_sizes(json.loads(json.dumps(SEEDS[name])))).encode())
    for op, at, junk in edits:
        at %= len(data) + 1
        lines = bytes(data).splitlines(keepends=True)
        if op in LINE_EDITS and lines:
            i, j = at % len(lines), junk[0] % len(lines)
            line = lines.pop(i)
            if op != "drop_line":
                lines.insert(i if op == "copy_line" else j, line)
            if op == "copy_line":
                lines.insert(i, line)
            data = bytearray(b"".join(lines))
        elif op == "cut":
            del data[at:]
        elif op == "insert":
            data[at:at] = junk
        elif op == "delete":
            del data[at : at + len(junk)]
        else:
            data[at : at + len(junk)] = junk
    path = scene_dir / f"text_{name}.toml"
    path.write_bytes(bytes(data))
    try:
        spec = load_scene(path)
        doc = clamp_sizes(tomllib.loads(spec.text))
        run_scene(parse_scene(doc, name=spec.name, source=path, text=spec.text))
    except SceneError as exc:
        check_scene_error(exc)
        tally("scene.text", "refused")
        return
    tally("scene.text", "accepted")


def run_cli(*argv: str) -> tuple[int, str, str]:
    """`hairsim ARGV` in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def check_cli_error(command: str, rc: int, err: str) -> None:
    """Exit 2, no traceback, the last line one message `hairsim CMD: error: ...`."""
    assert rc == 2, (rc, err)
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith(f"hairsim {command}: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], err


@examples(0.25)
@given(mutated_scenes())
def test_fuzz_hairsim_run_on_mutated_scenes(
    scene_dir: Path, mutation: tuple[str, dict[str, Any], list[tuple[str, ...]]]
) -> None:
    name, doc, _ = mutation
    path = scene_dir / f"cli_{name}.toml"
    path.write_text(to_toml(doc))
    rc, out, err = run_cli("run", str(path), "--seconds", "0.01", "--json")
    if rc == 0:
        stats = json.loads(out)
        assert stats["frames"] >= 1 and stats["steps"] >= 1
        assert math.isfinite(stats["max_stretch"]) and math.isfinite(stats["max_penetration"])
        tally("scene.cli", "accepted")
        return
    check_cli_error("run", rc, err)
    tally("scene.cli", "refused")


def test_hairsim_run_in_a_subprocess_refuses_broken_scenes_in_one_line(scene_dir: Path) -> None:
    """A handful through the real entry point: exit status and stderr as a user sees them."""
    cases = {
        "not_toml.toml": b"[simulation\nintegrator = 'pbd'\n",
        "not_utf8.toml": b"[hair]\nlength = 0.3 # \xff\xfe\n",
        "typo.toml": to_toml(_set(SEEDS["wisp"], ("hair", "segmnts"), 4)).encode(),
        "no_faces.toml": b'[base]\nkind = "mesh"\npath = "flat.obj"\nstrand_count = 2\n',
        "huge_root.toml": b'[base]\nkind = "explicit"\nroots = [[1e39, 0, 0]]\n',
    }
    (scene_dir / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    expected = {
        "not_toml.toml": "not valid TOML",
        "not_utf8.toml": "cannot read scene file",
        "typo.toml": "hair.segmnts: unknown key",
        "no_faces.toml": "base.path:",
        "huge_root.toml": "hair.length or base",
    }
    for name, text in cases.items():
        path = scene_dir / name
        path.write_bytes(text)
        proc = subprocess.run(
            [*HAIRSIM, "run", str(path), "--seconds", "0.01"],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=ROOT,
        )
        check_cli_error("run", proc.returncode, proc.stderr)
        assert expected[name] in proc.stderr, (name, proc.stderr)


# -- 3. mesh files -----------------------------------------------------------------------


def _mesh_seeds() -> dict[str, bytes]:
    import trimesh

    seeds: dict[str, bytes] = {}
    for name in [
        "penguin.obj",
        "penguin_collision.obj",
        "suzanne.obj",
        "cornell_box.obj",
        "RobotExpressive.glb",
    ]:
        seeds[name] = data_file(name).read_bytes()
    ico = trimesh.creation.icosphere(subdivisions=1)
    seeds["ico.ply"] = ico.export(file_type="ply")
    seeds["ico_ascii.ply"] = ico.export(file_type="ply", encoding="ascii")
    seeds["ico.glb"] = ico.export(file_type="glb")
    gltf = ico.export(file_type="gltf", embed_buffers=True)
    seeds["ico.gltf"] = gltf["model.gltf"]
    return seeds


MESH_SEEDS = _mesh_seeds()
MTL_FILES = {
    "penguin.mtl": data_file("penguin.mtl"),
    "cornell_box.mtl": data_file("cornell_box.mtl"),
}


def check_mesh(mesh: Any) -> None:
    """What load_mesh promises of a mesh it returns."""
    assert mesh.face_count >= 1 and mesh.vertex_count >= 3
    assert np.all(np.isfinite(mesh.vertices))
    assert mesh.faces.min() >= 0 and mesh.faces.max() < mesh.vertex_count
    assert np.all(mesh.face_areas > 0)
    assert mesh.face_material.min() >= 0
    assert mesh.face_material.max() < len(mesh.material_names)
    assert mesh.material_colors.shape == (len(mesh.material_names), 3)
    assert np.all(np.isfinite(mesh.material_colors))


def load_or_refuse(path: Path, target: str) -> Any:
    try:
        mesh = load_mesh(path)
    except MeshError as exc:
        # names the file (or the material library it names) ...
        assert str(path) in str(exc) or re.match(
            rf"{re.escape(str(path.parent))}/\S+\.mtl:", str(exc)
        ), str(exc)
        assert len(str(exc)) > len(str(path)) + 5  # ... and what is wrong with it
        tally(target, "refused")
        return None
    check_mesh(mesh)
    with contextlib.suppress(MeshError):
        check_closed(mesh)
    tally(target, "accepted")
    return mesh


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("meshes")
    for name, src in MTL_FILES.items():
        shutil.copy(src, d / name)
    return d


@examples(1.5)
@given(
    st.sampled_from(sorted(MESH_SEEDS)),
    st.sampled_from(["truncate", "flip", "overwrite", "suffix", "flip"]),
    st.data(),
)
def test_fuzz_damaged_mesh_files_are_refused_naming_the_file(
    mesh_dir: Path, seed: str, op: str, data: st.DataObject
) -> None:
    raw = bytearray(MESH_SEEDS[seed])
    suffix = Path(seed).suffix
    if op == "truncate":
        del raw[data.draw(offsets(0, len(raw))) :]
    elif op == "flip":
        for at in data.draw(st.lists(offsets(0, len(raw)), min_size=1, max_size=16)):
            raw[at] ^= 1 << data.draw(st.integers(0, 7))
    elif op == "overwrite":
        at = data.draw(offsets(0, len(raw)))
        raw[at : at + 8] = data.draw(st.binary(min_size=1, max_size=64))
    else:  # the right bytes under the wrong name
        suffix = data.draw(st.sampled_from([".obj", ".ply", ".glb", ".gltf", ".stl", ""]))
    path = mesh_dir / f"damaged{suffix}"
    path.write_bytes(bytes(raw))
    load_or_refuse(path, "mesh.load")


OBJ_WILD = st.sampled_from(["nan", "inf", "-inf", "1e308", "-1e308", "1e-320", "x", "1.0.0", ""])


@st.composite
def obj_texts(draw: st.DrawFn) -> str:
    """OBJ text: vertices (NaN, Inf, huge, garbage), faces (repeated, zero, negative and
    out-of-range indices, too few corners), materials with a present, bad or missing MTL.
    Half the files keep to well-formed vertices and in-range faces (degenerate or not)."""
    lines = []
    mtl = draw(st.sampled_from(["", "missing.mtl", "bad.mtl", "penguin.mtl"]))
    if mtl:
        lines.append(f"mtllib {mtl}")
    tidy = draw(st.booleans())
    number = st.floats(-2.0, 2.0) if tidy else st.one_of(st.floats(-2.0, 2.0), OBJ_WILD)
    count = draw(st.integers(3 if tidy else 0, 8))
    for _ in range(count):
        size = 3 if tidy else draw(st.sampled_from([3, 3, 3, 2, 4]))
        lines.append("v " + " ".join(str(draw(number)) for _ in range(size)))
    index = st.integers(1, count) if tidy else st.integers(-count - 2, count + 2)
    for _ in range(draw(st.integers(1 if tidy else 0, 8))):
        if draw(st.booleans()):
            lines.append(f"usemtl {draw(st.sampled_from(['hair', 'body', 'white', '']))}")
        corners = draw(st.lists(index, min_size=3 if tidy else 1, max_size=5))
        form = draw(st.sampled_from(["{}", "{}/1", "{}//1", "{}/1/1"]))
        lines.append("f " + " ".join(form.format(i) for i in corners))
    return "\n".join(lines) + "\n"


@examples(1.5)
@given(obj_texts())
def test_fuzz_generated_obj_text_is_refused_or_clean(mesh_dir: Path, text: str) -> None:
    (mesh_dir / "bad.mtl").write_text("newmtl hair\nKd 0.1 oops 0.3\n")
    path = mesh_dir / "generated.obj"
    path.write_text(text)
    load_or_refuse(path, "mesh.obj")


# Closed solids to damage: an octahedron and a cube (both outward, counter-clockwise).
OCTA_V = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
OCTA_F = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
CUBE_V = [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
CUBE_F = [
    [0, 1, 3],
    [0, 3, 2],
    [4, 6, 7],
    [4, 7, 5],
    [0, 4, 5],
    [0, 5, 1],
    [2, 3, 7],
    [2, 7, 6],
    [0, 2, 6],
    [0, 6, 4],
    [1, 5, 7],
    [1, 7, 3],
]


@st.composite
def solid_objs(draw: st.DrawFn) -> str:
    verts, faces = draw(st.sampled_from([(OCTA_V, OCTA_F), (CUBE_V, CUBE_F)]))
    scale = draw(st.sampled_from([0.1, 1e-30, 1e-9, 1e6, 1e30, 1e200]))
    v = (np.asarray(verts, float) * scale).tolist()
    f = [list(face) for face in faces]
    for _ in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from(["flip", "drop", "repeat", "collapse", "nan", "dup"]))
        i = draw(st.integers(0, len(f) - 1))
        if kind == "flip":
            f[i] = f[i][::-1]
        elif kind == "drop" and len(f) > 1:
            f.pop(i)
        elif kind == "repeat":
            f.append([f[i][0], f[i][0], f[i][1]])  # zero area
        elif kind == "collapse":
            v[f[i][1]] = list(v[f[i][0]])  # a vertex onto its neighbour: degenerate faces
        elif kind == "nan":
            v[f[i][0]][0] = math.nan
        else:
            f.append(list(f[i]))  # a duplicated face: an edge shared by three faces
    lines = [f"v {a!r} {b!r} {c!r}" for a, b, c in v] + ["usemtl hair"]
    lines += ["f " + " ".join(str(k + 1) for k in face) for face in f]
    return "\n".join(lines) + "\n"


# trimesh's face normals of fuzzed meshes with huge coordinates overflow in NumPy: expected
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@examples(0.3)
@given(solid_objs(), st.sampled_from(["bsp", "sdf"]))
def test_fuzz_mesh_bases_with_colliders_are_refused_or_run(
    mesh_dir: Path, obj: str, collision: str
) -> None:
    path = mesh_dir / "solid.obj"
    path.write_text(obj)
    text = (
        f'[hair]\nlength = 0.1\nsegments = 4\n[base]\nkind = "mesh"\npath = "{path}"\n'
        f'strand_count = 4\ncollision = "{collision}"\nhair_materials = ["hair"]\n'
    )
    try:
        run_scene(parse_scene(tomllib.loads(text), text=text))
    except SceneError as exc:
        message = check_scene_error(exc)
        assert str(path) in message or message.startswith("hair"), message
        tally("mesh.scene", "refused")
        return
    tally("mesh.scene", "accepted")


# -- 4. MCAP recordings ------------------------------------------------------------------

# 10 frames per second: a chunk holds about one second, so 60 frames make several chunks.
REC_SCENE = """
[simulation]
integrator = "pbd"
frame_rate = 10
substeps = 6
[hair]
preset = "wisp"
length = 0.2
segments = 8
[base]
kind = "explicit"
roots = [[0.0, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, 0.10, 0.0]]
directions = [[0.0, 0.0, -1.0]]
"""
REC_FRAMES = 60
REC_CONTROLS = {12: {"wind": {"velocity": [3.0, 0.0, 0.0]}}, 35: {"gravity": [0.0, 1.0, -9.0]}}


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, dict[int, Frame], Any]:
    """A real recording's bytes, its frames by index, and how it reads when undamaged."""
    path = tmp_path_factory.mktemp("mcap") / "tiny.mcap"
    spec = parse_scene(tomllib.loads(REC_SCENE), name="tiny", text=REC_SCENE)
    sim = Simulation(spec)
    sim.warm_up()
    frames = {0: sim.frame()}
    with SinkMcap(
        path, info=build_info(sim), scene_text=REC_SCENE, frame_dt=sim.frame_dt, when_full="block"
    ) as sink:
        sink.offer(frames[0])
        for i in range(REC_FRAMES):
            if i in REC_CONTROLS:
                sim.submit(Edit.from_json(REC_CONTROLS[i]))
            frame = sim.step_frame()
            sink.offer(frame)
            frames[frame.index] = frame
    assert sink.error is None
    rec = read_recording(path)
    assert rec.complete and not rec.problems and len(rec.frames) == REC_FRAMES + 1
    assert len(rec.chunks) >= 4, len(rec.chunks)
    return path.read_bytes(), frames, rec


# A chunk record: opcode (1), record length (8), start and end time (8 + 8), uncompressed
# size (8), CRC (4), compression ("zstd": 4 + 4), records length (8), then the records.
CHUNK_RECORDS_AT = 1 + 8 + 8 + 8 + 8 + 4 + 4 + 4 + 8


@st.composite
def damage(draw: st.DrawFn, clean: Any) -> tuple[str, list[tuple[int, bytes | None]], int | None]:
    """(kind, [(offset, new bytes, or None for a cut)], chunk) for the recording `clean`:
    anywhere in the file, or (chunk not None) only inside that chunk's compressed records,
    which the CRC guards and which leave the rest of the file readable."""
    size = clean.file_bytes
    kind = draw(st.sampled_from(["truncate", "flip", "overwrite", "zeros"]))
    chunk = None if kind == "truncate" else draw(st.none() | st.integers(0, len(clean.chunks) - 1))
    if chunk is None:
        lo, hi = 0, size
    else:
        c = clean.chunks[chunk]
        lo, hi = c.offset + CHUNK_RECORDS_AT, c.offset + c.length
    if kind == "truncate":
        return kind, [(draw(offsets(0, size)), None)], None
    edits: list[tuple[int, bytes | None]] = []
    for _ in range(draw(st.integers(1, 4))):
        at = draw(offsets(lo, hi))
        if kind == "flip":
            new = bytes([1 << draw(st.integers(0, 7))])  # XOR mask
        elif kind == "overwrite":
            new = draw(st.binary(min_size=1, max_size=32))
        else:
            new = bytes(draw(st.integers(1, 16)))
        edits.append((at, new[: hi - at]))
    return kind, edits, chunk


def apply_damage(data: bytes, kind: str, edits: list[tuple[int, bytes | None]]) -> bytes:
    out = bytearray(data)
    for at, new in edits:
        if new is None:
            del out[at:]
        elif kind == "flip":
            out[at] ^= new[0]
        else:
            out[at : at + len(new)] = new[: len(out) - at]
    return bytes(out)


def check_recovered(
    rec: Any, original: dict[int, Frame], clean: Any, first_bad: int, chunk: int | None
) -> None:
    """Every frame returned is one of the recording's, intact. Every frame of a chunk that
    ends before the first damaged byte is among them, and when only one chunk's records
    were damaged, every frame of the other chunks. Losses are explained."""
    seen = set()
    for i in range(len(rec.frames)):
        try:
            frame = rec.frame(i)
        except (FrameDecodeError, RecordingError) as exc:
            assert str(exc)
            continue
        assert frame.index in original, frame.index
        mine = original[frame.index]
        assert frame.positions.shape == mine.positions.shape
        np.testing.assert_array_equal(frame.positions, mine.positions)
        seen.add(frame.index)
    ends = [c.offset + c.length for c in clean.chunks]
    if chunk is None:
        safe = {e.index for e in clean.frames if ends[e.chunk] <= first_bad}
    else:
        safe = {e.index for e in clean.frames if e.chunk != chunk}
    assert safe <= seen, sorted(safe - seen)
    if len(seen) < len(original):
        assert any("byte" in p or "chunk" in p for p in rec.problems), rec.problems


@examples(1.0)
@given(st.data())
def test_fuzz_damaged_recordings_play_every_readable_frame(
    tmp_path_factory: pytest.TempPathFactory,
    recording: tuple[bytes, dict[int, Frame], Any],
    data: st.DataObject,
) -> None:
    raw, original, clean = recording
    kind, edits, chunk = data.draw(damage(clean))
    path = tmp_path_factory.getbasetemp() / "damaged.mcap"
    path.write_bytes(apply_damage(raw, kind, edits))
    try:
        rec = read_recording(path)
    except RecordingError as exc:
        assert str(path) in str(exc), str(exc)
        assert chunk is None, f"one damaged chunk made the file unreadable: {exc}"
        tally("mcap.read", "refused")
        return
    try:
        check_recovered(rec, original, clean, min(at for at, _ in edits), chunk)
        json.dumps(rec.summary())
    finally:
        rec.close()
    tally("mcap.read", "accepted")


@examples(0.15)
@given(st.data())
def test_fuzz_replay_verify_of_damaged_recordings(
    tmp_path_factory: pytest.TempPathFactory,
    recording: tuple[bytes, dict[int, Frame], Any],
    data: st.DataObject,
) -> None:
    raw, _, clean = recording
    kind, edits, _ = data.draw(damage(clean))
    path = tmp_path_factory.getbasetemp() / "verify.mcap"
    path.write_bytes(apply_damage(raw, kind, edits))
    rc, out, err = run_cli("replay", str(path), "--verify")
    if rc in (0, 1):
        report = json.loads(out)
        assert report["frames_compared"] >= 1
        # a damaged file fails --verify (without --allow-truncated) even where what is left
        # matches; an intact one fails only on a difference
        intact = not report["truncated"]
        assert report["ok"] == (rc == 0) == (report["max_diff_m"] == 0.0 and intact)
        tally("mcap.verify", "accepted")
        return
    check_cli_error("replay", rc, err)
    tally("mcap.verify", "refused")


# -- inputs the fuzzing found (each crashed, hung or let NaN through), kept as examples ----


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"gravity": [1' + b"0" * 400 + b", 0, 0]}", "gravity[0]: out of range"),  # OverflowError
        (b'{"wind": {"turbulence": 1' + b"0" * 400 + b"}}", "wind.turbulence: out of range"),
        (b'{"dt": 1' + b"0" * 5000 + b"}", "malformed JSON: Exceeds the limit"),  # ValueError
        (b"[" * 1000 + b"]" * 1000, "nested too deeply"),  # RecursionError in json
        (b'{"step": 1' + b"0" * 400 + b"}", "step: a huge integer is out of range"),
    ],
)
def test_found_payloads_are_refused(payload: bytes, reason: str) -> None:
    with pytest.raises(EditError, match=re.escape(reason)):
        parse_payload(payload)


SMALL = '[hair]\nlength = 0.2\nsegments = 4\n[base]\nkind = "explicit"\nroots = [[0.0, 0.0, 0.0]]\n'


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("[simulation]\ndt = 1e-9\n" + SMALL, "simulation.dt: must be >= 1e-07"),  # 1.7e7 steps
        ("[simulation]\ndt = 1e-5\nframe_rate = 1e-3\n" + SMALL, "simulation.dt: 1e-05 s at"),
        ("[simulation]\nframe_rate = 1e300\n" + SMALL, "simulation.frame_rate: 1e+300"),  # 1/0
        (SMALL.replace("[[0.0, 0.0, 0.0]]", "[[1e39, 0.0, 0.0]]"), "hair.length or base: gives"),
        (SMALL.replace("length = 0.2", "length = 1e39"), "hair.length or base: gives"),
        ("[hair]\nmass_per_length = 1e-300\n" + SMALL[7:], "hair.mass_per_length: gives"),
        ("[hair]\nstretch_stiffness = 1e300\n" + SMALL[7:], "hair.stretch_stiffness: gives"),
        ('[base]\nkind = "ellipsoid"\ncenter = [1e39, 0, 0]\nstrand_count = 2\n', "base.center"),
    ],
)
def test_found_scenes_are_refused_naming_the_key(text: str, reason: str) -> None:
    with pytest.raises(SceneError, match=re.escape(reason)):
        run_scene(parse_scene(tomllib.loads(text), text=text))


def test_found_tiny_mesh_builds_a_finite_signed_distance_grid() -> None:
    """A closed mesh 1e-20 m across: the point-triangle distance divided 0 by 0 (a
    ZeroDivisionError inside the parallel SDF kernel: SystemError, a traceback)."""
    from sim.bases.mesh import mesh_from_arrays
    from sim.kernels.sdf import build_sdf_grid

    mesh = mesh_from_arrays(np.asarray(OCTA_V, float) * 1e-20, OCTA_F)
    check_closed(mesh)
    grid = build_sdf_grid(mesh, resolution=8, pad=0.02)
    assert np.all(np.isfinite(grid.values))
    # every node is outside the (point-sized) solid, about its distance from the origin
    nodes = np.stack(np.meshgrid(*[np.arange(n) for n in grid.values.shape], indexing="ij"), -1)
    dist = np.linalg.norm(grid.origin + nodes * grid.spacing, axis=-1)
    np.testing.assert_allclose(grid.values, dist, rtol=1e-9, atol=1e-12)


def test_found_damaged_first_chunk_loses_only_its_own_frames(
    tmp_path: Path, recording: tuple[bytes, dict[int, Frame], Any]
) -> None:
    """The first chunk also defines the channels: when it was corrupt, every frame of the
    recording was skipped ("holds no frame"); the summary's channels now recover the rest."""
    raw, original, clean = recording
    first = clean.chunks[0]
    path = tmp_path / "chunk0.mcap"
    path.write_bytes(apply_damage(raw, "zeros", [(first.offset + CHUNK_RECORDS_AT + 40, bytes(8))]))
    rec = read_recording(path)
    lost = {e.index for e in clean.frames if e.chunk == 0}
    assert {e.index for e in rec.frames} == set(original) - lost and lost
    assert any(f"chunk 0 at byte {first.offset} is corrupt" in p for p in rec.problems)
    check_recovered(rec, original, clean, first.offset, 0)
    # cut the summary off too: nothing is left to read the other chunks' channels from,
    # and the refusal says which chunk was bad
    path.write_bytes(path.read_bytes()[: clean.chunks[3].offset])
    with pytest.raises(RecordingError, match=f"chunk 0 at byte {first.offset} is corrupt"):
        read_recording(path)


def test_found_blow_up_keeps_every_segment_length(control_bus: tuple[Loop, Any, str]) -> None:
    """Explicit far past its stability limit (drag / mass = 1e11 /s, dt = 0.1 s) in a
    storm: velocities of ~1e11 m/s stay finite, and positions rounded at that speed put
    two neighbours on one point, a zero-length segment the length projection skipped
    (max_stretch 1.0). Since 2026-12-15 the guard also resets such finite blow-ups."""
    loop, _, _ = control_bus
    batch = [
        {"wind": {"velocity": [-100, -100, -100], "turbulence": 0}},
        {"hair": {"drag": 100.0, "mass_per_length": 1e-09}},
        {"integrator": "explicit", "dt": 0.1},
        {"pause": True, "step": 1000},
    ]
    runaway = loop.sim.stats.runaway_resets
    run_batch(control_bus, [json.dumps(c).encode() for c in batch], "loop.extreme")
    assert loop.sim.stats.runaway_resets > runaway  # it did blow up (finite), and was reset
    assert loop.sim.measure()["max_speed"] <= RUNAWAY_SPEED


def test_found_a_tiny_property_then_a_large_one(control_bus: tuple[Loop, Any, str]) -> None:
    """hair.damping 5e-324 (a subnormal, in range) then 1e4: the per-strand values were
    scaled by new / old = inf, and the rebuild refused the model on the loop's thread."""
    loop, _, _ = control_bus
    batch = [{"hair": {"damping": 5e-324}}, {"hair": {"damping": 1e4}}]
    run_batch(control_bus, [json.dumps(c).encode() for c in batch], "loop.extreme")
    m = loop.sim.model
    np.testing.assert_allclose(m.vertex_damping, 1e4 * m.vertex_mass, rtol=1e-6)
