"""Follower strands (#23): the kernel against its NumPy twin, the same bits for any
partition or thread count, a follower with no offset is its guide, followers stay out of
the head, the penguin and Sintel's bust, and bad counts are refused with the numbers."""

from __future__ import annotations

from dataclasses import replace

import numba
import numpy as np
import pytest

from sim.builder import root_frames
from sim.control import quat_to_matrix
from sim.followers import (
    FOLLOWER_VERTEX_BUDGET,
    Followers,
    bind_followers,
    interpolate_followers,
)
from sim.model import partition_strands
from sim.scene import SceneError, SceneSpec, load_scene, parse_scene
from sim.simulation import Simulation
from tests.reference.followers_ref import interpolate_followers_ref

TWIN_TOL = 1e-12  # [m] kernel against twin, float64 (0.2 m strands: rounding only)
DEPTH_LIMIT = 1e-3  # [m] #23: no follower vertex deeper inside the collider than this


def _random_guides(seed: int, strands: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wavy guides of 3..14 vertices, 1 cm segments: (positions, offsets, root frames)."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(3, 15, strands)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    pos = []
    dirs = rng.normal(size=(strands, 3))
    for s, n in enumerate(counts):
        steps = dirs[s] / np.linalg.norm(dirs[s]) + 0.6 * rng.normal(size=(n - 1, 3))
        steps = 0.01 * steps / np.linalg.norm(steps, axis=1, keepdims=True)
        pos.append(np.vstack([rng.normal(size=3) * 0.1, steps]).cumsum(axis=0))
    return np.vstack(pos), offsets, root_frames(dirs)


def _binding(seed: int, per_guide: int, partitions: int):
    pos, offsets, frames = _random_guides(seed)
    S = len(offsets) - 1
    return pos, offsets, bind_followers(
        per_guide=per_guide, clump=0.4, noise=0.003, seed=seed, strand_offsets=offsets,
        partition_strand_offsets=partition_strands(offsets, partitions),
        root_local=pos[offsets[:-1]], root_frame=frames, strand_length=np.full(S, 0.1),
        snap=None, dtype=np.dtype(np.float64),
    )  # fmt: skip


def _run_kernel(pos, offsets, binding, rot, partitions: int, dtype=np.float64) -> np.ndarray:
    b = binding
    pso = partition_strands(offsets, partitions)
    out = np.zeros((b.vertex_count, 3), dtype=dtype)
    scratch = np.zeros((partitions, int(np.diff(offsets).max()), 12))
    interpolate_followers(
        pos, offsets, pso, b.guide_frame, rot, b.guide_follower_offsets, b.strand_offsets,
        b.root_offset, b.tip_offset, scratch, out,
    )  # fmt: skip
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_matches_twin(seed: int) -> None:
    pos, offsets, b = _binding(seed, 5, 4)
    rot = quat_to_matrix(np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2]))
    got = _run_kernel(pos, offsets, b, rot, 4)
    want = interpolate_followers_ref(
        pos, offsets, b.guide_frame, rot, b.guide_follower_offsets, b.root_offset, b.tip_offset
    )
    assert np.abs(got - want).max() < TWIN_TOL
    # the root is where the binding put it: the guide root plus its offset, exactly
    roots = got[b.strand_offsets[:-1]]
    assert np.abs(roots - (pos[offsets[:-1]][b.guide] + (
        np.einsum("fk,fkj->fj", b.root_offset, b.guide_frame[b.guide]) @ rot.T
    ))).max() < TWIN_TOL  # fmt: skip
    # clumping: tips are drawn toward the guide (the offset shrinks by 0.4 but the noise)
    tips = got[b.strand_offsets[1:] - 1]
    guide_tips = pos[offsets[1:] - 1][b.guide]
    lateral = np.linalg.norm(b.root_offset[:, 1:], axis=1)
    assert np.all(np.linalg.norm(tips - guide_tips, axis=1) <= 0.6 * lateral + 0.003 + 1e-12)


def test_same_bits_for_any_partition_and_thread_count() -> None:
    pos, offsets, b = _binding(3, 7, 8)
    pos32 = pos.astype(np.float32)
    rot = quat_to_matrix(np.array([0.8, 0.0, 0.6, 0.0]))
    first = _run_kernel(pos32, offsets, b, rot, 8, np.float32)
    threads = numba.get_num_threads()
    try:
        for partitions in (1, 3, 8):
            for n in {1, min(2, numba.config.NUMBA_NUM_THREADS)}:
                numba.set_num_threads(n)
                got = _run_kernel(pos32, offsets, b, rot, partitions, np.float32)
                assert got.tobytes() == first.tobytes()
    finally:
        numba.set_num_threads(threads)


def test_follower_without_offset_is_its_guide() -> None:
    """Zero offsets and no variation: every follower is its guide, bit for bit."""
    pos, offsets, b = _binding(4, 3, 2)
    b = replace(b, root_offset=np.zeros_like(b.root_offset), tip_offset=np.zeros_like(b.tip_offset))
    pos32 = pos.astype(np.float32)
    got = _run_kernel(pos32, offsets, b, np.eye(3), 2, np.float32)
    for f, g in enumerate(b.guide):
        mine = got[b.strand_offsets[f] : b.strand_offsets[f + 1]]
        assert mine.tobytes() == pos32[offsets[g] : offsets[g + 1]].tobytes()


def _small(name: str, followers: int, strands: int | None = None, **base) -> SceneSpec:
    spec = load_scene(name).with_hair(followers=followers, follower_clump=0.3,
                                      follower_noise=0.002)  # fmt: skip
    if strands is not None:
        base["strand_count"] = strands
    return replace(spec, base=replace(spec.base, **base))


def test_followers_leave_the_guides_and_the_frame_alone() -> None:
    """The frame carries the guides alone, the same bits with and without followers."""
    with_f = Simulation(_small("head", 4, 200))
    without = Simulation(_small("head", 0, 200))
    assert with_f.followers is not None and without.followers is None
    b = with_f.followers.binding
    assert b.follower_count == 800 and b.vertex_count == 800 * 25
    for _ in range(10):
        a, c = with_f.step_frame(), without.step_frame()
        assert with_f.follower_pos is not None  # asked each frame: the guides are the same
    assert a.positions.shape == c.positions.shape
    assert a.positions.tobytes() == c.positions.tobytes()
    # computed once an instant: asked again, the same array, not recomputed
    seconds = with_f.stats.follower_seconds
    with_f.stats.follower_seconds = -1.0
    assert with_f.follower_pos is with_f.followers.positions
    assert with_f.stats.follower_seconds == -1.0
    with_f.stats.follower_seconds = seconds
    with_f.reset()  # a new instant: computed again, for the rest shape
    assert with_f.follower_pos is not None and with_f.stats.follower_seconds >= 0.0
    # the stage ran: each follower root sits at its own root on the head
    R = quat_to_matrix(with_f.state.base_quat)
    roots = with_f.follower_pos[b.strand_offsets[:-1]]
    want = b.root_local @ R.T + with_f.state.base_pos
    assert np.abs(roots - want).max() < 1e-6


@pytest.mark.parametrize(
    ("name", "followers", "strands", "seconds"),
    [("head", 4, 400, 2.0), ("penguin", 4, None, 2.0), ("sintel", 4, None, 2.0)],
)
def test_no_follower_vertex_inside_the_collider(
    name: str, followers: int, strands: int | None, seconds: float
) -> None:
    """After seconds of gusts (and the penguin's nod), no follower vertex is deeper than
    1 mm below the collision surface (against the mesh itself for meshes); without the
    push-out some would be (the push did work)."""
    sim = Simulation(_small(name, followers, strands))
    spec = sim.spec
    frames = round(seconds / sim.frame_dt)
    deepest = 0.0
    pushed = 0
    for i in range(frames):
        sim.step_frame()
        assert sim.followers is not None and sim.follower_pos is not None  # stage 5 runs
        pushed += int(sim.followers.push_count.sum())
        if i % 10 == 9:
            deepest = max(deepest, sim.measure()["follower_max_penetration"])
    deepest = max(deepest, sim.measure()["follower_max_penetration"])
    assert spec.wind.velocity != (0.0, 0.0, 0.0)
    assert deepest <= DEPTH_LIMIT, f"{name}: a follower vertex {deepest * 1e3:.3g} mm inside"
    assert pushed > 0


def test_vertex_budget_refused_with_the_numbers() -> None:
    spec = _small("head", 40, 5000)
    with pytest.raises(SceneError) as err:
        Simulation(spec)
    text = str(err.value)
    assert "hair.followers: 40 followers per guide x 5000 guides (125000 guide vertices)" in text
    assert f"5,000,000 follower vertices, over the budget of {FOLLOWER_VERTEX_BUDGET:,}" in text
    assert f"at most {FOLLOWER_VERTEX_BUDGET // 125000} per guide" in text


@pytest.mark.parametrize(
    ("hair", "match"),
    [
        ({"followers": -1}, r"hair.followers: must be in \[0, 256\], got -1"),
        ({"followers": 2.5}, r"hair.followers: expected an integer, got 2.5"),
        ({"follower_clump": 1.5}, r"hair.follower_clump: must be <= 1, got 1.5"),
        ({"follower_noise": -0.1}, r"hair.follower_noise: must be >= 0, got -0.1"),
    ],
)
def test_bad_follower_keys_name_the_key(hair: dict, match: str) -> None:
    with pytest.raises(SceneError, match=match):
        parse_scene({"hair": hair})


def test_explicit_base_without_groom_has_no_surface_for_followers() -> None:
    base = {"kind": "explicit", "roots": [[0.0, 0.0, 0.0]], "directions": [[1.0, 0.0, 0.0]]}
    spec = parse_scene({"hair": {"followers": 2}, "base": base})
    with pytest.raises(SceneError, match=r"hair\.followers: 2 asked for on an explicit base"):
        Simulation(spec)


def test_followers_class_reuses_its_arrays() -> None:
    """`Followers.compute` writes into the same array each frame (no allocation)."""
    pos, offsets, b = _binding(5, 2, 2)
    f = Followers(b, offsets, partition_strands(offsets, 2), None, np.dtype(np.float32))
    out1 = f.compute(pos.astype(np.float32), np.zeros(3), np.array([1.0, 0, 0, 0]))
    out2 = f.compute(pos.astype(np.float32) + 0.01, np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert out1 is out2
    np.testing.assert_allclose(out2[b.strand_offsets[:-1]], (
        pos[offsets[:-1]][b.guide] + 0.01 + np.einsum("fk,fkj->fj", b.root_offset,
                                                      b.guide_frame[b.guide])
    ), atol=1e-6)  # fmt: skip
