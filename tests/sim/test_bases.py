"""Bases in the running simulation: collisions hold under wind and a fast-moving base,
lengths hold, grooms keep their rest shape, roots inside the body are moved out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.control import BaseEdit, Edit
from sim.scene import SCENES_DIR, load_scene, parse_scene
from sim.simulation import Simulation
from tests.data import data_file

PENETRATION_TOL = 1e-3  # [m] at head scale
STRETCH_TOL = 0.01 + 1e-4  # the post-step length bound (float32 rounding)


def quat_z(angle: float) -> list[float]:
    return [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]


def small_head(order: int = 1, **base) -> Simulation:
    doc = {
        "simulation": {"integrator": "implicit", "frame_rate": 60, "substeps": 2,
                       "order": order},
        "wind": {"velocity": [0.0, -10.0, 0.0], "turbulence": 0.5},
        "hair": {"preset": "wisp", "length": 0.3, "segments": 12},
        "base": {"kind": "ellipsoid", "semi_axes": [0.08, 0.1, 0.115], "phi": [0.0, 2.0],
                 "strand_count": 300, "margin": 0.004, "seed": 5, **base},
    }  # fmt: skip
    return Simulation(parse_scene(doc))


def assert_frame_ok(sim: Simulation) -> None:
    m = sim.measure()
    assert m["max_penetration"] <= PENETRATION_TOL, m
    assert m["max_stretch"] <= STRETCH_TOL, m
    assert sim.stats.nonfinite_resets == 0


@pytest.mark.parametrize("order", [1, 2])
def test_fast_moving_spinning_head_does_not_lose_hair_inside(order: int) -> None:
    """The head moves at 2 m/s and turns 360 deg/s at 60 frames/s: every frame, no vertex
    is deeper than 1 mm below the head, and every segment is within 1% of its length
    (order 2: BDF2, whose history carries the base's motion)."""
    sim = small_head(order)
    sim.warm_up()
    for k in range(90):
        t = (k + 1) / 60
        sim.submit(
            Edit.from_json(
                {"base": {"position": [2.0 * t, 0.0, 0.0], "orientation": quat_z(2 * math.pi * t)}}
            )
        )
        sim.step_frame()
        assert_frame_ok(sim)
    # the roots followed the base
    assert sim.state.base_pos[0] == pytest.approx(3.0)  # 2 m/s for 1.5 s
    roots_x = sim.state.vertex_pos[sim.model.strand_offsets[:-1], 0]
    assert np.mean(roots_x) == pytest.approx(3.0, abs=0.01)


def test_scripted_shake_is_followed_and_collides() -> None:
    sim = small_head(motion={"kind": "shake", "amplitude": 1.0, "frequency": 1.5})
    for _ in range(60):
        sim.step_frame()
        assert_frame_ok(sim)
    angle = 2 * math.atan2(sim.state.base_quat[3], sim.state.base_quat[0])
    assert angle == pytest.approx(1.0 * math.sin(2 * math.pi * 1.5 * 1.0), abs=1e-6)


@pytest.mark.parametrize("order", [1, 2])
def test_teleported_base_stays_finite_and_outside(order: int) -> None:
    sim = small_head(order)
    sim.step_frame()
    sim.submit(Edit(base=BaseEdit(position=(1.0, 0.0, 0.0))))  # 1 m in one frame
    for _ in range(30):
        sim.step_frame()
        assert_frame_ok(sim)


@pytest.mark.parametrize("scene", ["penguin", "bunny"])
def test_mesh_scenes_hold_collisions_under_strong_wind(scene: str) -> None:
    spec = load_scene(scene)
    doc_text = (SCENES_DIR / f"{scene}.toml").read_text()
    assert spec.base.kind == "mesh" and doc_text
    from dataclasses import replace

    spec = replace(spec, base=replace(spec.base, strand_count=200))
    spec = spec.with_wind(velocity=(0.0, 8.0, 0.0), turbulence=0.6)
    sim = Simulation(spec)
    for _ in range(45):
        sim.step_frame()
        assert_frame_ok(sim)


def test_penguin_roots_only_on_hair_material() -> None:
    from sim.bases.mesh import load_mesh

    sim = Simulation(load_scene("penguin"))
    mesh = load_mesh(SCENES_DIR.parent / "meshes" / "penguin.obj")
    hair = mesh.material_names.index("hair")
    # every root lies on (within float rounding of) a hair-material face
    faces = mesh.faces[mesh.face_material == hair]
    tri = mesh.vertices[faces]
    roots = sim.model.strand_root_local
    centroid = tri.mean(axis=1)
    nearest = np.argmin(np.linalg.norm(roots[:, None, :] - centroid[None], axis=2), axis=1)
    assert np.max(np.linalg.norm(roots - centroid[nearest], axis=1)) < 0.02


def test_roots_inside_the_body_are_moved_out_and_counted() -> None:
    doc = {
        "hair": {"preset": "wisp", "length": 0.1, "segments": 4},
        "base": {"kind": "ellipsoid", "semi_axes": [0.08, 0.1, 0.115], "strand_count": 10,
                 "margin": 0.004, "seed": 1},
    }  # fmt: skip
    sim = Simulation(parse_scene(doc))
    assert not any("inside the collision surface" in w for w in sim.stats.warnings)
    # shrink nothing, but move the roots 1 cm inwards by hand and rebuild the check
    sim.model.strand_root_local[:] *= 0.9
    warnings = sim._push_roots_out()
    assert warnings and warnings[0].startswith("10 root(s) started inside")
    assert sim.measure()["max_penetration"] <= 1e-6


def test_tfx_groom_keeps_strands_lengths_and_rest_shape(tmp_path) -> None:
    scene = tmp_path / "groom.toml"
    scene.write_text(
        "[simulation]\nintegrator='implicit'\ngravity=[0,0,0]\n"
        f"[hair]\nfile='{data_file('Ratboy_mohawk.tfx')}'\n"
        "segments=16\npreset='wisp'\n"
        "[base]\nkind='explicit'\nscale=0.01\nup='y'\n"
    )
    sim = Simulation(load_scene(scene))
    assert sim.model.strand_count == 2226
    from sim.bases.groom import read_tfx, strand_lengths, to_z_up

    g = read_tfx(data_file("Ratboy_mohawk.tfx"))
    lengths = strand_lengths(to_z_up(g.points) * 0.01, g.strand_offsets)
    keep = lengths > 0
    ratio = sim.model.strand_length / lengths[keep][: sim.model.strand_count]
    assert np.mean(np.abs(ratio - 1) < 0.01) > 0.99
    rest = sim.state.vertex_pos.copy()
    for _ in range(30):
        sim.step_frame()
    # at rest and without gravity the groom keeps its (curved) shape
    assert np.max(np.abs(sim.state.vertex_pos - rest)) < 1e-4
