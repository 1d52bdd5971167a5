"""Slow NumPy twins of the mesh-collision kernels (sim.kernels.bsp, sim.kernels.sdf).

The twins share the kernels' conventions but not their code paths: ray exits are found
by intersecting the ray with every triangle (Moller & Trumbore 1997) and counting
crossings, not by walking the BSP tree; the SDF is interpolated with vectorised NumPy.
"""

from __future__ import annotations

import numpy as np

from sim.kernels.bsp import BSP_EPS, BSP_SOLID, BspTree

__all__ = [
    "bsp_classify_ref",
    "closest_distance_ref",
    "collide_bsp_ref",
    "collide_sdf_ref",
    "ray_exit_ref",
    "sdf_sample_ref",
]


def bsp_classify_ref(tree: BspTree, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Walk the tree for all points at once.

    Returns:
        inside (n,) bool, and the node whose child is the final leaf (n,) int64.
    """
    points = np.asarray(points, dtype=np.float64)
    node = np.zeros(points.shape[0], dtype=np.int64)
    parent = np.full(points.shape[0], -1, dtype=np.int64)
    active = node >= 0
    while np.any(active):
        idx = np.flatnonzero(active)
        n = node[idx]
        s = np.einsum("ij,ij->i", tree.node_plane[n, :3], points[idx]) - tree.node_plane[n, 3]
        parent[idx] = n
        node[idx] = np.where(s >= -BSP_EPS, tree.node_front[n], tree.node_back[n])
        active = node >= 0
    return node == BSP_SOLID, parent


def ray_exit_ref(
    vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, direction: np.ndarray
) -> np.ndarray:
    """Distances [m] along a ray from an inside origin at which it leaves the solid.

    Intersects the ray with every triangle; walking the hits in order, a hit with the
    face normal along the ray leaves the solid (count - 1), against it enters (+ 1),
    starting from 1 (inside). Returns every t where the count reaches 0, ascending.
    """
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = b - a, c - a
    d = np.asarray(direction, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64)
    pvec = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pvec)
    ok = np.abs(det) > 1e-300
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = o - a
    u = np.einsum("ij,ij->i", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = (qvec @ d) * inv
    t = np.einsum("ij,ij->i", e2, qvec) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    t_hit = t[hit]
    leaving = (np.cross(e1, e2)[hit] @ d) > 0
    order = np.argsort(t_hit)
    count = 1
    exits = []
    for k in order:
        count += -1 if leaving[k] else 1
        if count == 0:
            exits.append(t_hit[k])
    return np.array(exits)


def collide_bsp_ref(
    points: np.ndarray,
    inv_mass: np.ndarray,
    base_rot: np.ndarray,
    base_pos: np.ndarray,
    tree: BspTree,
    vertices: np.ndarray,
    faces: np.ndarray,
    directions: np.ndarray,
    margin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Twin of ``collide_bsp`` (one partition): returns new points and push distances.

    For each free point inside (tree walk), every candidate direction (the normal of the
    plane bounding its solid leaf, then ``directions``) gets the smallest exit t from
    the triangle twin whose landing point t + margin is outside; the smallest wins.
    """
    points = np.asarray(points, dtype=np.float64)
    local = (points - base_pos) @ base_rot  # = base_rot.T @ (x - base_pos), row-wise
    inside, parent = bsp_classify_ref(tree, local)
    inside &= np.asarray(inv_mass) > 0
    out = local.copy()
    pushed = np.zeros(points.shape[0])
    for i in np.flatnonzero(inside):
        cands = np.vstack([tree.node_plane[parent[i], :3][None], directions])
        best, best_dir = np.inf, None
        for d in cands:
            for t in ray_exit_ref(vertices, faces, local[i], d):
                land = local[i] + (t + margin) * d
                if not bsp_classify_ref(tree, land[None])[0][0]:
                    if t + margin < best:
                        best, best_dir = t + margin, d
                    break
        if best_dir is not None:
            out[i] = local[i] + best * best_dir
            pushed[i] = best
    return out @ base_rot.T + base_pos, pushed


def closest_distance_ref(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact unsigned distance [m] from each point to the mesh, brute force (n,)."""
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    out = np.empty(len(points))
    for i, p in enumerate(np.asarray(points, dtype=np.float64)):
        out[i] = np.sqrt(_point_triangles_distance2(p, a, b, c).min())
    return out


def _point_triangles_distance2(p, a, b, c):
    """Squared distance from one point to many triangles: project onto the plane, and
    if outside the triangle take the nearest of the three edge segments."""
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    nn = np.einsum("ij,ij->i", n, n)
    ap = p - a
    # Barycentric coordinates of the projection.
    d00 = np.einsum("ij,ij->i", ab, ab)
    d01 = np.einsum("ij,ij->i", ab, ac)
    d11 = np.einsum("ij,ij->i", ac, ac)
    d20 = np.einsum("ij,ij->i", ap, ab)
    d21 = np.einsum("ij,ij->i", ap, ac)
    v = (d11 * d20 - d01 * d21) / nn
    w = (d00 * d21 - d01 * d20) / nn
    inside = (v >= 0) & (w >= 0) & (v + w <= 1)
    plane2 = np.einsum("ij,ij->i", ap, n) ** 2 / nn
    best = np.full(a.shape[0], np.inf)
    best[inside] = plane2[inside]
    for s0, s1 in ((a, b), (b, c), (c, a)):
        e = s1 - s0
        t = np.clip(np.einsum("ij,ij->i", p - s0, e) / np.einsum("ij,ij->i", e, e), 0.0, 1.0)
        q = s0 + t[:, None] * e - p
        best = np.minimum(best, np.einsum("ij,ij->i", q, q))
    return best


def sdf_sample_ref(origin: np.ndarray, spacing: float, values: np.ndarray, points: np.ndarray):
    """Trilinear interpolation at many points (clamped to the grid box), shape (n,)."""
    shape = np.array(values.shape)
    u = np.clip((np.asarray(points, dtype=np.float64) - origin) / spacing, 0.0, shape - 1.0)
    i = np.minimum(np.floor(u).astype(np.int64), shape - 2)
    f = u - i
    out = np.zeros(u.shape[0])
    for corner in range(8):
        o = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        weight = np.prod(np.where(o == 1, f, 1.0 - f), axis=1)
        idx = i + o
        out += weight * values[idx[:, 0], idx[:, 1], idx[:, 2]]
    return out


def collide_sdf_ref(
    points: np.ndarray,
    inv_mass: np.ndarray,
    base_rot: np.ndarray,
    base_pos: np.ndarray,
    origin: np.ndarray,
    spacing: float,
    values: np.ndarray,
    margin: float,
    iterations: int = 8,
    tolerance: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Twin of ``collide_sdf``: returns new points and push distances (vectorised)."""
    points = np.asarray(points, dtype=np.float64)
    local = (points - base_pos) @ base_rot
    hi = origin + (np.array(values.shape) - 1) * spacing
    in_box = np.all((local >= origin) & (local <= hi), axis=1)
    active = in_box & (np.asarray(inv_mass) > 0)
    active &= sdf_sample_ref(origin, spacing, values, local) < margin
    x = local.copy()
    h = 0.5 * spacing
    going = active.copy()
    for _ in range(iterations):
        idx = np.flatnonzero(going)
        if idx.size == 0:
            break
        phi = sdf_sample_ref(origin, spacing, values, x[idx])
        need = phi < margin - tolerance * spacing
        grad = np.zeros((idx.size, 3))
        for axis in range(3):
            step = np.zeros(3)
            step[axis] = h
            grad[:, axis] = sdf_sample_ref(origin, spacing, values, x[idx] + step) - (
                sdf_sample_ref(origin, spacing, values, x[idx] - step)
            )
        g = np.linalg.norm(grad, axis=1)
        need &= g > 0
        move = np.where(need, (margin - phi) / np.where(g > 0, g, 1.0), 0.0)
        x[idx] += move[:, None] * grad
        going[idx] = need
    pushed = np.linalg.norm(x - local, axis=1)
    return x @ base_rot.T + base_pos, pushed
