"""Scene files: validation errors name the key; presets; every shipped scene runs physically."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from sim.bases.ellipsoid import sample_ellipsoid_roots
from sim.scene import (
    ANGLE_SLACK,
    HAIR_PRESETS,
    SCENES_DIR,
    InteractionSpec,
    SceneError,
    load_scene,
    parse_scene,
)
from sim.simulation import Simulation

BASE = {"kind": "explicit", "roots": [[0, 0, 0]], "directions": [[1, 0, 0]]}


def parse(**tables):
    doc = {"base": BASE, **tables}
    return parse_scene(doc)


@pytest.mark.parametrize(
    ("doc", "key"),
    [
        ({"hair": {"lenght": 0.3}}, "hair.lenght"),  # misspelt
        ({"hair": {"bend_stiffness": -1e-9}}, "hair.bend_stiffness"),
        ({"hair": {"segments": 0}}, "hair.segments"),
        ({"hair": {"segments": 2.5}}, "hair.segments"),
        ({"simulation": {"integrator": "rk4"}}, "simulation.integrator"),
        ({"simulation": {"dt": 0}}, "simulation.dt"),
        ({"simulation": {"gravity": [0, 0]}}, "simulation.gravity"),
        ({"wind": {"turbulence": 2.0}}, "wind.turbulence"),
        ({"wind": {"velocity": [1, "x", 0]}}, "wind.velocity"),
        ({"hair": {"root": "glued"}}, "hair.root"),
        ({"hair": {"preset": "yak"}}, "hair.preset"),
        ({"hair": {"stretch_stiffness": 0}}, "hair.stretch_stiffness"),
        ({"simulaton": {}}, "simulaton"),
    ],
)
def test_bad_values_name_the_key(doc: dict, key: str) -> None:
    with pytest.raises(SceneError) as err:
        parse(**doc)
    assert str(err.value).startswith(key)


def test_missing_base_and_missing_roots() -> None:
    with pytest.raises(SceneError, match=r"^base: missing"):
        parse_scene({"hair": {}})
    with pytest.raises(SceneError, match=r"^base\.roots: missing"):
        parse_scene({"base": {"kind": "explicit"}})
    with pytest.raises(SceneError, match=r"^base\.kind: missing"):
        parse_scene({"base": {"roots": [[0, 0, 0]]}})
    with pytest.raises(SceneError, match=r"^base\.directions"):
        parse_scene(
            {"base": {**BASE, "roots": [[0, 0, 0], [1, 0, 0]], "directions": [[1, 0, 0]] * 3}}
        )


def test_unknown_keys_are_kept_as_warnings() -> None:
    spec = parse_scene({"base": BASE, "hair": {"shine": 0.5}, "view": {"camera": [1, 2, 3]}})
    assert any("hair.shine" in w for w in spec.warnings)


def test_unknown_tables_are_warned_like_unknown_keys() -> None:
    spec = parse_scene(
        {
            "base": BASE,
            "render": {"samples": 4},
            "title": "a scene",
            "hair": {"wisps": 8, "groom": {"file": "x.tfx"}},
            "wind": {"velocity": [1.0, 0.0, 0.0]},
        }
    )
    assert spec.warnings == (
        "hair.groom: unknown table, ignored",
        "hair.wisps: unknown key, ignored",
        "render: unknown table, ignored",
        "title: unknown key, ignored",
    )
    assert spec.unknown_keys == ("hair.groom", "hair.wisps", "render", "title")
    assert spec.wind.velocity == (1.0, 0.0, 0.0)  # the known tables are still read
    clean = parse_scene({"base": BASE, "hair": {"length": 0.2}})
    assert clean.warnings == () and clean.unknown_keys == ()
    # hair.followers is known (#23): its misspelling is a typo
    with pytest.raises(SceneError, match=r"hair\.folowers: unknown key; did you mean"):
        parse_scene({"base": BASE, "hair": {"folowers": 8}})


def test_interaction_table_is_known_and_its_misspelling_refused() -> None:
    # [interaction] (hair-hair volume, sim/interaction.py): empty = the defaults,
    # absent = off; a near-miss of its name is a typo, not another tool's table
    spec = parse_scene({"base": BASE, "interaction": {}})
    assert spec.interaction == InteractionSpec() and spec.warnings == ()
    assert parse_scene({"base": BASE}).interaction is None
    with pytest.raises(SceneError, match=r"^interactoin: unknown table; did you mean"):
        parse_scene({"base": BASE, "interactoin": {"volume": 1.0}})


ELLIPSOID = {"kind": "ellipsoid", "strand_count": 10}


@pytest.mark.parametrize(
    ("theta", "expected"),
    [
        ([0.0, 6.2832], (0.0, 2 * math.pi)),  # 2 pi rounded up (by 7e-6): all the way round
        ([0.0, 2 * math.pi + 9.9e-5], (0.0, 2 * math.pi)),
        ([1.0, 1.0 + 6.2832], (1.0, 1.0 + 2 * math.pi)),  # from the left, round the back
        ([0.0, 6.2831], (0.0, 6.2831)),  # under 2 pi: as given
    ],
)
def test_theta_overshoot_below_slack_is_the_full_circle(theta, expected) -> None:
    spec = parse_scene({"base": {**ELLIPSOID, "theta": theta}})
    assert spec.base.theta == expected
    roots = sample_ellipsoid_roots(
        semi_axes=spec.base.semi_axes, phi=spec.base.phi, theta=spec.base.theta,
        strand_count=10, seed=0,
    )  # fmt: skip
    assert len(roots.position) == 10


def test_angle_overshoot_past_slack_is_refused_naming_the_key() -> None:
    assert ANGLE_SLACK == 1e-4
    with pytest.raises(SceneError, match=r"^base\.theta: spans 6\.28339 rad, more than 6\.28319"):
        parse_scene({"base": {**ELLIPSOID, "theta": [0.0, 2 * math.pi + 2e-4]}})
    # phi gets the same slack at its bounds (3.1416 is pi rounded up by 7e-6)
    spec = parse_scene({"base": {**ELLIPSOID, "phi": [-5e-5, 3.1416]}})
    assert spec.base.phi == (0.0, math.pi)
    with pytest.raises(SceneError, match=r"^base\.phi: must lie in \[0, 3\.14159\]"):
        parse_scene({"base": {**ELLIPSOID, "phi": [0.0, math.pi + 2e-4]}})
    with pytest.raises(SceneError, match=r"^base\.theta: expected \[low, high\] with low < high"):
        parse_scene({"base": {**ELLIPSOID, "theta": [1.0, 1.0]}})
    with pytest.raises(SceneError, match=r"^base\.phi: expected \[low, high\] with low < high"):
        parse_scene({"base": {**ELLIPSOID, "phi": [-5e-5, -1e-5]}})  # empty once clamped


def test_presets_and_overrides() -> None:
    spec = parse(hair={"preset": "human", "length": 0.25})
    assert spec.hair.bend_stiffness == HAIR_PRESETS["human"]["bend_stiffness"] == 4e-9
    assert spec.hair.stretch_stiffness == 13.0 and spec.hair.mass_per_length == 5e-6
    assert spec.hair.length == 0.25
    wisp = parse(hair={"preset": "wisp", "damping": 0.1})
    assert wisp.hair.damping == 0.1 and wisp.hair.bend_stiffness > spec.hair.bend_stiffness


def test_frame_rate_substeps_and_dt() -> None:
    s = parse(simulation={"dt": 0.004})
    assert s.simulation.substeps == 4 and s.simulation.frame_dt == pytest.approx(1 / 62.5)
    s = parse(simulation={"frame_rate": 30, "substeps": 3})
    assert s.simulation.dt == pytest.approx(1 / 90)
    with pytest.raises(SceneError, match="frame_rate"):
        parse(simulation={"frame_rate": 60, "substeps": 2, "dt": 0.001})


def test_implicit_order() -> None:
    assert parse().simulation.order == 1
    assert parse(simulation={"integrator": "implicit", "order": 2}).simulation.order == 2
    with pytest.raises(SceneError, match=r"^simulation\.order: .*3"):
        parse(simulation={"order": 3})
    with pytest.raises(SceneError, match=r"^simulation\.order: 2 is for the implicit"):
        parse(simulation={"integrator": "pbd", "order": 2})


def test_bad_toml_and_missing_file(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[hair\nlength = 1")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(bad)
    with pytest.raises(SceneError, match="not found"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(SceneError, match="shipped scenes"):
        load_scene("no_such_scene")


STRETCH_SLACK = 1e-4  # over a scene's length_tolerance: float32 rounding of the bound
STRETCH_FREE = 1e-3  # a scene without the length projection (real hair stretches ~1e-6)
PENETRATION_TOL = 1e-4  # [m] deepest vertex below the collision surface (margin aside)
SAG_FRACTION = 0.5  # of the sag scale: how far the tips must at least move along the load


@pytest.mark.parametrize("path", sorted(SCENES_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_scene_one_second_is_physical(path) -> None:
    """Every shipped scene, as shipped (the head's 5,000 strands too), stepped for one
    simulated second: it stays finite, keeps its lengths, stays out of its body, and its
    hair moves under the scene's gravity and wind."""
    spec = load_scene(path.stem)
    sim = Simulation(spec)
    tip = sim.model.strand_offsets[1:] - 1
    tip_rest = sim.state.vertex_pos[tip].astype(np.float64)
    for _ in range(math.ceil(1.0 / sim.frame_dt - 1e-9)):
        sim.step_frame()
    assert sim.state.time == pytest.approx(1.0, abs=sim.frame_dt)
    assert np.isfinite(sim.state.vertex_pos).all() and np.isfinite(sim.state.vertex_vel).all()
    assert sim.stats.nonfinite_resets == 0 and sim.stats.runaway_resets == 0
    m = sim.measure()  # what `hairsim run --json` reports
    tol = spec.simulation.length_tolerance
    assert m["max_stretch"] <= (tol + STRETCH_SLACK if tol > 0 else STRETCH_FREE), m
    assert m["max_penetration"] <= PENETRATION_TOL, m

    # The load on hair at rest [N/m]: weight plus drag of the mean wind. Small-deflection
    # theory sags a horizontal cantilever by |load| L^4 / (8 EI), capped at L for large
    # deflection (L: the median strand length); the tips must on average move along the
    # load by a fair part of that.
    hair = spec.hair
    gravity, wind = np.asarray(spec.simulation.gravity), np.asarray(spec.wind.velocity)
    load = hair.mass_per_length * gravity + hair.drag * wind
    assert np.linalg.norm(load) > 0, "a shipped scene shows hair under gravity or wind"
    length = float(np.median(sim.model.strand_length))
    sag = length
    if hair.bend_stiffness > 0:
        sag = min(sag, float(np.linalg.norm(load)) * length**4 / (8 * hair.bend_stiffness))
    moved = (sim.state.vertex_pos[tip] - tip_rest) @ (load / np.linalg.norm(load))
    assert moved.mean() > SAG_FRACTION * sag, (moved.mean(), sag)


def test_import_sim_is_light() -> None:
    """`import sim` and the engine modules pull in no server, browser or recording code."""
    code = (
        "import sys, sim.simulation, sim.builder, sim.frame; "
        "bad = [m for m in ('zenoh', 'viser', 'mcap', 'server', 'web') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
