"""Signed-distance grid of a closed mesh, and collision against it.

:func:`build_sdf_grid` samples the exact distance to the mesh (closest point on a
triangle, Ericson 2005, "Real-Time Collision Detection", section 5.1.5, found through
a bounding-volume hierarchy) at the nodes of a regular grid, in a parallel Numba
kernel; the sign comes from a BSP classification (:mod:`sim.kernels.bsp`), negative
inside. :func:`collide_sdf` interpolates the grid trilinearly and pushes penetrating
vertices out along the gradient.

The grid's own error is measured against the mesh (:func:`measure_sdf_error`, at points
sampled on the surface) and :func:`fit_sdf_grid` refines the grid until that error is
below a fraction of the collision margin, within a bound on its node count
(docs/ACCURACY.md, "The SDF collider against the mesh"). :class:`MeshSurface` answers
exact questions about the mesh itself (closest point, inside or not): where roots go, and
how deep hair is (:func:`measure_mesh_penetration`), whichever collider stepped it.

Building takes of the order of a second at 64 nodes (docs/BENCHMARKS.md, "Collision"); to
skip it on a later run, :func:`save_sdf_grid` / :func:`load_sdf_grid` store the grid in an .npz file
the caller names, keyed by a hash of the mesh arrays and the grid settings
(:func:`build_or_load_sdf_grid` does both).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numba import njit, prange

from sim.kernels.bsp import (
    BSP_EPS,
    BSP_SOLID,
    BspTree,
    bsp_cell_node,
    bsp_classify_point,
    build_bsp_tree,
)
from sim.kernels.sweep import make_collider_kernels

if TYPE_CHECKING:
    from sim.bases.mesh import MeshData

__all__ = [
    "SDF_ERROR_SAMPLES",
    "SDF_ERROR_TARGET",
    "MeshSurface",
    "SdfFit",
    "SdfGrid",
    "build_mesh_surface",
    "build_or_load_sdf_grid",
    "build_sdf_grid",
    "closest_faces",
    "collide_constrain_sdf",
    "collide_sdf",
    "fit_sdf_grid",
    "load_sdf_grid",
    "measure_mesh_penetration",
    "measure_sdf_error",
    "point_triangle_distance2",
    "point_triangle_offset",
    "save_sdf_grid",
    "sdf_cell_count",
    "sdf_grid_key",
    "sdf_sample",
]

_FORMAT_VERSION = 1
_BVH_LEAF_SIZE, _BVH_STACK = 4, 128  # triangles per leaf, entries of a traversal stack
# Newton iterations of the push-out, and the tolerance [fraction of spacing] to stop.
_PUSH_ITERATIONS, _PUSH_TOLERANCE = 8, 1e-6
SDF_START_RESOLUTION = 64
"""Nodes along the longest axis of the first grid :func:`fit_sdf_grid` tries."""
SDF_ERROR_TARGET = 0.75
""":func:`fit_sdf_grid` refines until the largest measured error is below this fraction
of the margin (headroom: the largest of a sample understates the surface's largest)."""
SDF_FIT_BUILDS = 4
"""The most grids :func:`fit_sdf_grid` builds to reach its target."""
SDF_ERROR_SAMPLES = 8192
"""Surface points (area-weighted, seeded) the grid's error is measured at."""


@dataclass(frozen=True, eq=False)
class SdfGrid:
    """Signed distance sampled on a regular grid (node-centred).

    Attributes:
        origin: [m], shape (3,), float64: position of node (0, 0, 0).
        spacing: [m] distance between neighbouring nodes (same on every axis).
        values: [m], shape (nx, ny, nz), float64: signed distance at node
            origin + spacing * (i, j, k); negative inside the mesh.
        key: hash of the mesh arrays and grid settings it was built from
            (:func:`sdf_grid_key`).
    """

    origin: np.ndarray
    spacing: float
    values: np.ndarray
    key: str = ""

    @property
    def shape(self) -> tuple[int, int, int]:
        """Node counts (nx, ny, nz)."""
        return tuple(int(n) for n in self.values.shape)  # type: ignore[return-value]


def sdf_grid_key(mesh: MeshData, resolution: int, pad: float) -> str:
    """Hash (hex) of the mesh vertices and faces and the grid settings."""
    h = hashlib.sha256()
    h.update(f"sdf-v{_FORMAT_VERSION}:{int(resolution)}:{float(pad)!r}".encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- distance kernels


@njit(cache=True, nogil=True, error_model="numpy")
def point_triangle_offset(
    px: float,
    py: float,
    pz: float,
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    cx: float,
    cy: float,
    cz: float,
) -> tuple[float, float, float]:
    """p - q [m], q the closest point of triangle abc to point p (Ericson 2005, section
    5.1.5: Voronoi regions of the vertices, edges and face)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:  # vertex a
        return apx, apy, apz
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:  # vertex b
        return bpx, bpy, bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:  # edge ab
        v = d1 / (d1 - d3) if d1 > d3 else 0.0  # equal: a triangle tiny next to |ap|
        qx, qy, qz = apx - v * abx, apy - v * aby, apz - v * abz
        return qx, qy, qz
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:  # vertex c
        return cpx, cpy, cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:  # edge ac
        w = d2 / (d2 - d6) if d2 > d6 else 0.0
        qx, qy, qz = apx - w * acx, apy - w * acy, apz - w * acz
        return qx, qy, qz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:  # edge bc
        den = (d4 - d3) + (d5 - d6)
        w = (d4 - d3) / den if den > 0.0 else 0.0
        qx = bpx - w * (cx - bx)
        qy = bpy - w * (cy - by)
        qz = bpz - w * (cz - bz)
        return qx, qy, qz
    total = va + vb + vc  # face interior
    denom = 1.0 / total if total > 0.0 else 0.0
    v = vb * denom
    w = vc * denom
    qx = apx - abx * v - acx * w
    qy = apy - aby * v - acy * w
    qz = apz - abz * v - acz * w
    return qx, qy, qz


@njit(cache=True, nogil=True, error_model="numpy")
def point_triangle_distance2(
    px: float,
    py: float,
    pz: float,
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    cx: float,
    cy: float,
    cz: float,
) -> float:
    """Squared distance [m^2] from point p to triangle abc (:func:`point_triangle_offset`)."""
    qx, qy, qz = point_triangle_offset(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)
    return qx * qx + qy * qy + qz * qz


def _build_bvh(tri: np.ndarray) -> tuple[np.ndarray, ...]:
    """Median-split bounding-volume hierarchy over triangles, flat arrays.

    Returns:
        node_lo, node_hi (n, 3) boxes; node_child (n,) index of the first child (the
        second is +1) or -1 for a leaf; node_start, node_count (n,) the leaf's range in
        ``order``; order (F,) triangle indices.
    """
    lo_t = tri.min(axis=1)
    hi_t = tri.max(axis=1)
    centroid = tri.mean(axis=1)
    order = np.arange(tri.shape[0])
    lo, hi, child, start, count = [None], [None], [-1], [0], [0]
    work = [(0, tri.shape[0], 0)]  # (begin, end, node index to fill)
    while work:
        b, e, node = work.pop()
        idx = order[b:e]
        lo[node] = lo_t[idx].min(axis=0)
        hi[node] = hi_t[idx].max(axis=0)
        if e - b <= _BVH_LEAF_SIZE:
            start[node], count[node] = b, e - b
            continue
        axis = int(np.argmax(np.ptp(centroid[idx], axis=0)))
        mid = (e - b) // 2
        part = np.argpartition(centroid[idx, axis], mid)
        order[b:e] = idx[part]
        first = len(lo)
        for _ in range(2):
            lo.append(None)
            hi.append(None)
            child.append(-1)
            start.append(0)
            count.append(0)
        child[node] = first
        work.append((b, b + mid, first))
        work.append((b + mid, e, first + 1))
    return (
        np.array(lo),
        np.array(hi),
        np.array(child, dtype=np.int64),
        np.array(start, dtype=np.int64),
        np.array(count, dtype=np.int64),
        order,
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _box_distance2(px, py, pz, node_lo, node_hi, n):
    """Squared distance [m^2] from p to the box of BVH node n (0 inside)."""
    ex = max(node_lo[n, 0] - px, 0.0, px - node_hi[n, 0])
    ey = max(node_lo[n, 1] - py, 0.0, py - node_hi[n, 1])
    ez = max(node_lo[n, 2] - pz, 0.0, pz - node_hi[n, 2])
    return ex * ex + ey * ey + ez * ez


@njit(cache=True, nogil=True, error_model="numpy")
def _closest_distance2(
    px, py, pz, tri, node_lo, node_hi, node_child, node_start, node_count, order, best, stack
):
    """(smallest squared distance [m^2] from p to the triangles, the triangle at it), the
    search bounded by ``best`` [m^2] (triangle -1 when none is nearer than that);
    ``stack`` (_BVH_STACK,) int64 scratch."""
    found = -1
    top = 0
    stack[top] = 0
    top += 1
    while top > 0:
        top -= 1
        n = stack[top]
        if _box_distance2(px, py, pz, node_lo, node_hi, n) >= best:
            continue
        c = node_child[n]
        if c < 0:
            for j in range(node_start[n], node_start[n] + node_count[n]):
                t = order[j]
                d = point_triangle_distance2(
                    px,
                    py,
                    pz,
                    tri[t, 0, 0],
                    tri[t, 0, 1],
                    tri[t, 0, 2],
                    tri[t, 1, 0],
                    tri[t, 1, 1],
                    tri[t, 1, 2],
                    tri[t, 2, 0],
                    tri[t, 2, 1],
                    tri[t, 2, 2],
                )
                if d < best:
                    best = d
                    found = t
            continue
        # Push the farther child first so the nearer one is searched first.
        d0 = _box_distance2(px, py, pz, node_lo, node_hi, c)
        d1 = _box_distance2(px, py, pz, node_lo, node_hi, c + 1)
        if d0 <= d1:
            stack[top] = c + 1
            stack[top + 1] = c
        else:
            stack[top] = c
            stack[top + 1] = c + 1
        top += 2
    return best, found


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _fill_sdf(
    origin, spacing, tri, node_lo, node_hi, node_child, node_start, node_count, order,
    node_plane, node_front, node_back, out_values,
):  # fmt: skip
    nx, ny, nz = out_values.shape
    for i in prange(nx):
        stack = np.empty(_BVH_STACK, dtype=np.int64)
        x = origin[0] + i * spacing
        for j in range(ny):
            y = origin[1] + j * spacing
            bound = np.inf
            for k in range(nz):
                z = origin[2] + k * spacing
                # The neighbour's distance + one step bounds this node's (triangle
                # inequality): a tight start prunes most of the hierarchy.
                d2, _ = _closest_distance2(
                    x, y, z, tri, node_lo, node_hi, node_child, node_start, node_count, order,
                    bound, stack,
                )  # fmt: skip
                d = np.sqrt(d2)
                bound = (d + spacing) ** 2 * (1.0 + 1e-12) + 1e-300
                inside = bsp_classify_point(node_plane, node_front, node_back, x, y, z)
                out_values[i, j, k] = -d if inside else d  # outputs


def _grid_layout(vertices: np.ndarray, resolution: int, pad: float):
    """(origin [m] (3,), spacing [m], node counts (3,) int64) of the grid with
    ``resolution`` nodes along the longest axis of the mesh's bounds padded by ``pad``."""
    lo = vertices.min(axis=0) - pad
    hi = vertices.max(axis=0) + pad
    spacing = float((hi - lo).max() / (resolution - 1))
    shape = np.ceil((hi - lo) / spacing - 1e-9).astype(np.int64) + 1
    origin = 0.5 * (lo + hi) - 0.5 * (shape - 1) * spacing  # centre the grid on the box
    return origin, spacing, shape


def build_sdf_grid(
    mesh: MeshData,
    *,
    resolution: int = 64,
    pad: float,
    bsp: BspTree | None = None,
) -> SdfGrid:
    """Sample the signed distance to a closed mesh on a regular grid.

    Args:
        mesh: a closed, outward-oriented mesh (``sim.bases.mesh.check_closed``);
            anything with ``vertices`` (N, 3) [m] and ``faces`` (F, 3).
        resolution: nodes along the longest axis of the padded box (>= 4).
        pad: [m] margin around the mesh bounds that the grid also covers (> 0; make it
            larger than the collision margin plus a couple of cells).
        bsp: the mesh's BSP tree for the sign; built here if not given.

    Returns:
        :class:`SdfGrid` with values [m], negative inside.
    """
    if resolution < 4:
        raise ValueError(f"build_sdf_grid: resolution must be >= 4, got {resolution!r}")
    if not (np.isfinite(pad) and pad > 0):
        raise ValueError(f"build_sdf_grid: pad must be > 0 [m], got {pad!r}")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if bsp is None:
        bsp = build_bsp_tree(vertices, faces)
    origin, spacing, shape = _grid_layout(vertices, resolution, pad)
    tri = np.ascontiguousarray(vertices[faces])
    node_lo, node_hi, node_child, node_start, node_count, order = _build_bvh(tri)
    values = np.empty(tuple(int(n) for n in shape))
    _fill_sdf(
        origin, spacing, tri, node_lo, node_hi, node_child, node_start, node_count, order,
        bsp.node_plane, bsp.node_front, bsp.node_back, values,
    )  # fmt: skip
    return SdfGrid(
        origin=origin, spacing=spacing, values=values, key=sdf_grid_key(mesh, resolution, pad)
    )


def save_sdf_grid(grid: SdfGrid, path: str | Path) -> None:
    """Write the grid to an .npz file (with its key and a format version)."""
    np.savez_compressed(
        Path(path),
        origin=grid.origin,
        spacing=np.float64(grid.spacing),
        values=grid.values,
        key=np.str_(grid.key),
        version=np.int64(_FORMAT_VERSION),
    )


def load_sdf_grid(path: str | Path, *, key: str | None = None) -> SdfGrid | None:
    """Read a grid written by :func:`save_sdf_grid`.

    Args:
        path: the .npz file.
        key: if given, the grid must have been built with this key
            (:func:`sdf_grid_key`).

    Returns:
        the grid, or None if the file is missing, unreadable, of another format
        version, or has another key.
    """
    try:
        with np.load(Path(path), allow_pickle=False) as data:
            if int(data["version"]) != _FORMAT_VERSION:
                return None
            stored = str(data["key"])
            if key is not None and stored != key:
                return None
            return SdfGrid(
                origin=np.array(data["origin"], dtype=np.float64),
                spacing=float(data["spacing"]),
                values=np.array(data["values"], dtype=np.float64),
                key=stored,
            )
    except (OSError, KeyError, ValueError):
        return None


def build_or_load_sdf_grid(
    mesh: MeshData,
    path: str | Path,
    *,
    resolution: int = 64,
    pad: float,
    bsp: BspTree | None = None,
) -> SdfGrid:
    """Load the grid from ``path`` if it was built from this mesh and these settings,
    else build it (:func:`build_sdf_grid`) and write it there."""
    key = sdf_grid_key(mesh, resolution, pad)
    grid = load_sdf_grid(path, key=key)
    if grid is None:
        grid = build_sdf_grid(mesh, resolution=resolution, pad=pad, bsp=bsp)
        save_sdf_grid(grid, path)
    return grid


# ---------------------------------------------------------------- the mesh itself, exactly


@dataclass(frozen=True, eq=False)
class MeshSurface:
    """A closed mesh for exact queries, in its own (the base's) frame: inside or not
    through its BSP tree (:mod:`sim.kernels.bsp`), distance and closest point through a
    bounding-volume hierarchy of its triangles. What a collider's result is measured
    against (:func:`measure_mesh_penetration`) and where roots are put
    (:meth:`closest`), whichever collider steps the hair.

    Attributes:
        tri: [m], shape (face_count, 3, 3), float64: the triangles' corners.
        node_lo, node_hi: [m], shape (n, 3): the hierarchy's boxes.
        node_child, node_start, node_count: shape (n,), int64: first child (-1: a leaf),
            and a leaf's range in ``order``.
        order: shape (face_count,), int64: triangle indices by leaf.
        bsp: the mesh's BSP tree (inside test, with its early-out grid).
    """

    tri: np.ndarray
    node_lo: np.ndarray
    node_hi: np.ndarray
    node_child: np.ndarray
    node_start: np.ndarray
    node_count: np.ndarray
    order: np.ndarray
    bsp: BspTree

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(closest points on the surface [m] (n, 3), signed distance [m] (n,), negative
        inside) of ``points`` [m] (n, 3) in the mesh's frame."""
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        closest, signed = np.empty_like(p), np.empty(len(p))
        b = self.bsp
        _closest_on_mesh(
            p, self.tri, self.node_lo, self.node_hi, self.node_child, self.node_start,
            self.node_count, self.order, b.node_plane, b.node_front, b.node_back, closest,
            signed,
        )  # fmt: skip
        return closest, signed


def build_mesh_surface(mesh: MeshData, *, bsp: BspTree | None = None) -> MeshSurface:
    """:class:`MeshSurface` of a closed mesh (``vertices`` (N, 3) [m], ``faces`` (F, 3));
    ``bsp``: its tree where one is built already."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if bsp is None:
        bsp = build_bsp_tree(vertices, faces)
    tri = np.ascontiguousarray(vertices[faces])
    node_lo, node_hi, node_child, node_start, node_count, order = _build_bvh(tri)
    return MeshSurface(tri, node_lo, node_hi, node_child, node_start, node_count, order, bsp)


@njit(cache=True, nogil=True, error_model="numpy")
def _classify_from(node_plane, node_front, node_back, node, x, y, z):
    """Inside the solid? The BSP walk (as ``bsp.bsp_classify_point``) from ``node``, a node
    every walk of the point passes (``bsp.bsp_cell_node``); -1: outside."""
    while node >= 0:
        s = (
            node_plane[node, 0] * x + node_plane[node, 1] * y + node_plane[node, 2] * z
            - node_plane[node, 3]
        )  # fmt: skip
        node = node_front[node] if s >= -BSP_EPS else node_back[node]
    return node == BSP_SOLID


@njit(cache=True, nogil=True, error_model="numpy")
def _nearest_point(
    x, y, z, tri, node_lo, node_hi, node_child, node_start, node_count, order, stack
):  # fmt: skip  # outputs: stack (scratch)
    """(squared distance, triangle, closest point) of the mesh to (x, y, z), through its
    hierarchy."""
    d2, t = _closest_distance2(
        x, y, z, tri, node_lo, node_hi, node_child, node_start, node_count, order, np.inf,
        stack,
    )  # fmt: skip
    qx, qy, qz = point_triangle_offset(
        x, y, z, tri[t, 0, 0], tri[t, 0, 1], tri[t, 0, 2], tri[t, 1, 0], tri[t, 1, 1],
        tri[t, 1, 2], tri[t, 2, 0], tri[t, 2, 1], tri[t, 2, 2],
    )  # fmt: skip
    return d2, t, x - qx, y - qy, z - qz


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _closest_on_mesh(
    points, tri, node_lo, node_hi, node_child, node_start, node_count, order,
    node_plane, node_front, node_back, out_closest, out_signed,
):  # fmt: skip
    for i in prange(points.shape[0]):
        stack = np.empty(_BVH_STACK, dtype=np.int64)
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        d2, _, cx, cy, cz = _nearest_point(
            x, y, z, tri, node_lo, node_hi, node_child, node_start, node_count, order, stack
        )
        out_closest[i, 0] = cx  # outputs
        out_closest[i, 1] = cy
        out_closest[i, 2] = cz
        inside = _classify_from(node_plane, node_front, node_back, 0, x, y, z)
        out_signed[i] = -np.sqrt(d2) if inside else np.sqrt(d2)


def closest_faces(tri: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest triangle of each point and the closest point on it; the mesh may be
    open (no inside test).

    Args:
        tri: [m], shape (face_count, 3, 3): the triangles' corners.
        points: [m], shape (n, 3).

    Returns:
        (face index, shape (n,) int64; closest point [m], shape (n, 3) float64).
    """
    tri = np.ascontiguousarray(tri, dtype=np.float64)
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    face, closest = np.empty(len(p), dtype=np.int64), np.empty_like(p)
    _closest_faces(p, tri, *_build_bvh(tri), face, closest)
    return face, closest


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _closest_faces(
    points, tri, node_lo, node_hi, node_child, node_start, node_count, order, out_face,
    out_closest,
):  # fmt: skip
    for i in prange(points.shape[0]):
        stack = np.empty(_BVH_STACK, dtype=np.int64)
        _, t, cx, cy, cz = _nearest_point(
            points[i, 0], points[i, 1], points[i, 2], tri, node_lo, node_hi, node_child,
            node_start, node_count, order, stack,
        )  # fmt: skip
        out_face[i] = t  # outputs
        out_closest[i, 0] = cx
        out_closest[i, 1] = cy
        out_closest[i, 2] = cz


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def measure_mesh_penetration(
    vertex_pos: np.ndarray, vertex_inv_mass: np.ndarray, partition_vertex_offsets: np.ndarray,
    base_rot: np.ndarray, base_pos: np.ndarray,
    node_plane: np.ndarray, node_front: np.ndarray, node_back: np.ndarray,
    cell_origin: np.ndarray, cell_inv_size: float, cell_node: np.ndarray,
    tri: np.ndarray, node_lo: np.ndarray, node_hi: np.ndarray, node_child: np.ndarray,
    node_start: np.ndarray, node_count: np.ndarray, order: np.ndarray,
    out_depth: np.ndarray,
) -> None:  # fmt: skip
    """Largest depth [m] of a free vertex (inv_mass > 0) inside the mesh, per partition.

    Exact against the triangles: a vertex, taken into the base frame
    (base_rot.T @ (x - base_pos)), is inside when the BSP tree puts it in a solid leaf
    (the early-out grid skips the walk for most, ``bsp.bsp_cell_node``); its depth is
    then its distance to the nearest triangle (the hierarchy of :class:`MeshSurface`).
    Cost: one grid look-up per vertex, a tree walk for those near the body, a distance
    query only for those inside (docs/BENCHMARKS.md, "Penetration against the mesh").

    Args:
        vertex_pos: [m] (V, 3), world; any float dtype. vertex_inv_mass: (V,).
        partition_vertex_offsets: (P+1,). base_rot (3, 3), base_pos [m] (3,).
        node_plane ... cell_node: the :class:`~sim.kernels.bsp.BspTree` fields.
        tri ... order: the :class:`MeshSurface` fields.
        out_depth: (P,) float64, outputs: the largest depth [m] in each partition (0 when
            no vertex is inside).
    """
    for p in prange(partition_vertex_offsets.shape[0] - 1):
        stack = np.empty(_BVH_STACK, dtype=np.int64)
        worst = 0.0
        for v in range(partition_vertex_offsets[p], partition_vertex_offsets[p + 1]):
            if vertex_inv_mass[v] <= 0.0:
                continue  # roots are kinematic and sit on the surface
            dx = float(vertex_pos[v, 0]) - base_pos[0]
            dy = float(vertex_pos[v, 1]) - base_pos[1]
            dz = float(vertex_pos[v, 2]) - base_pos[2]
            x = base_rot[0, 0] * dx + base_rot[1, 0] * dy + base_rot[2, 0] * dz
            y = base_rot[0, 1] * dx + base_rot[1, 1] * dy + base_rot[2, 1] * dz
            z = base_rot[0, 2] * dx + base_rot[1, 2] * dy + base_rot[2, 2] * dz
            node = bsp_cell_node(cell_origin, cell_inv_size, cell_node, x, y, z)
            if node < 0 or not _classify_from(node_plane, node_front, node_back, node, x, y, z):
                continue
            d2, _ = _closest_distance2(
                x, y, z, tri, node_lo, node_hi, node_child, node_start, node_count, order,
                np.inf, stack,
            )  # fmt: skip
            worst = max(worst, np.sqrt(d2))
        out_depth[p] = worst  # outputs


# ---------------------------------------------------------------- the grid's own error


@njit(cache=True, nogil=True, error_model="numpy")
def _march_to_zero(sdf_origin, sdf_spacing, sdf_values, x, y, z, dx, dy, dz, reach):
    """The first t in (0, reach] where phi(x + t d) <= 0 [m] (d unit), from steps of
    spacing / 4 and 40 bisections; ``reach`` if there is none."""
    h = 0.25 * sdf_spacing
    t0 = 0.0
    for s in range(1, max(1, int(np.ceil(reach / h))) + 1):
        t1 = min(s * h, reach)
        if (
            sdf_sample(sdf_origin, sdf_spacing, sdf_values, x + t1 * dx, y + t1 * dy, z + t1 * dz)
            <= 0.0
        ):
            lo, hi = t0, t1
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                pm = sdf_sample(
                    sdf_origin, sdf_spacing, sdf_values, x + mid * dx, y + mid * dy, z + mid * dz
                )
                if pm > 0.0:
                    lo = mid
                else:
                    hi = mid
            return 0.5 * (lo + hi)
        t0 = t1
    return reach


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def measure_sdf_error(
    sdf_origin: np.ndarray, sdf_spacing: float, sdf_values: np.ndarray,
    points: np.ndarray, normals: np.ndarray, reach: float,
    out_error: np.ndarray,
) -> None:  # fmt: skip
    """How far the grid misplaces the surface [m] at each point of the true surface.

    Where the grid puts the point outside (phi > 0), the grid's surface lies inside the
    mesh there: the error is the distance to the grid's zero level set, not |phi|. |phi|
    is that distance only where the interpolant's gradient has unit length; at sharp
    edges and thin parts (where trilinear interpolation of a distance field flattens,
    and where the collider's errors are) it is short and |phi| understates how deep hair
    can sink before the grid sees it, and a part thinner than a cell may have no zero
    level set at all (the error is then ``reach``: at least that). The collider's contact
    surface is a level set (phi = margin), so this displacement is what decides whether
    hair it holds at the margin ends up inside the mesh. The distance is the shorter of
    two marches (:func:`_march_to_zero`): along the inward normal, and down the
    interpolant's gradient (near an edge that the grid rounds off, the normal of one face
    runs parallel to the other and may stay in the rounded zone).

    Where the grid puts the point inside (phi <= 0) the error is |phi|, the value error:
    the grid's surface lies outside the mesh and only holds hair farther off. A march
    would be wrong there: in a concave crease the outward normal of one side runs into
    the facing side, and the line may never leave what the grid calls inside.

    Args:
        sdf_origin, sdf_spacing, sdf_values: the :class:`SdfGrid` fields.
        points: [m] (n, 3) points on the mesh; normals: (n, 3) unit outward normals there.
        reach: [m] the farthest the level set is looked for.
        out_error: (n,) float64, outputs: the error [m] (<= reach).
    """
    g = 0.5 * sdf_spacing  # central-difference step of the gradient (as the push-out's)
    for i in prange(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        phi0 = sdf_sample(sdf_origin, sdf_spacing, sdf_values, x, y, z)
        if phi0 <= 0.0:
            out_error[i] = min(-phi0, reach)  # outputs
            continue
        best = _march_to_zero(
            sdf_origin, sdf_spacing, sdf_values, x, y, z,
            -normals[i, 0], -normals[i, 1], -normals[i, 2], reach,
        )  # fmt: skip
        gx = sdf_sample(sdf_origin, sdf_spacing, sdf_values, x + g, y, z) - sdf_sample(
            sdf_origin, sdf_spacing, sdf_values, x - g, y, z
        )
        gy = sdf_sample(sdf_origin, sdf_spacing, sdf_values, x, y + g, z) - sdf_sample(
            sdf_origin, sdf_spacing, sdf_values, x, y - g, z
        )
        gz = sdf_sample(sdf_origin, sdf_spacing, sdf_values, x, y, z + g) - sdf_sample(
            sdf_origin, sdf_spacing, sdf_values, x, y, z - g
        )
        norm = np.sqrt(gx * gx + gy * gy + gz * gz)
        if norm > 0.0:
            down = _march_to_zero(
                sdf_origin, sdf_spacing, sdf_values, x, y, z,
                -gx / norm, -gy / norm, -gz / norm, best,
            )  # fmt: skip
            best = min(best, down)
        out_error[i] = best  # outputs


@dataclass(frozen=True, eq=False)
class SdfFit:
    """A grid chosen for a margin, with its measured error (:func:`fit_sdf_grid`).

    Attributes:
        grid: the grid.
        error_max, error_median: [m] the largest and the median distance from the
            sampled surface points to the grid's zero level set (:func:`measure_sdf_error`).
        resolution: nodes along the grid's longest axis.
        target: [m] the error aimed for (below it, the grid is accepted).
        margin: [m] the collision margin: an error at or above it is a warning.
        max_cells: the node count the grid was allowed.
    """

    grid: SdfGrid
    error_max: float
    error_median: float
    resolution: int
    target: float
    margin: float
    max_cells: int

    @property
    def fits(self) -> bool:
        """Is the largest error below the margin (hair kept off the true surface)?"""
        return self.error_max < self.margin

    def warning(self) -> str | None:
        """The warning to give before a run when the grid does not fit, else None."""
        if self.fits:
            return None
        cells = int(np.prod(self.grid.shape))
        return (
            f"base.collision: the signed-distance grid misplaces the surface by up to "
            f"{self.error_max * 1e3:.3g} mm (median {self.error_median * 1e3:.3g} mm), not "
            f"below the margin {self.margin * 1e3:.3g} mm, at the largest grid "
            f"base.sdf_max_cells = {self.max_cells} allows ({self.resolution} nodes along the "
            f"longest axis, {cells} nodes): hair may enter the mesh; raise "
            f'base.sdf_max_cells, raise base.margin, or use collision = "bsp"'
        )


def sdf_cell_count(mesh: MeshData, resolution: int, pad: float) -> int:
    """Nodes of the grid :func:`build_sdf_grid` makes at ``resolution``."""
    _, _, shape = _grid_layout(np.asarray(mesh.vertices, dtype=np.float64), resolution, pad)
    return int(np.prod(shape))


def fit_sdf_grid(
    mesh: MeshData,
    *,
    margin: float,
    pad: float,
    max_cells: int,
    points: np.ndarray,
    normals: np.ndarray,
    bsp: BspTree | None = None,
    start: int = SDF_START_RESOLUTION,
) -> SdfFit:
    """The coarsest grid (from ``start`` nodes along the longest axis, finer as needed)
    whose measured error is below ``SDF_ERROR_TARGET x margin``, within ``max_cells``.

    The error is measured at ``points`` of the true surface (:func:`measure_sdf_error`).
    Each refinement assumes the error shrinks like the spacing (first order, what a
    sharp edge gives; smooth parts converge faster), so it scales the resolution by
    error / target (x 1.2), capped at the largest resolution within ``max_cells``; at
    most ``SDF_FIT_BUILDS`` grids are built.

    Args:
        mesh: the closed collision mesh. margin: [m] the collision margin (> 0).
        pad: [m] as for :func:`build_sdf_grid`. max_cells: the most grid nodes allowed.
        points, normals: [m] (n, 3) sampled points of the surface and unit normals.
        bsp: the mesh's tree, where one is built already.
        start: the first resolution tried.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if bsp is None:
        bsp = build_bsp_tree(vertices, np.asarray(mesh.faces, dtype=np.int64))
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    # a mesh whose areas overflow gives non-finite samples: the grid cannot be judged there
    finite = np.all(np.isfinite(points), axis=1) & np.all(np.isfinite(normals), axis=1)
    points = np.ascontiguousarray(points[finite])
    normals = np.ascontiguousarray(normals[finite])
    target = SDF_ERROR_TARGET * margin
    lo, hi = 4, 4
    while sdf_cell_count(mesh, hi * 2, pad) <= max_cells and hi < 1 << 16:
        hi *= 2
    lo = hi  # the largest resolution within max_cells lies in [hi, 2 hi)
    step = hi // 2
    while step >= 1:
        if sdf_cell_count(mesh, lo + step, pad) <= max_cells:
            lo += step
        step //= 2
    largest = lo
    resolution = min(max(4, start), largest)
    error = np.empty(len(points))
    for build in range(SDF_FIT_BUILDS):
        grid = build_sdf_grid(mesh, resolution=resolution, pad=pad, bsp=bsp)
        measure_sdf_error(grid.origin, grid.spacing, grid.values, points, normals, pad, error)
        error_max = float(error.max()) if len(error) else 0.0
        if error_max < target or resolution >= largest or build == SDF_FIT_BUILDS - 1:
            break
        want = int(np.ceil(resolution * 1.2 * error_max / target))
        resolution = min(largest, max(want, resolution + 1))
    return SdfFit(
        grid=grid,
        error_max=error_max,
        error_median=float(np.median(error)) if len(error) else 0.0,
        resolution=resolution,
        target=target,
        margin=float(margin),
        max_cells=int(max_cells),
    )


# ---------------------------------------------------------------- collision kernels


@njit(cache=True, nogil=True, error_model="numpy")
def sdf_sample(
    sdf_origin: np.ndarray, sdf_spacing: float, sdf_values: np.ndarray, x: float, y: float, z: float
) -> float:
    """Trilinear interpolation of the grid at (x, y, z) [m]; the point is clamped to the
    grid box, so outside it the value of the nearest boundary point is returned."""
    nx, ny, nz = sdf_values.shape
    u = min(max((x - sdf_origin[0]) / sdf_spacing, 0.0), nx - 1.0)
    v = min(max((y - sdf_origin[1]) / sdf_spacing, 0.0), ny - 1.0)
    w = min(max((z - sdf_origin[2]) / sdf_spacing, 0.0), nz - 1.0)
    i = min(int(u), nx - 2)
    j = min(int(v), ny - 2)
    k = min(int(w), nz - 2)
    fu, fv, fw = u - i, v - j, w - k
    c00 = sdf_values[i, j, k] * (1.0 - fu) + sdf_values[i + 1, j, k] * fu
    c10 = sdf_values[i, j + 1, k] * (1.0 - fu) + sdf_values[i + 1, j + 1, k] * fu
    c01 = sdf_values[i, j, k + 1] * (1.0 - fu) + sdf_values[i + 1, j, k + 1] * fu
    c11 = sdf_values[i, j + 1, k + 1] * (1.0 - fu) + sdf_values[i + 1, j + 1, k + 1] * fu
    c0 = c00 * (1.0 - fv) + c10 * fv
    c1 = c01 * (1.0 - fv) + c11 * fv
    return c0 * (1.0 - fw) + c1 * fw


@njit(cache=True, nogil=True, error_model="numpy")
def _sdf_push(sdf_origin, sdf_spacing, sdf_values, x, y, z, margin):
    """(x, y, z) moved out to the level set phi = margin by Newton steps along the
    normalised gradient, and the last gradient's direction (0 if it took no step)."""
    h = 0.5 * sdf_spacing  # central-difference step of the interpolant's gradient
    tol = _PUSH_TOLERANCE * sdf_spacing
    nx, ny, nz = 0.0, 0.0, 0.0
    for _ in range(_PUSH_ITERATIONS):
        phi = sdf_sample(sdf_origin, sdf_spacing, sdf_values, x, y, z)
        if phi >= margin - tol:
            break
        gx = sdf_sample(sdf_origin, sdf_spacing, sdf_values, x + h, y, z) - sdf_sample(
            sdf_origin, sdf_spacing, sdf_values, x - h, y, z
        )
        gy = sdf_sample(sdf_origin, sdf_spacing, sdf_values, x, y + h, z) - sdf_sample(
            sdf_origin, sdf_spacing, sdf_values, x, y - h, z
        )
        gz = sdf_sample(sdf_origin, sdf_spacing, sdf_values, x, y, z + h) - sdf_sample(
            sdf_origin, sdf_spacing, sdf_values, x, y, z - h
        )
        g = np.sqrt(gx * gx + gy * gy + gz * gz)
        if g <= 0.0:
            break  # flat spot (e.g. a medial plane): no direction to go
        nx, ny, nz = gx / g, gy / g, gz / g
        step = (margin - phi) / g
        x += step * gx
        y += step * gy
        z += step * gz
    return x, y, z, nx, ny, nz


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _push_sdf(collider, scratch, lx, ly, lz, it, px, py, pz):
    """The push-out of the sweep (sim.kernels.sweep) for the local point l: none outside
    the grid box or where phi >= margin, else `_sdf_push` (counted if it moved), whose
    last gradient is the contact normal. (The parent p is not used: the push follows the
    field's gradient, which leads to the nearest surface.)"""
    sdf_origin, sdf_spacing, sdf_values, margin, hi_x, hi_y, hi_z = collider
    if not (
        sdf_origin[0] <= lx <= hi_x
        and sdf_origin[1] <= ly <= hi_y
        and sdf_origin[2] <= lz <= hi_z
        and sdf_sample(sdf_origin, sdf_spacing, sdf_values, lx, ly, lz) < margin
    ):
        return False, 0.0, lx, ly, lz, 0.0, 0.0, 0.0
    x, y, z, nx, ny, nz = _sdf_push(sdf_origin, sdf_spacing, sdf_values, lx, ly, lz, margin)
    dx, dy, dz = x - lx, y - ly, z - lz
    moved = np.sqrt(dx * dx + dy * dy + dz * dz)
    return moved > 0.0, moved, x, y, z, nx, ny, nz


@njit(cache=True, nogil=True, error_model="numpy")
def _sdf(sdf_origin, sdf_spacing, sdf_values, margin):
    """The collider tuple of _push_sdf: the grid, margin [m] and the grid box's far corner."""
    nx, ny, nz = sdf_values.shape
    hi_x = sdf_origin[0] + (nx - 1) * sdf_spacing
    hi_y = sdf_origin[1] + (ny - 1) * sdf_spacing
    hi_z = sdf_origin[2] + (nz - 1) * sdf_spacing
    return sdf_origin, sdf_spacing, sdf_values, margin, hi_x, hi_y, hi_z


_collide, _collide_constrain = make_collider_kernels(_push_sdf)


@njit(cache=True, nogil=True, error_model="numpy")
def collide_constrain_sdf(
    strand_offsets: np.ndarray, partition_strand_offsets: np.ndarray,
    vertex_inv_mass: np.ndarray, segment_rest_length: np.ndarray,
    base_rot: np.ndarray, base_pos: np.ndarray,
    sdf_origin: np.ndarray, sdf_spacing: float, sdf_values: np.ndarray, margin: float,
    iterations: int, length_tolerance: float, inv_h: float,
    vertex_pos: np.ndarray, vertex_vel: np.ndarray,
    out_depth: np.ndarray, out_count: np.ndarray, out_bad: np.ndarray,
) -> int:  # fmt: skip
    """The post-step stages with an SDF collider, one strand at a time in one pass: the
    root-to-tip sweep of :func:`collide_sdf`'s push-out and the length step (as
    ``bsp.collide_constrain_bsp``), then v += (x - x_before) * inv_h and the non-finite
    flag. Arguments as there, with the :class:`SdfGrid` fields for the tree's; returns
    the number of strands flagged in ``out_bad``."""
    grid = _sdf(sdf_origin, sdf_spacing, sdf_values, margin)
    return _collide_constrain(
        grid, strand_offsets, partition_strand_offsets, vertex_inv_mass, segment_rest_length,
        base_rot, base_pos, iterations, length_tolerance, margin, inv_h, vertex_pos,
        vertex_vel, out_depth, out_count, out_bad,
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def collide_sdf(
    vertex_pos: np.ndarray, vertex_inv_mass: np.ndarray, partition_vertex_offsets: np.ndarray,
    base_rot: np.ndarray, base_pos: np.ndarray,
    sdf_origin: np.ndarray, sdf_spacing: float, sdf_values: np.ndarray, margin: float,
    out_depth: np.ndarray, out_count: np.ndarray,
) -> None:  # fmt: skip
    """Push vertices closer than ``margin`` to the surface (or inside) out to phi = margin.

    Each free vertex (inv_mass > 0) is taken into the base frame,
    local = base_rot.T @ (x - base_pos). Vertices outside the grid box are left alone
    (the grid's ``pad`` must exceed ``margin``). Where the interpolated phi < margin, the
    vertex moves by -(phi - margin) along the normalised gradient (central differences
    of the trilinear interpolant, step spacing / 2), repeated (Newton) until phi reaches
    margin or 8 steps are done (usually 2-3); the result goes back to world coordinates.

    Args:
        sdf_origin, sdf_spacing, sdf_values: the :class:`SdfGrid` fields.
        margin: [m] skin thickness: the contact surface is the level set phi = margin.
        vertex_pos, vertex_inv_mass, partition_vertex_offsets, base_rot, base_pos,
            out_depth, out_count: as for ``bsp.collide_bsp``.
    """
    grid = _sdf(sdf_origin, sdf_spacing, sdf_values, margin)
    _collide(
        grid, vertex_pos, vertex_inv_mass, partition_vertex_offsets, base_rot, base_pos,
        out_depth, out_count,
    )  # fmt: skip
