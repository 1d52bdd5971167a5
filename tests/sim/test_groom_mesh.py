"""A groom on a mesh base (#21): roots bound to their nearest triangle, the groom and the
mesh in one scale and up axis, and grooms that cannot be used refused by strand."""

from __future__ import annotations

import struct
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim.bases import build_base
from sim.bases.groom import Groom, read_tfx, resample_strands, to_z_up, write_hair
from sim.bases.mesh import load_mesh
from sim.control import quat_to_matrix
from sim.scene import SceneError, load_scene, parse_scene
from sim.simulation import Simulation
from tests.data import data_file
from tests.reference.mesh_ref import closest_distance_ref

BOUND_TOL = 0.5e-3  # [m] a bound root's distance to the mesh (#21's target)
RIDE_TOL = 1e-12  # [m] a float64 root against its binding carried by the base pose

# a closed cube 0.2 m across, its faces counter-clockwise seen from outside
CUBE_VERTICES = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.1, 0.1) for z in (-0.1, 0.1)])
CUBE_FACES = np.array(
    [
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
    ]
)  # fmt: skip


def _write_cube(path: Path) -> Path:
    lines = [f"v {x} {y} {z}" for x, y, z in CUBE_VERTICES]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in CUBE_FACES]
    path.write_text("\n".join(lines) + "\n")
    return path


def _cube_groom(counts: tuple[int, ...] = (5, 5, 5), off: float = 0.002) -> Groom:
    """Straight 5 cm strands of ``counts`` points out of the cube's top (+z) and side (+x)
    faces, roots ``off`` [m] outside them; float32-exact, as a .hair file holds them."""
    roots = np.array([[0.03, -0.02, 0.1 + off], [-0.05, 0.04, 0.1 + off], [0.1 + off, 0.02, 0.01]])
    normals = np.array([[0.0, 0, 1], [0, 0, 1], [1, 0, 0]])
    pts = np.concatenate(
        [
            r + np.linspace(0.0, 0.05, n)[:, None] * d
            for r, d, n in zip(roots, normals, counts, strict=True)
        ]
    )
    offsets = np.concatenate([[0], np.cumsum(counts)])
    return Groom(points=pts.astype(np.float32).astype(np.float64), strand_offsets=offsets)


def _scene(mesh: Path, groom: Path, extra: str = "", base: str = "") -> dict[str, Any]:
    text = (
        "[simulation]\ndtype='float64'\n"
        f"[hair]\nfile='{groom}'\nsegments=4\npreset='wisp'\n{extra}"
        f"[base]\nkind='mesh'\npath='{mesh}'\ncollision='bsp'\n{base}"
    )
    return tomllib.loads(text)


@pytest.fixture(scope="module")
def sintel() -> Simulation:
    return Simulation(load_scene("sintel"))


def test_sintel_roots_bound_onto_the_bust(sintel: Simulation) -> None:
    """The Sintel groom (cm, Y-up, exported a few mm off the scalp) on its bust: every root
    ends on the mesh, each moved by exactly its distance to it, its strand with it."""
    spec = sintel.spec
    mesh = load_mesh(spec.base.path, scale=0.01, up="y")
    groom = read_tfx(data_file("sintel_hair.tfx"))
    authored = to_z_up(groom.points * 0.01)
    first = groom.strand_offsets[:-1]
    off = closest_distance_ref(mesh.vertices, mesh.faces, authored[first])
    # the data: roots up to 9.3 mm (median 2.3 mm) off the scalp
    assert 9.0e-3 < off.max() < 9.5e-3 and 2.0e-3 < np.median(off) < 2.5e-3
    np.testing.assert_allclose(sintel.base.root_shift, off, atol=1e-9)
    bound = closest_distance_ref(mesh.vertices, mesh.faces, sintel.model.strand_root_local)
    assert bound.max() < BOUND_TOL and bound.max() < 1e-9
    # each strand moved rigidly with its root: the authored points (31 segments as in
    # the file, so resampling keeps them) plus the root's shift (the base's strands: the
    # builder then lifts vertices within the margin, tests/sim/test_sag_free.py)
    points, offsets = resample_strands(authored, groom.strand_offsets, spec.hair.segments)
    shift = sintel.base.strands[0] - points
    np.testing.assert_allclose(shift, np.repeat(shift[offsets[:-1]], 32, axis=0), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(shift[offsets[:-1]], axis=1), off, atol=1e-9)


def test_sintel_reports_root_shift_and_stays_on_the_bust(sintel: Simulation) -> None:
    """`run --json`'s root_shift_* and the warning name how far roots moved; through a
    second of gusts every root stays where its binding put it."""
    from server.cli.run import _run_stats

    stats = _run_stats(sintel, 1, wall=1.0, build_s=0.0)
    assert stats["root_shift_max"] == pytest.approx(9.25e-3, abs=5e-5)
    assert stats["root_shift_median"] == pytest.approx(2.26e-3, abs=5e-5)
    assert any("228 groom roots moved onto the mesh" in w for w in sintel.stats.warnings)
    first = sintel.model.strand_offsets[:-1]
    for _ in range(60):
        sintel.step_frame()
    assert np.isfinite(sintel.state.vertex_pos).all()
    # float32 positions of roots that sit at the bound points (the base does not move)
    np.testing.assert_allclose(
        sintel.state.vertex_pos[first], sintel.model.strand_root_local, atol=1e-7
    )


def test_root_rides_a_moving_mesh_base_by_its_binding(tmp_path: Path) -> None:
    """A nodding cube: each root is where its triangle and barycentric coordinates put it,
    carried by the base pose, frame after frame."""
    groom = tmp_path / "g.hair"
    write_hair(groom, _cube_groom())
    doc = _scene(
        _write_cube(tmp_path / "cube.obj"),
        groom,
        base="[base.motion]\nkind='nod'\namplitude=0.5\nfrequency=1.0\n",
    )
    sim = Simulation(parse_scene(doc))
    binding = sim.base.root_binding
    assert binding is not None
    # bound on the collision surface itself: none is moved again before the run
    assert not any("inside the collision surface" in w for w in sim.stats.warnings)
    corners = sim.base.surface_vertices[sim.base.surface_faces[binding.face_index]]
    local = np.einsum("sk,skj->sj", binding.barycentric, corners)
    first = sim.model.strand_offsets[:-1]
    turned = 0.0
    for _ in range(30):
        sim.step_frame()
        R = quat_to_matrix(sim.state.base_quat)
        turned = max(turned, float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        expected = local @ R.T + sim.state.base_pos
        assert np.abs(sim.state.vertex_pos[first] - expected).max() < RIDE_TOL
    assert turned > 0.3  # [rad]: the base really turned
    # the roots sat 2 mm off the faces: the binding is on them (top face z = 0.1, side x = 0.1)
    np.testing.assert_allclose(local[:, 2][:2], 0.1, atol=1e-15)
    np.testing.assert_allclose(local[2, 0], 0.1, atol=1e-15)
    np.testing.assert_allclose(sim.base.root_shift, 0.002, atol=1e-8)


def test_one_scale_and_up_for_mesh_and_groom(tmp_path: Path) -> None:
    """A Y-up centimetre cube and its groom load with scale = 0.01, up = "y" as the
    Z-up metre pair does."""
    groom = _cube_groom()
    metre = tmp_path / "m.hair"
    write_hair(metre, groom)
    yup_cm = tmp_path / "cm.hair"
    # Z-up -> Y-up is the inverse of to_z_up: (x, y, z) -> (x, z, -y)
    p = groom.points * 100.0
    write_hair(yup_cm, Groom(np.stack([p[:, 0], p[:, 2], -p[:, 1]], 1), groom.strand_offsets))
    cube_cm = tmp_path / "cm.obj"
    yup = CUBE_VERTICES[:, [0, 2, 1]] * [1.0, 1.0, -1.0] * 100.0
    cube_cm.write_text(
        "".join(f"v {x} {y} {z}\n" for x, y, z in yup)
        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in CUBE_FACES)
    )
    want = Simulation(parse_scene(_scene(_write_cube(tmp_path / "m.obj"), metre)))
    got = Simulation(parse_scene(_scene(cube_cm, yup_cm, base="scale = 0.01\nup = 'y'\n")))
    np.testing.assert_allclose(got.model.vertex_rest_local, want.model.vertex_rest_local, atol=1e-7)
    np.testing.assert_allclose(got.base.surface_vertices, want.base.surface_vertices, atol=1e-12)


@pytest.mark.parametrize("segments_array", [True, False])
def test_hair_with_and_without_segments_array_load_alike(
    tmp_path: Path, segments_array: bool
) -> None:
    """A .hair groom with a per-strand segments array and one with the header's default
    count give the same strands on the mesh."""
    groom = tmp_path / "g.hair"
    write_hair(groom, _cube_groom(), segments_array=segments_array)
    flags = struct.unpack_from("<I", groom.read_bytes(), 12)[0]
    assert bool(flags & 1) == segments_array
    sim = Simulation(parse_scene(_scene(_write_cube(tmp_path / "cube.obj"), groom)))
    want = _cube_groom().points
    want[:10, 2] -= 0.002  # the top face's roots moved onto it with their strands
    want[10:, 0] -= 0.002
    np.testing.assert_allclose(sim.model.vertex_rest_local, want, atol=1e-8)


def test_variable_segment_counts_resample_to_the_scene(tmp_path: Path) -> None:
    """Strands of 3, 6 and 9 points (a segments array) each become hair.segments = 4
    segments, keeping their lengths."""
    path = tmp_path / "v.hair"
    write_hair(path, _cube_groom(counts=(3, 6, 9)))
    assert struct.unpack_from("<I", path.read_bytes(), 12)[0] & 1  # a segments array
    sim = Simulation(parse_scene(_scene(_write_cube(tmp_path / "cube.obj"), path)))
    np.testing.assert_array_equal(sim.model.strand_offsets, [0, 5, 10, 15])
    np.testing.assert_allclose(sim.model.strand_length, 0.05, rtol=1e-6)


def test_groom_far_from_the_mesh_is_refused(tmp_path: Path) -> None:
    """A groom exported in centimetres on a mesh in metres: refused with how far, and a
    hint about scale and up."""
    groom = _cube_groom()
    path = tmp_path / "cm.hair"
    write_hair(path, Groom(groom.points * 100.0, groom.strand_offsets))
    spec = parse_scene(_scene(_write_cube(tmp_path / "cube.obj"), path))
    with pytest.raises(SceneError) as info:
        build_base(spec.base, spec.hair)
    text = str(info.value)
    assert text.startswith("hair.file: 3 of 3 roots lie farther from the mesh than their strand")
    # the farthest: strand 1's root at (-5, 4, 10.2) m, from the cube's corner (-0.1, 0.1, 0.1)
    far = float(np.linalg.norm([4.9, 3.9, 10.1]))
    assert f"strand 1 is {far:.3g} m off it and 5 m long" in text
    assert "[base] scale" in text and "up ('y' or 'z')" in text


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("nan", r"point 2 of strand 1 \(byte \d+\) is not finite"),
        ("zero_length", r"strand 2 has zero length: 5 point\(s\), all at \[0\.10"),
        ("one_point", r"strand 1 has zero length: 1 point\(s\), all at"),
        (
            "too_many_segments",
            r"strand 2 \(5 segments\) needs points 10\.\.15, past the last point 14",
        ),
        ("too_few_segments", r"1 points are left over after strand 2, the last"),
    ],
)
def test_bad_groom_refused_with_the_strand_index(tmp_path: Path, case: str, match: str) -> None:
    """A .hair groom with a NaN point, a strand of zero length or of one point, or a
    segment count that disagrees with its points: refused, naming the strand."""
    pts, offsets = _cube_groom().points, np.array([0, 5, 10, 15])
    if case == "zero_length":
        pts[10:15] = pts[10]
    elif case == "one_point":
        pts, offsets = np.delete(pts, np.s_[6:10], axis=0), np.array([0, 5, 6, 11])
    path = tmp_path / "g.hair"
    write_hair(path, Groom(pts, offsets), segments_array=True)
    raw = bytearray(path.read_bytes())
    if case == "nan":  # point 7: strand 1's third, after the 3 segment counts
        struct.pack_into("<f", raw, 128 + 2 * 3 + 12 * 7, float("nan"))
    elif case.startswith("too_"):  # strand 2's count of 4 segments, one more or less
        struct.pack_into("<H", raw, 128 + 2 * 2, 5 if case == "too_many_segments" else 3)
    path.write_bytes(bytes(raw))
    spec = parse_scene(_scene(_write_cube(tmp_path / "cube.obj"), path))
    with pytest.raises(SceneError, match=r"^hair\.file: .*g\.hair: .*" + match):
        build_base(spec.base, spec.hair)


@pytest.mark.parametrize(
    ("hair", "base", "match"),
    [
        ("file_scale = 0.01\n", "", r"hair\.file_scale: replaced by \[base\] scale and up"),
        ("file_up = 'y'\n", "", r"hair\.file_up: replaced by \[base\] scale and up"),
        ("", "strand_count = 10\n", r"base\.strand_count: the groom \(hair\.file\) gives"),
        ("", "hair_materials = ['a']\n", r"base\.hair_materials: the groom \(hair\.file\)"),
        ("", "up = 'x'\n", r"base\.up: unknown value 'x'; expected one of 'y', 'z'"),
    ],
)
def test_groom_scene_keys(tmp_path: Path, hair: str, base: str, match: str) -> None:
    groom = tmp_path / "g.hair"
    write_hair(groom, _cube_groom())
    with pytest.raises(SceneError, match=match):
        parse_scene(_scene(_write_cube(tmp_path / "cube.obj"), groom, extra=hair, base=base))


def test_explicit_base_takes_scale_and_up_only_with_a_groom() -> None:
    doc = {"base": {"kind": "explicit", "roots": [[0, 0, 0]], "scale": 0.01}}
    with pytest.raises(SceneError, match=r"base\.scale: an explicit base takes it only with"):
        parse_scene(doc)
