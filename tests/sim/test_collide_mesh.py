"""Mesh collision: BSP tree and signed-distance grid against trimesh and NumPy twins.

The collision mesh is bunny.obj scaled to head size (about 0.2 m across). Test points
lie near its surface (surface samples moved along the normal by N(0, 4 mm)).

Stated tolerances (measured values in brackets, seed fixed):
- BSP classification vs trimesh ``contains``: disagreement only within 1e-6 m of the
  surface, and on < 0.5 % of points [0].
- BSP ray exit vs trimesh ray casting: 1e-9 m.
- collide_bsp: no pushed point inside; push distance >= exact closest distance +
  margin (it is a ray exit); excess over it <= 25 % of the depth for 95 % of points
  [12 %] and <= 100 % for all [35 %], median <= 5 % [2.3 %].
- collide_sdf (64 nodes across, margin = spacing / 2): no pushed point inside; exact
  signed distance after the push within 0.4 spacing of the margin [-0.35 .. 0.24],
  98 % within 0.15 spacing.
- Twins: classification identical; push-out positions 1e-9 m.
- Early-out grid: never skips a point the tree or its twin puts inside, and a walk
  from a cell's node ends in the leaf (and parent) the walk from the root ends in (all
  of 37,000 points near, on and far from the surface, and at cell corners); it skips
  > 95 % of the outside points in a box 3 cm larger than the body [99.0 %]; collision
  with it equals collision without it bit for bit.
- collide_constrain_bsp's one-pass sweep holds both constraints, corrects the velocity
  and flags the non-finite strand, for any partitions (float32 and float64); it leaves
  fewer vertices inside than whole-strand rounds [56 against 61], the deepest under half
  as deep [1.31 against 3.66 mm; 3.11 mm before its contact knew the segment].
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from sim.bases.mesh import load_mesh
from sim.kernels.bsp import (
    BSP_EMPTY,
    BSP_EPS,
    BSP_MAX_DEPTH,
    BSP_SOLID,
    bsp_cell_node,
    bsp_classify_point,
    bsp_classify_points,
    bsp_push_directions,
    bsp_ray_exit,
    build_bsp_tree,
    collide_bsp,
    collide_constrain_bsp,
)
from sim.kernels.sdf import (
    build_or_load_sdf_grid,
    build_sdf_grid,
    collide_sdf,
    load_sdf_grid,
    save_sdf_grid,
    sdf_sample,
)
from tests.data import data_file
from tests.reference.mesh_ref import (
    bsp_classify_ref,
    closest_distance_ref,
    collide_bsp_ref,
    collide_sdf_ref,
    ray_exit_ref,
    sdf_sample_ref,
)
from tests.reference.rounds import constrain_lengths

BUNNY = data_file("bunny.obj")

SCALE = 0.13  # bunny.obj is about 1.55 wide: this makes it about 0.2 m
MARGIN = 1e-3  # [m]
IDENTITY = np.eye(3)
ZERO = np.zeros(3)


@pytest.fixture(scope="module")
def bunny():
    return load_mesh(BUNNY, scale=SCALE)


@pytest.fixture(scope="module")
def tri_bunny(bunny):
    return trimesh.Trimesh(bunny.vertices, bunny.faces, process=False)


@pytest.fixture(scope="module")
def tree(bunny):
    return build_bsp_tree(bunny.vertices, bunny.faces)


@pytest.fixture(scope="module")
def grid(bunny, tree):
    return build_sdf_grid(bunny, resolution=64, pad=0.01, bsp=tree)


@pytest.fixture(scope="module")
def near_points(tri_bunny):
    rng = np.random.default_rng(0)
    p, face = trimesh.sample.sample_surface(tri_bunny, 3000, seed=1)
    return p + tri_bunny.face_normals[face] * rng.normal(0.0, 0.004, size=(len(p), 1))


def _tree_args(tree):
    return tree.node_plane, tree.node_front, tree.node_back


def _cell_args(tree):
    return tree.cell_origin, tree.cell_inv_size, tree.cell_node


def _classify(tree, points):
    out = np.empty(len(points), dtype=bool)
    bsp_classify_points(*_tree_args(tree), np.ascontiguousarray(points, dtype=np.float64), out)
    return out


def _offsets(n, partitions):
    return np.linspace(0, n, partitions + 1).astype(np.int64)


def _collide_bsp(
    tree, points, *, partitions=8, rot=IDENTITY, pos=ZERO, inv_mass=None, directions=None
):
    x = points.copy()
    inv_mass = np.ones(len(x)) if inv_mass is None else inv_mass
    directions = bsp_push_directions(14) if directions is None else directions
    depth = np.zeros(partitions)
    count = np.zeros(partitions, dtype=np.int64)
    collide_bsp(
        x,
        inv_mass,
        _offsets(len(x), partitions),
        rot,
        pos,
        *_tree_args(tree),
        *_cell_args(tree),
        directions,
        MARGIN,
        depth,
        count,
    )
    return x, depth, count


def _collide_sdf(grid, points, margin, *, partitions=8, rot=IDENTITY, pos=ZERO, inv_mass=None):
    x = points.copy()
    inv_mass = np.ones(len(x)) if inv_mass is None else inv_mass
    depth = np.zeros(partitions)
    count = np.zeros(partitions, dtype=np.int64)
    collide_sdf(
        x,
        inv_mass,
        _offsets(len(x), partitions),
        rot,
        pos,
        grid.origin,
        grid.spacing,
        grid.values,
        margin,
        depth,
        count,
    )
    return x, depth, count


def _random_pose(seed):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q, rng.normal(0.0, 0.5, size=3)


# ---------------------------------------------------------------- BSP tree


def test_bsp_tree_layout(tree):
    n = tree.node_count
    assert n > 1000 and 0 < tree.depth < BSP_MAX_DEPTH
    assert tree.node_plane.shape == (n, 4) and tree.node_plane.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(tree.node_plane[:, :3], axis=1), 1.0)
    for child in (tree.node_front, tree.node_back):
        assert child.dtype == np.int64
        assert np.all((child == BSP_EMPTY) | (child == BSP_SOLID) | ((child > 0) & (child < n)))
    # every node but the root has exactly one parent
    children = np.concatenate([tree.node_front, tree.node_back])
    children = children[children >= 0]
    assert len(children) == n - 1 and len(np.unique(children)) == n - 1


def test_bsp_classify_agrees_with_trimesh(bunny, tree, tri_bunny, near_points):
    rng = np.random.default_rng(5)
    lo, hi = bunny.bounds
    # trimesh's contains costs ~1 ms per point here (no embree): 2100 points.
    box = rng.uniform(lo - 0.02, hi + 0.02, size=(1500, 3))
    points = np.concatenate([box, near_points[:600]])
    inside = _classify(tree, points)
    expected = tri_bunny.contains(points)
    assert 0.1 < inside[:1500].mean() < 0.9  # the box test is not trivial
    wrong = np.flatnonzero(inside != expected)
    assert len(wrong) < 0.005 * len(points)
    if len(wrong):
        near = closest_distance_ref(bunny.vertices, bunny.faces, points[wrong])
        assert near.max() < 1e-6, near
    # the scalar kernel agrees with the batch kernel
    for p, b in zip(points[:50], inside[:50], strict=True):
        assert bsp_classify_point(*_tree_args(tree), p[0], p[1], p[2]) == b


def test_bsp_classify_matches_twin(tree, near_points):
    inside, _ = bsp_classify_ref(tree, near_points)
    np.testing.assert_array_equal(_classify(tree, near_points), inside)


def test_bsp_ray_exit_matches_trimesh_ray_cast(bunny, tree, tri_bunny, near_points):
    rng = np.random.default_rng(11)
    origins = near_points[_classify(tree, near_points)][:200]
    dirs = rng.normal(size=(len(origins), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t = np.array(
        [bsp_ray_exit(*_tree_args(tree), o, d, 10.0) for o, d in zip(origins, dirs, strict=True)]
    )
    loc, ray, _ = tri_bunny.ray.intersects_location(origins, dirs, multiple_hits=True)
    first = np.full(len(origins), np.inf)
    np.minimum.at(first, ray, np.einsum("ij,ij->i", loc - origins[ray], dirs[ray]))
    np.testing.assert_allclose(t, first, rtol=0, atol=1e-9)
    # the triangle-crossing twin gives the same first exit
    for k in range(20):
        np.testing.assert_allclose(
            t[k], ray_exit_ref(bunny.vertices, bunny.faces, origins[k], dirs[k])[0], atol=1e-9
        )
    # from outside the exit is immediate; a short ray that stays inside returns max_t
    outside = np.array([1.0, 1.0, 1.0])
    assert bsp_ray_exit(*_tree_args(tree), outside, dirs[0], 10.0) == 0.0
    assert bsp_ray_exit(*_tree_args(tree), origins[0], dirs[0], 0.5 * t[0]) == 0.5 * t[0]


# ---------------------------------------------------------------- collide_bsp


def test_collide_bsp_pushes_out_with_bounded_error(bunny, tree, tri_bunny, near_points):
    inside0 = _classify(tree, near_points)
    x, depth, count = _collide_bsp(tree, near_points)
    assert count.sum() == inside0.sum() > 500
    assert not np.any(_classify(tree, x))
    moved = np.linalg.norm(x - near_points, axis=1)
    assert np.all(moved[~inside0] == 0.0)
    np.testing.assert_allclose(depth.max(), moved.max())
    # Against trimesh's closest point (which overestimates by up to ~2e-5 m here) ...
    _, dist, _ = trimesh.proximity.closest_point(tri_bunny, near_points[inside0])
    excess = moved[inside0] - (dist + MARGIN)
    assert excess.min() > -3e-5
    rel = excess / dist
    assert np.median(rel) < 0.05
    assert np.quantile(rel, 0.95) < 0.25
    assert rel.max() < 1.0
    # ... and exactly, on a subset, against the brute-force closest distance.
    exact = closest_distance_ref(bunny.vertices, bunny.faces, near_points[inside0][:200])
    assert np.all(moved[inside0][:200] >= exact + MARGIN - 1e-12)
    # Landing points are outside but never farther than the margin from the surface.
    final = -trimesh.proximity.signed_distance(tri_bunny, x[inside0][:300])
    assert final.min() > 0.0 and final.max() < MARGIN + 1e-9


def test_collide_bsp_matches_twin(bunny, tree, near_points):
    points = near_points[:300]
    inv_mass = np.ones(len(points))
    inv_mass[::7] = 0.0  # fixed vertices stay
    dirs = bsp_push_directions(14)
    x, _, _ = _collide_bsp(tree, points, inv_mass=inv_mass)
    x_ref, _ = collide_bsp_ref(
        points, inv_mass, IDENTITY, ZERO, tree, bunny.vertices, bunny.faces, dirs, MARGIN
    )
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(x[::7], points[::7])


def test_collide_bsp_base_pose(tree, near_points):
    rot, pos = _random_pose(3)
    world = near_points @ rot.T + pos
    x_world, depth_w, count_w = _collide_bsp(tree, world, rot=rot, pos=pos)
    x_local, depth_l, count_l = _collide_bsp(tree, near_points)
    np.testing.assert_array_equal(count_w, count_l)
    np.testing.assert_allclose(x_world, x_local @ rot.T + pos, rtol=0, atol=1e-12)
    np.testing.assert_allclose(depth_w, depth_l, rtol=0, atol=1e-12)


def test_collide_bsp_float32_and_partitions(tree, near_points):
    x1, d1, c1 = _collide_bsp(tree, near_points, partitions=1)
    x8, d8, c8 = _collide_bsp(tree, near_points, partitions=8)
    np.testing.assert_array_equal(x1, x8)
    assert c1.sum() == c8.sum() and d1.max() == d8.max()
    p32 = near_points.astype(np.float32)
    x32, _, c32 = _collide_bsp(tree, p32)
    assert x32.dtype == np.float32
    assert not np.any(_classify(tree, x32.astype(np.float64)))
    # float32 rounding of the input moves classification only for points on the surface
    assert abs(int(c32.sum()) - int(c8.sum())) <= 3
    same = np.all(np.abs(x32 - x8) < 1e-5, axis=1)
    assert same.mean() > 0.99


# ---------------------------------------------------------------- SDF grid


def test_sdf_grid_values_are_exact_signed_distances(bunny, grid, tri_bunny):
    assert grid.values.shape[0] == 64 or max(grid.values.shape) == 64
    rng = np.random.default_rng(2)
    flat = rng.choice(grid.values.size, 300, replace=False)
    ijk = np.array(np.unravel_index(flat, grid.values.shape)).T
    nodes = grid.origin + ijk * grid.spacing
    expected = -trimesh.proximity.signed_distance(tri_bunny, nodes)  # trimesh: + inside
    # trimesh's closest point is itself off by up to ~2e-5 m on this mesh ...
    np.testing.assert_allclose(grid.values.reshape(-1)[flat], expected, rtol=0, atol=3e-5)
    assert np.mean(np.abs(grid.values.reshape(-1)[flat] - expected) < 1e-9) > 0.95
    # ... the brute-force twin is exact.
    exact = closest_distance_ref(bunny.vertices, bunny.faces, nodes[:100])
    np.testing.assert_allclose(np.abs(grid.values.reshape(-1)[flat[:100]]), exact, atol=1e-12)
    assert grid.values.min() < -0.02 and grid.values.max() > 0.0


def test_sdf_sample_matches_twin(grid):
    rng = np.random.default_rng(4)
    lo = grid.origin - grid.spacing
    hi = grid.origin + (np.array(grid.values.shape) + 1) * grid.spacing  # some outside
    points = rng.uniform(lo, hi, size=(500, 3))
    got = np.array([sdf_sample(grid.origin, grid.spacing, grid.values, *p) for p in points])
    np.testing.assert_allclose(
        got, sdf_sample_ref(grid.origin, grid.spacing, grid.values, points), rtol=0, atol=1e-14
    )
    # at a node the interpolant is the node value
    assert sdf_sample(
        grid.origin, grid.spacing, grid.values, *(grid.origin + grid.spacing * np.array([3, 4, 5]))
    ) == pytest.approx(grid.values[3, 4, 5], abs=1e-15)


def test_sdf_save_load(bunny, tree, grid, tmp_path):
    path = tmp_path / "bunny_sdf.npz"
    save_sdf_grid(grid, path)
    back = load_sdf_grid(path, key=grid.key)
    assert back is not None
    np.testing.assert_array_equal(back.values, grid.values)
    np.testing.assert_array_equal(back.origin, grid.origin)
    assert back.spacing == grid.spacing
    assert load_sdf_grid(path, key="another mesh") is None
    assert load_sdf_grid(tmp_path / "missing.npz") is None
    # build_or_load reuses a matching file and rebuilds on other settings
    same = build_or_load_sdf_grid(bunny, path, resolution=64, pad=0.01)
    np.testing.assert_array_equal(same.values, grid.values)
    other = build_or_load_sdf_grid(bunny, path, resolution=16, pad=0.01, bsp=tree)
    assert max(other.values.shape) == 16
    assert load_sdf_grid(path).key == other.key


# ---------------------------------------------------------------- collide_sdf


def test_collide_sdf_pushes_out_within_tolerance(tree, grid, tri_bunny, near_points):
    margin = 0.5 * grid.spacing
    x, depth, count = _collide_sdf(grid, near_points, margin)
    moved = np.linalg.norm(x - near_points, axis=1)
    pushed = moved > 0
    assert count.sum() == pushed.sum()
    assert pushed.sum() > _classify(tree, near_points).sum()  # also the thin skin outside
    np.testing.assert_allclose(depth.max(), moved.max())
    assert not np.any(_classify(tree, x))
    phi = -trimesh.proximity.signed_distance(tri_bunny, x[pushed])
    err = (phi - margin) / grid.spacing
    assert np.abs(err).max() < 0.4
    assert np.quantile(np.abs(err), 0.98) < 0.15
    # the interpolant itself reaches the margin (Newton converged) nearly everywhere
    phi_grid = sdf_sample_ref(grid.origin, grid.spacing, grid.values, x[pushed])
    assert np.all(phi_grid >= margin - 1e-3 * grid.spacing)


def test_collide_sdf_matches_twin(grid, near_points):
    margin = 0.5 * grid.spacing
    inv_mass = np.ones(len(near_points))
    inv_mass[::5] = 0.0
    x, _, _ = _collide_sdf(grid, near_points, margin, inv_mass=inv_mass)
    x_ref, _ = collide_sdf_ref(
        near_points, inv_mass, IDENTITY, ZERO, grid.origin, grid.spacing, grid.values, margin
    )
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(x[::5], near_points[::5])


def test_collide_sdf_base_pose_float32_partitions(grid, near_points):
    margin = 0.5 * grid.spacing
    rot, pos = _random_pose(8)
    x_world, _, cw = _collide_sdf(grid, near_points @ rot.T + pos, margin, rot=rot, pos=pos)
    x_local, dl, cl = _collide_sdf(grid, near_points, margin)
    np.testing.assert_array_equal(cw, cl)
    np.testing.assert_allclose(x_world, x_local @ rot.T + pos, rtol=0, atol=1e-12)
    x1, d1, c1 = _collide_sdf(grid, near_points, margin, partitions=1)
    np.testing.assert_array_equal(x1, x_local)
    assert c1.sum() == cl.sum() and d1.max() == dl.max()
    x32, _, _ = _collide_sdf(grid, near_points.astype(np.float32), margin)
    assert x32.dtype == np.float32
    np.testing.assert_allclose(x32, x_local, rtol=0, atol=1e-5)
    # points outside the grid box are left alone
    far = np.array([[5.0, 5.0, 5.0]])
    x_far, _, c_far = _collide_sdf(grid, far, margin, partitions=1)
    assert c_far.sum() == 0 and np.array_equal(x_far, far)


# ---------------------------------------------------------------- early-out grid


def _cell_nodes(tree, points):
    return np.array([bsp_cell_node(*_cell_args(tree), *p) for p in points])


def test_bsp_cell_grid_is_exact(bunny, tree, tri_bunny, near_points):
    rng = np.random.default_rng(21)
    lo, hi = bunny.bounds
    box = rng.uniform(lo - 0.03, hi + 0.03, size=(20_000, 3))
    surface, face = trimesh.sample.sample_surface(tri_bunny, 4000, seed=22)
    offset = rng.choice([-1.0, 1.0], size=(4000, 1)) * 10.0 ** rng.uniform(-9, -3, (4000, 1))
    skin = surface + tri_bunny.face_normals[face] * offset  # 1 nm .. 1 mm off the surface
    size = 1.0 / tree.cell_inv_size
    shape = np.array(tree.cell_node.shape)
    ijk = rng.integers(0, shape + 1, size=(10_000, 3))
    corners = tree.cell_origin + ijk * size + rng.normal(0.0, 1e-12, size=(10_000, 3))
    points = np.concatenate([box, near_points, skin, corners])
    inside, parent = bsp_classify_ref(tree, points)
    np.testing.assert_array_equal(_classify(tree, points), inside)
    start = _cell_nodes(tree, points)
    assert inside.sum() > 8000
    assert not np.any(inside & (start < 0))  # never skips a point the tree puts inside
    # a walk from the cell's node ends where the walk from the root ends
    walked = start >= 0
    for p, node, want, want_parent in zip(
        points[walked], start[walked], inside[walked], parent[walked], strict=True
    ):
        last = node
        while node >= 0:
            last = node
            s = tree.node_plane[node, :3] @ p - tree.node_plane[node, 3]
            node = tree.node_front[node] if s >= -BSP_EPS else tree.node_back[node]
        assert (node == BSP_SOLID) == want and last == want_parent
    # the grid covers the bounds and a cell more; most of the box around the body is skipped
    assert np.all(tree.cell_origin <= lo - size * 0.999)
    assert np.all(tree.cell_origin + shape * size >= hi + size * 0.999)
    assert max(shape) == 162 and tree.cell_node.max() < tree.node_count
    box_inside = inside[: len(box)]
    skipped = (start[: len(box)] < 0) & ~box_inside
    assert skipped.sum() / (~box_inside).sum() > 0.95
    # walks of the points the grid does not skip start 10 nodes down or more on average
    depth = np.zeros(tree.node_count, dtype=np.int64)
    for node in range(tree.node_count):  # parents come before children
        for child in (tree.node_front[node], tree.node_back[node]):
            if child >= 0:
                depth[child] = depth[node] + 1
    assert depth[start[walked]].mean() > 10
    # non-finite and far points are outside
    odd = np.array([[np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0], [9.0, 9.0, 9.0]])
    assert np.all(_cell_nodes(tree, odd) == -1)


def test_collide_bsp_with_grid_equals_without(tree, near_points):
    rng = np.random.default_rng(23)
    points = np.concatenate([near_points, rng.uniform(-0.2, 0.2, size=(2000, 3))])
    x, depth, count = _collide_bsp(tree, points)
    # every point walks the tree from the root
    full = replace(tree, cell_node=np.zeros_like(tree.cell_node))
    x_full, depth_full, count_full = _collide_bsp(full, points)
    np.testing.assert_array_equal(x, x_full)
    np.testing.assert_array_equal(depth, depth_full)
    np.testing.assert_array_equal(count, count_full)


# ---------------------------------------------------------------- collide_constrain_bsp


def _strands_through(tri_bunny, strand_count, vertex_count, seed):
    """Strands from surface points, partly bent into the body: (positions, offsets, rest)."""
    rng = np.random.default_rng(seed)
    root, face = trimesh.sample.sample_surface(tri_bunny, strand_count, seed=seed)
    normal = tri_bunny.face_normals[face]
    seg = 0.006
    pos = np.empty((strand_count * vertex_count, 3))
    for s in range(strand_count):
        d = normal[s] + rng.normal(0.0, 0.8, size=3)
        for i in range(vertex_count):
            bend = -normal[s] * 0.004 * i * (i > vertex_count // 2)  # tips sink in
            pos[s * vertex_count + i] = root[s] + i * seg * d / np.linalg.norm(d) + bend
    pos += rng.normal(0.0, 5e-4, size=pos.shape)
    offsets = np.arange(0, strand_count * vertex_count + 1, vertex_count, dtype=np.int64)
    rest = np.full(len(pos), seg)
    rest[offsets[1:] - 1] = 0.0
    return pos, offsets, rest


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_collide_constrain_bsp_sweep_holds_both_constraints(tree, tri_bunny, dtype):
    """The one-pass sweep on strands bent into the body: every segment within 1 % of its
    rest length, the free vertices outside (or as far out as whole-strand rounds get
    them), v += (x - x_before) / h, the NaN strand flagged; the same for any partitions;
    and fewer vertices inside than whole-strand rounds (collide_bsp, then
    constrain_lengths) leave, the deepest less than half as deep."""
    pos0, offsets, rest = _strands_through(tri_bunny, 120, 14, seed=31)
    pos0 = pos0.astype(dtype)
    pos0[5 * 14 + 3, 1] = np.nan  # a non-finite strand is flagged, not pushed
    pos0[9 * 14 + 4] = pos0[9 * 14 + 3]  # a zero-length segment takes its parent's direction
    pos0[11 * 14 + 2 : 11 * 14 + 5] = pos0[11 * 14 + 2]  # ... whose parent has none either
    inv_mass = np.ones(len(pos0), dtype=dtype)
    inv_mass[offsets[:-1]] = 0.0  # roots stay
    vel0 = np.random.default_rng(32).normal(0.0, 0.1, size=pos0.shape).astype(dtype)
    rot, base = _random_pose(33)
    world0 = (pos0.astype(np.float64) @ rot.T + base).astype(dtype)
    dirs = bsp_push_directions(14)
    inv_h, tol, iterations = 120.0, 0.01, 3
    strand_parts = np.array([0, 7, 40, 41, 90, 120], dtype=np.int64)
    vertex_parts = offsets[strand_parts]
    # whole-strand rounds
    x = world0.copy()
    depth, count = np.zeros(5), np.zeros(5, dtype=np.int64)
    for _ in range(iterations):
        collide_bsp(
            x, inv_mass, vertex_parts, rot, base, *_tree_args(tree), *_cell_args(tree), dirs,
            MARGIN, depth, count,
        )  # fmt: skip
        constrain_lengths(offsets, strand_parts, rest, tol, x)
    # the sweep, for several partitions and for one
    results = []
    for parts in (strand_parts, np.array([0, 120], dtype=np.int64)):
        y, w = world0.copy(), vel0.copy()
        depth2, count2 = np.zeros(len(parts) - 1), np.zeros(len(parts) - 1, dtype=np.int64)
        bad2 = np.zeros(120, dtype=np.uint8)
        bad_count2 = collide_constrain_bsp(
            offsets, parts, inv_mass, rest, rot, base, *_tree_args(tree), *_cell_args(tree),
            dirs, MARGIN, iterations, tol, inv_h, y, w, depth2, count2, bad2,
        )  # fmt: skip
        results.append((y, w, bad2, bad_count2, count2.sum(), depth2.max()))
    (y, w, bad2, bad_count2, pushes, deepest), other = results
    np.testing.assert_array_equal(other[0], y)
    np.testing.assert_array_equal(other[1], w)
    assert np.array_equal(other[2], bad2) and other[3:] == (bad_count2, pushes, deepest)
    assert pushes > 200 and bad_count2 == 1 and bad2[5] == 1  # the case is not trivial
    good = np.repeat(bad2 == 0, 14)
    seg = np.linalg.norm(np.diff(y[good].astype(np.float64).reshape(-1, 14, 3), axis=1), axis=2)
    slack = 1e-12 if dtype == np.float64 else 1e-5
    assert np.all(np.abs(seg / rest[good].reshape(-1, 14)[:, :-1] - 1.0) <= tol + slack)
    local = lambda p: (p.astype(np.float64) - base) @ rot  # noqa: E731
    inside_sweep = _classify(tree, local(y[good]))
    inside_rounds = _classify(tree, local(x[good]))
    expected = vel0.astype(np.float64) + (y - world0).astype(np.float64) * inv_h
    rtol = 1e-15 if dtype == np.float64 else 2e-7
    np.testing.assert_allclose(w[good], expected[good], rtol=rtol, atol=1e-12)
    # the contact that knows the segment (constraints.contact_length, the push back along
    # it) leaves fewer vertices inside than the rounds, and the deepest less deep
    deep = lambda p, inside: (  # noqa: E731
        trimesh.proximity.closest_point(tri_bunny, local(p)[inside])[1] if inside.any() else [0]
    )
    assert inside_sweep.sum() < inside_rounds.sum()  # [56 against 61; 60 before it]
    ours, theirs = max(deep(y[good], inside_sweep)), max(deep(x[good], inside_rounds))
    assert ours < 0.5 * theirs, (ours, theirs)  # [1.31, 3.66 mm; 3.11 mm before]
