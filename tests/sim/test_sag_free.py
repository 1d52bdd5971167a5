"""Sag-free rest (sim/sagfree.py): a groom's authored shape held under gravity, on real
grooms, against the analytic statics of a straight strand; docs/ACCURACY.md, "Sag-free
rest" has the full figures (bench/bench_sag_free.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.bases.groom import Groom, write_hair
from sim.control import Edit
from sim.scene import SceneError, load_scene, parse_scene
from sim.simulation import Simulation
from tests.data import data_file
from tests.reference.elastica import cantilever_tip


def _tips(sim: Simulation) -> np.ndarray:
    return sim.state.vertex_pos[sim.model.strand_offsets[1:] - 1].astype(np.float64)


def _tip_displacement(sim: Simulation, seconds: float) -> np.ndarray:
    start = _tips(sim)
    for _ in range(round(seconds / sim.frame_dt)):
        sim.step_frame()
    return np.linalg.norm(_tips(sim) - start, axis=1) / sim.model.strand_length


def _straight_groom(tmp_path, angle: float) -> str:
    """One 10 cm strand of 16 segments leaving its root at ``angle`` above horizontal
    (pointing up at 0.6 rad the held wisp still moves 5 % of L in 3 s: it carries its
    weight in compression, an equilibrium the dynamics leave; not asserted)."""
    s = np.linspace(0.0, 0.1, 17)[:, None]
    points = s * np.array([math.cos(angle), 0.0, math.sin(angle)])
    path = tmp_path / "one.hair"
    write_hair(path, Groom(points=points, strand_offsets=np.array([0, 17])))
    return str(path)


def _one_strand(path: str, rest: str) -> Simulation:
    doc = {
        "simulation": {"integrator": "implicit", "dtype": "float64"},
        "hair": {"file": path, "segments": 16, "preset": "wisp", "damping": 3.0, "rest": rest},
        "base": {"kind": "explicit"},
    }  # fmt: skip
    return Simulation(parse_scene(doc))


@pytest.mark.parametrize("angle", [0.0, -0.6])
def test_a_straight_strand_is_held_where_as_authored_it_sags(tmp_path, angle: float) -> None:
    """A clamped straight wisp, 10 cm (Gamma = w L^3 / EI = 12.3): as authored it sags to
    the elastica (horizontal: the reference's tip); with its sag-free rest it stays put,
    the solve balancing every vertex's weight."""
    path = _straight_groom(tmp_path, angle)
    sagged = _tip_displacement(_one_strand(path, "as_authored"), 3.0)[0]
    if angle == 0.0:
        x, z = cantilever_tip(5e-4 * 9.81 * 0.1**3 / 4e-7)
        assert sagged == pytest.approx(math.hypot(1.0 - x, z), rel=0.05)
    assert sagged > 0.1
    sim = _one_strand(path, "sag_free")
    fit = sim.base.rest_fit
    assert fit is not None and fit.held.all() and fit.residual.max() < 1e-3
    assert _tip_displacement(sim, 3.0)[0] < 1e-3 * sagged


def test_the_mohawk_keeps_its_shape() -> None:
    """Ratboy's mohawk with the wisp preset: as authored its median tip falls 55 % of the
    strand length in 3 s; sag-free it stays within 1 % (target), the long strands that no
    bounded rest can hold counted and warned about."""
    doc = {
        "simulation": {"integrator": "implicit"},
        "hair": {"file": str(data_file("Ratboy_mohawk.tfx")), "segments": 16, "preset": "wisp",
                 "damping": 3.0},
        "base": {"kind": "explicit", "scale": 0.01, "up": "y"},
    }  # fmt: skip
    spec = parse_scene(doc)
    assert spec.hair.rest == "sag_free"  # a groom's default
    sim = Simulation(spec)
    fit = sim.base.rest_fit
    not_held = int((~fit.held).sum())
    assert 0 < not_held < len(fit.held) / 2
    assert any(f"{not_held} of 2226 strands cannot be held" in w for w in sim.stats.warnings)
    assert np.median(fit.residual) < 1e-2
    d = _tip_displacement(sim, 3.0)
    assert np.median(d) < 0.01
    assert np.median(d[fit.held]) < 0.005
    authored = dataclasses.replace(spec, hair=dataclasses.replace(spec.hair, rest="as_authored"))
    assert np.median(_tip_displacement(Simulation(authored), 3.0)) > 0.4


def test_sintel_rests_on_her_bust_as_groomed() -> None:
    """Sintel without wind, 3 s: median tip displacement <= 1 % and 90th percentile <= 3 %
    of strand length (as authored: 12 % and 25 %; the solve's time at load is
    bench.bench_sag_free's)."""
    spec = load_scene("sintel")
    calm = dataclasses.replace(spec.wind, velocity=(0.0, 0.0, 0.0), turbulence=0.0)
    sim = Simulation(dataclasses.replace(spec, wind=calm))
    fit = sim.base.rest_fit
    assert fit is not None
    assert (~fit.held).sum() <= 10
    d = _tip_displacement(sim, 3.0)
    assert np.median(d) <= 0.01 and np.percentile(d, 90) <= 0.03
    assert sim.measure()["max_stretch"] <= 0.0101  # the rest lengths stay within bounds


def test_groom_vertices_start_where_the_collider_leaves_them() -> None:
    """Sintel's groom lies on the scalp and a little into it: the builder pushes the
    vertices inside the bust out as its collider would (to the margin), and says how many
    and how far, so that the collider moves nothing of the rest shape."""
    sim = Simulation(load_scene("sintel"))
    m, collider = sim.model, sim.base.collider
    pos = m.vertex_rest_local.astype(m.dtype)
    depth, count = np.zeros(1), np.zeros(1, dtype=np.int64)
    collider.collide(pos, m.vertex_inv_mass, np.array([0, len(pos)]), np.eye(3), np.zeros(3),
                     depth, count)  # fmt: skip
    assert count[0] == 0
    _, signed = collider.surface.closest(m.vertex_rest_local)
    free = m.vertex_inv_mass > 0
    assert signed[free].min() > 0.0  # nothing inside the bust
    moved = np.linalg.norm(m.vertex_rest_local - sim.base.strands[0], axis=1)
    pushed = next(w for w in sim.stats.warnings if "groom vertices inside the collision" in w)
    assert pushed.startswith(f"hair.file: {int((moved > 0).sum())} groom vertices")


def test_a_hair_edit_solves_the_rest_again_only_when_it_changes_it() -> None:
    """Colour, damping and drag do not enter the solve: a rebuild for them keeps the fit
    (the view's slider does not stall on a re-solve); a stiffness edit solves it again,
    and the groom still rests as groomed."""
    spec = load_scene("sintel")
    calm = dataclasses.replace(spec.wind, velocity=(0.0, 0.0, 0.0), turbulence=0.0)
    sim = Simulation(dataclasses.replace(spec, wind=calm))
    fit = sim.base.rest_fit
    warnings = list(sim.base.warnings)
    for hair in ({"color": [0.2, 0.2, 0.2]}, {"damping": 1.0}, {"drag": 0.003}):
        sim.submit(Edit.from_json({"hair": hair}))
        sim.step_frame()
        assert sim.base.rest_fit is fit, hair
    sim.submit(Edit.from_json({"hair": {"bend_stiffness": 8e-7}}))
    sim.step_frame()
    stiffer = sim.base.rest_fit
    assert stiffer is not fit
    # twice the stiffness holds the same weight with half the bend
    held = np.linalg.norm(fit.delta, axis=1) > 1e-3
    ratio = np.linalg.norm(stiffer.delta[held], axis=1) / np.linalg.norm(fit.delta[held], axis=1)
    assert np.median(ratio) == pytest.approx(0.5, abs=0.05)
    assert sim.base.warnings[: len(warnings)] == warnings
    assert np.median(_tip_displacement(sim, 2.0)) <= 0.01


def test_rest_is_a_grooms_key(tmp_path) -> None:
    doc = {"hair": {"rest": "sag_free"}, "base": {"kind": "explicit", "roots": [[0, 0, 0]]}}
    with pytest.raises(SceneError, match=r"hair\.rest: is a groom's"):
        parse_scene(doc)
    path = _straight_groom(tmp_path, 0.0)
    doc = {"hair": {"file": path, "rest": "saggy"}, "base": {"kind": "explicit"}}
    with pytest.raises(SceneError, match=r"hair\.rest: unknown value 'saggy'"):
        parse_scene(doc)
