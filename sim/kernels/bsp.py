"""Solid-leaf BSP tree of a closed triangle mesh, and collision against it.

The tree is built once per scene in NumPy (:func:`build_bsp_tree`) into flat arrays;
the Numba kernels classify points (:func:`bsp_classify_point`), cast rays from inside
to the first solid-to-empty crossing (:func:`bsp_ray_exit`) and push penetrating hair
vertices out: in the strand sweep first back through the face a vertex came in by, else
(and in :func:`collide_bsp`) along the cheapest of a few directions.

Tree layout (Thibault & Naylor 1987, "Set operations on polyhedra using binary space
partitioning trees"; Ericson 2005, "Real-Time Collision Detection", section 8.4):
node i has the plane ``node_plane[i] = (nx, ny, nz, d)`` (unit normal, n.x = d); the
front half-space n.x - d > 0 is outside for outward normals. ``node_front[i]`` and
``node_back[i]`` are child indices (>= 0) or leaves: :data:`BSP_EMPTY` (-1, outside)
or :data:`BSP_SOLID` (-2, inside). Node 0 is the root.

Most hair vertices are far from the body, so the tree also carries a coarse grid of
cells over the body's bounds (:attr:`BspTree.cell_node`): a cell is -1 only when every
point of it is outside the solid (no triangle comes within a thousandth of a cell of it
and its centre is outside, or the whole cell lies in one EMPTY leaf), and the collision
kernels skip the tree walk for points in such a cell or outside the grid. Other cells
hold the deepest node that the walk of every point in the cell passes, and walks start
there. Both are exact: they never skip a point the tree puts inside and a walk from the
cell's node ends in the leaf a walk from the root ends in, so they change no result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit, prange

from sim.kernels.sweep import make_collider_kernels

if TYPE_CHECKING:
    from sim.bases.mesh import MeshData

__all__ = [
    "BSP_CELL_COUNT",
    "BSP_EMPTY",
    "BSP_EPS",
    "BSP_MAX_DEPTH",
    "BSP_SOLID",
    "BspTree",
    "bsp_cell_index",
    "bsp_cell_node",
    "bsp_classify_point",
    "bsp_classify_points",
    "bsp_push_directions",
    "bsp_ray_exit",
    "build_bsp",
    "build_bsp_tree",
    "collide_bsp",
    "collide_constrain_bsp",
    "default_directions",
]

BSP_EMPTY = -1
"""Leaf code: outside the solid."""
BSP_SOLID = -2
"""Leaf code: inside the solid."""
BSP_EPS = 1e-9
"""[m] a point with n.x - d >= -BSP_EPS goes to the front (outside) side, so points on a
face plane classify the same way every time (as outside)."""
BSP_MAX_DEPTH = 256
"""Largest tree depth; the kernels' traversal stacks have this many entries."""
BSP_CELL_COUNT = 160
"""Cells of the early-out grid along the longest side of the mesh's bounding box."""

# Far bound [m] of rays cast by collide_bsp: "no exit found" if none before it.
_FAR = 1e30
# Extra ray casts from the landing point when it is still inside (thin gaps).
_RECAST_COUNT = 4
# [m] a plane at least this much farther than a cell's box cannot be reached by a point
# of it, whatever the rounding (which is ~1e-16 m here) and BSP_EPS
_CELL_SLACK = 1e-6


@dataclass(frozen=True, eq=False)
class BspTree:
    """A solid-leaf BSP tree in flat arrays (see the module docstring for the layout).

    Attributes:
        node_plane: shape (node_count, 4), float64: unit normal and offset d [m].
        node_front: shape (node_count,), int64: front child, or a leaf code < 0.
        node_back: shape (node_count,), int64: back child, or a leaf code < 0.
        depth: number of planes on the longest root-to-leaf path.
        cell_origin: [m], shape (3,), float64: the low corner of cell (0, 0, 0).
        cell_inv_size: [1/m] one over the cells' edge length.
        cell_node: shape (nx, ny, nz), int32: -1 where every point of the cell is
            outside the solid, else a node that every walk of a point in the cell passes
            (:func:`bsp_cell_node`). The grid covers the mesh's bounding box and one
            cell more on each side.
    """

    node_plane: np.ndarray
    node_front: np.ndarray
    node_back: np.ndarray
    depth: int
    cell_origin: np.ndarray
    cell_inv_size: float
    cell_node: np.ndarray

    @property
    def node_count(self) -> int:
        """Number of interior nodes (planes)."""
        return int(self.node_plane.shape[0])


def _split_triangles(
    tri: np.ndarray, dist: np.ndarray, keep_front: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Clip triangles to one side of a plane (Sutherland-Hodgman), fan-triangulated.

    Args:
        tri: shape (S, 3, 3) triangles that straddle the plane.
        dist: shape (S, 3) signed distances of their corners, snapped to 0 within eps.
        keep_front: keep the part with dist >= 0 (else dist <= 0).

    Returns:
        shape (S', 3, 3): one or two triangles per input, winding preserved, and
        shape (S',): the input row of each.
    """
    s = tri.shape[0]
    cand = np.empty((s, 6, 3))
    mask = np.empty((s, 6), dtype=bool)
    side = dist >= 0 if keep_front else dist <= 0
    for k in range(3):
        a, b = tri[:, k], tri[:, (k + 1) % 3]
        da, db = dist[:, k], dist[:, (k + 1) % 3]
        cand[:, 2 * k] = a
        mask[:, 2 * k] = side[:, k]
        crossing = da * db < 0
        t = np.divide(da, da - db, out=np.zeros_like(da), where=crossing)
        cand[:, 2 * k + 1] = a + t[:, None] * (b - a)
        mask[:, 2 * k + 1] = crossing
    order = np.argsort(~mask, axis=1, kind="stable")
    poly = np.take_along_axis(cand, order[:, :, None], axis=1)
    count = mask.sum(axis=1)
    first = poly[:, [0, 1, 2]]
    quad = count >= 4
    second = poly[quad][:, [0, 2, 3]]
    rows = np.concatenate([np.arange(s), np.flatnonzero(quad)])
    return np.concatenate([first, second]), rows


def _partition(
    pieces: np.ndarray,
    pid: np.ndarray,
    normal: np.ndarray,
    n: np.ndarray,
    off: float,
    plane_id: int,
    eps: float,
    min_area2: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sort pieces to the front and back of the plane n.x = off, splitting straddlers.

    With ``plane_id >= 0`` (a face plane) pieces in the plane are consumed: they lie on
    the boundary between the two cells. With ``plane_id < 0`` (a free plane) they go to
    the side their own normal faces, so they are still used as splitters later.

    Returns:
        front pieces (M1, 3, 3), their plane ids (M1,), back pieces, their plane ids.
    """
    dist = pieces @ n - off
    dist[np.abs(dist) <= eps] = 0.0
    pos = (dist > 0).any(axis=1)
    neg = (dist < 0).any(axis=1)
    go_front = pos & ~neg
    go_back = neg & ~pos
    split = pos & neg
    if plane_id >= 0:
        on_plane = pid == plane_id
        go_front &= ~on_plane
        go_back &= ~on_plane
        split &= ~on_plane
    else:
        coplanar = ~pos & ~neg
        facing = normal[pid] @ n > 0
        go_front |= coplanar & facing
        go_back |= coplanar & ~facing
    front_p, front_id = [pieces[go_front]], [pid[go_front]]
    back_p, back_id = [pieces[go_back]], [pid[go_back]]
    if np.any(split):
        st, sd, sid = pieces[split], dist[split], pid[split]
        for keep, out_p, out_id in ((True, front_p, front_id), (False, back_p, back_id)):
            part, rows = _split_triangles(st, sd, keep)
            c = np.cross(part[:, 1] - part[:, 0], part[:, 2] - part[:, 0])
            ok = np.einsum("ij,ij->i", c, c) > min_area2  # drop slivers of zero area
            out_p.append(part[ok])
            out_id.append(sid[rows][ok])
    return (
        np.concatenate(front_p),
        np.concatenate(front_id),
        np.concatenate(back_p),
        np.concatenate(back_id),
    )


def build_bsp_tree(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    free_split_above: int = 64,
    candidate_count: int = 12,
    split_weight: float = 3.0,
    seed: int = 0,
    cell_count: int = BSP_CELL_COUNT,
) -> BspTree:
    """Build a solid-leaf BSP tree of a closed, outward-oriented triangle mesh.

    Nodes with more than ``free_split_above`` pieces are cut like a kd-tree: an
    axis-aligned plane through the median piece centroid along the widest axis (face
    planes alone give a chain as deep as the face count on convex parts, since all
    other faces lie behind each face plane). Smaller nodes are cut by face planes: of
    ``candidate_count`` faces drawn at random (seeded) from the node's pieces, the one
    with the lowest ``split_weight * straddling + |front - back|`` wins. Straddling
    pieces are split. Pieces in a face plane are consumed at that node (they bound
    both cells); pieces in a free plane go to the side their normal faces. An empty
    front side of a face plane is an EMPTY leaf, an empty back side a SOLID leaf
    (the cell touches the splitting face from its outer or inner side, and holds no
    surface, so it is all outside or all inside).

    Args:
        vertices: [m], shape (N, 3).
        faces: shape (F, 3), int; counter-clockwise seen from outside. The mesh must be
            closed (see ``sim.bases.mesh.check_closed``), else the tree is meaningless.
        free_split_above: node size above which axis-aligned planes are used.
        candidate_count: faces scored per face-plane node.
        split_weight: cost of a split relative to one unit of imbalance.
        seed: seed of the candidate sampling (the tree is deterministic for a seed).
        cell_count: cells of the early-out grid along the longest side of the bounds.

    Returns:
        :class:`BspTree`.

    Raises:
        ValueError: no non-degenerate faces, or the tree would exceed BSP_MAX_DEPTH.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(cross, axis=1)
    good = length > 0
    if not np.any(good):
        raise ValueError("build_bsp_tree: the mesh has no non-degenerate faces")
    tri = tri[good]
    normal = cross[good] / length[good, None]
    offset = np.einsum("ij,ij->i", normal, tri.mean(axis=1))
    diag = float(np.linalg.norm(np.ptp(tri.reshape(-1, 3), axis=0)))
    eps = 1e-9 * diag
    min_area2 = (1e-12 * diag) ** 2
    rng = np.random.default_rng(seed)
    axes = np.eye(3)

    planes: list[np.ndarray] = []
    fronts: list[int] = []
    backs: list[int] = []
    max_depth = 0
    # Work items: (pieces (M,3,3), plane ids (M,), parent node, is_front, depth)
    stack = [(tri, np.arange(tri.shape[0]), -1, True, 0)]
    while stack:
        pieces, pid, parent, is_front, depth = stack.pop()
        if pieces.shape[0] == 0:
            # Only face-plane splits leave a side empty (free splits never do).
            (fronts if is_front else backs)[parent] = BSP_EMPTY if is_front else BSP_SOLID
            continue
        node = len(planes)
        if parent >= 0:
            (fronts if is_front else backs)[parent] = node
        depth += 1
        max_depth = max(max_depth, depth)
        if depth >= BSP_MAX_DEPTH:
            raise ValueError(
                f"build_bsp_tree: tree depth reached {BSP_MAX_DEPTH}; the mesh may be "
                f"degenerate or too large"
            )
        m = pieces.shape[0]
        parts = None
        if m > free_split_above:
            centroid = pieces.mean(axis=1)
            axis = int(np.argmax(np.ptp(pieces.reshape(-1, 3), axis=0)))
            off = float(np.median(centroid[:, axis]))
            n = axes[axis]
            parts = _partition(pieces, pid, normal, n, off, -1, eps, min_area2)
            if parts[0].shape[0] == 0 or parts[2].shape[0] == 0:
                parts = None  # all on one side: use a face plane here
        if parts is None:
            cand = np.unique(pid[rng.integers(0, m, size=min(candidate_count, m))])
            if cand.shape[0] > 1:
                d = np.einsum("mkj,cj->cmk", pieces, normal[cand]) - offset[cand, None, None]
                pos = (d > eps).any(axis=2)
                neg = (d < -eps).any(axis=2)
                straddle = (pos & neg).sum(axis=1)
                front = (pos & ~neg).sum(axis=1)
                back = (neg & ~pos).sum(axis=1)
                best = int(np.argmin(split_weight * straddle + np.abs(front - back)))
            else:
                best = 0
            plane = int(cand[best])
            n, off = normal[plane], float(offset[plane])
            parts = _partition(pieces, pid, normal, n, off, plane, eps, min_area2)
        planes.append(np.array([n[0], n[1], n[2], off]))
        fronts.append(BSP_EMPTY)
        backs.append(BSP_SOLID)
        front_p, front_id, back_p, back_id = parts
        stack.append((back_p, back_id, node, False, depth))
        stack.append((front_p, front_id, node, True, depth))

    node_plane = np.array(planes, dtype=np.float64).reshape(-1, 4)
    node_front = np.array(fronts, dtype=np.int64)
    node_back = np.array(backs, dtype=np.int64)
    cell_origin, cell_size, cell_node = _build_cell_grid(
        node_plane, node_front, node_back, tri, cell_count
    )
    return BspTree(
        node_plane=node_plane,
        node_front=node_front,
        node_back=node_back,
        depth=max_depth,
        cell_origin=cell_origin,
        cell_inv_size=1.0 / cell_size,
        cell_node=cell_node,
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _mark_surface_cells(tri, origin, size, pad, flag):  # outputs: flag (nx, ny, nz)
    """Set the cells that a triangle may touch: those in its bounding box (plus a cell)
    whose box, grown by ``pad``, meets the triangle's plane. A superset of the cells the
    triangle meets (a box and a triangle meet only if their bounding boxes and the box
    and the plane do)."""
    shape = flag.shape
    for t in range(tri.shape[0]):
        ax, ay, az = tri[t, 0, 0], tri[t, 0, 1], tri[t, 0, 2]
        ux, uy, uz = tri[t, 1, 0] - ax, tri[t, 1, 1] - ay, tri[t, 1, 2] - az
        vx, vy, vz = tri[t, 2, 0] - ax, tri[t, 2, 1] - ay, tri[t, 2, 2] - az
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        reach = (0.5 * size + pad) * (abs(nx) + abs(ny) + abs(nz))
        lo = np.empty(3, dtype=np.int64)
        hi = np.empty(3, dtype=np.int64)
        for k in range(3):
            cmin = min(tri[t, 0, k], tri[t, 1, k], tri[t, 2, k]) - pad
            cmax = max(tri[t, 0, k], tri[t, 1, k], tri[t, 2, k]) + pad
            lo[k] = max(0, int(np.floor((cmin - origin[k]) / size)) - 1)
            hi[k] = min(shape[k] - 1, int(np.floor((cmax - origin[k]) / size)) + 1)
        for i in range(lo[0], hi[0] + 1):
            cx = origin[0] + (i + 0.5) * size - ax
            for j in range(lo[1], hi[1] + 1):
                cy = origin[1] + (j + 0.5) * size - ay
                for k in range(lo[2], hi[2] + 1):
                    cz = origin[2] + (k + 0.5) * size - az
                    if abs(nx * cx + ny * cy + nz * cz) <= reach:
                        flag[i, j, k] = 1


@njit(cache=True, nogil=True, error_model="numpy")
def _find_cell_nodes(
    node_plane, node_front, node_back, origin, size, pad, flag, cell_node
):  # outputs: cell_node (nx, ny, nz)
    """For each flagged cell, walk down while the cell's box grown by ``pad`` (plus
    _CELL_SLACK) lies wholly on one side of the node's plane: the node where it first
    straddles one, -1 if the box lies in one EMPTY leaf, the leaf's parent if it lies in
    one SOLID leaf (so that the walk from there still names the parent). Unflagged
    cells get -1."""
    nx, ny, nz = flag.shape
    half = 0.5 * size + pad
    for i in range(nx):
        cx = origin[0] + (i + 0.5) * size
        for j in range(ny):
            cy = origin[1] + (j + 0.5) * size
            for k in range(nz):
                cz = origin[2] + (k + 0.5) * size
                if flag[i, j, k] == 0:
                    cell_node[i, j, k] = -1
                    continue
                node = 0
                parent = 0
                while node >= 0:
                    a, b, c = node_plane[node, 0], node_plane[node, 1], node_plane[node, 2]
                    s = a * cx + b * cy + c * cz - node_plane[node, 3]
                    reach = half * (abs(a) + abs(b) + abs(c)) + _CELL_SLACK
                    if -reach <= s <= reach:
                        break
                    parent = node
                    node = node_front[node] if s > 0.0 else node_back[node]
                if node >= 0:
                    cell_node[i, j, k] = node
                elif node == BSP_EMPTY:
                    cell_node[i, j, k] = -1
                else:
                    cell_node[i, j, k] = parent


def _build_cell_grid(
    node_plane: np.ndarray,
    node_front: np.ndarray,
    node_back: np.ndarray,
    tri: np.ndarray,
    cell_count: int,
) -> tuple[np.ndarray, float, np.ndarray]:
    """The early-out grid of :class:`BspTree` (origin [m], cell size [m], cell nodes).

    A cell that no triangle comes within ``1e-3`` cells of lies wholly on one side of
    the closed surface, so the tree classifies all of it as it classifies the centre:
    such a cell is -1 if its centre is outside. The others get their start node
    (:func:`_find_cell_nodes`). The pad is far above the rounding of a point's cell
    index, so a point assigned to a neighbouring cell by rounding is still inside that
    cell's padded box.
    """
    lo = tri.reshape(-1, 3).min(axis=0)
    hi = tri.reshape(-1, 3).max(axis=0)
    size = float((hi - lo).max()) / cell_count
    origin = lo - size
    shape = tuple(int(n) for n in np.ceil((hi - lo) / size).astype(np.int64) + 2)
    flag = np.zeros(shape, dtype=np.uint8)
    _mark_surface_cells(np.ascontiguousarray(tri), origin, size, 1e-3 * size, flag)
    free = np.flatnonzero(flag.reshape(-1) == 0)
    centre = origin + (np.array(np.unravel_index(free, shape)).T + 0.5) * size
    inside = np.empty(len(free), dtype=bool)
    bsp_classify_points(node_plane, node_front, node_back, centre, inside)
    flag.reshape(-1)[free[inside]] = 1
    cell_node = np.empty(shape, dtype=np.int32)
    _find_cell_nodes(node_plane, node_front, node_back, origin, size, 1e-3 * size, flag, cell_node)
    return origin, size, cell_node


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _plane_side(node_plane, node, x, y, z):
    """n.x - d of the point (x, y, z) [m] for node's plane: its signed distance (> 0 in
    front, outside)."""
    return (
        node_plane[node, 0] * x + node_plane[node, 1] * y + node_plane[node, 2] * z
        - node_plane[node, 3]
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def bsp_classify_point(
    node_plane: np.ndarray,
    node_front: np.ndarray,
    node_back: np.ndarray,
    x: float,
    y: float,
    z: float,
) -> bool:
    """Is the point (x, y, z) [m] inside the solid? Points within BSP_EPS of a plane go
    to its front (outside) side."""
    node = 0
    while node >= 0:
        s = _plane_side(node_plane, node, x, y, z)
        node = node_front[node] if s >= -BSP_EPS else node_back[node]
    return node == BSP_SOLID


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def bsp_classify_points(
    node_plane: np.ndarray,
    node_front: np.ndarray,
    node_back: np.ndarray,
    points: np.ndarray,
    out_inside: np.ndarray,
) -> None:
    """Classify many points: ``points`` [m] shape (n, 3) -> ``out_inside`` bool (n,)."""
    for i in prange(points.shape[0]):
        inside = bsp_classify_point(
            node_plane, node_front, node_back, points[i, 0], points[i, 1], points[i, 2]
        )
        out_inside[i] = inside  # outputs


@njit(cache=True, nogil=True, error_model="numpy")
def _ray_exit(
    node_plane,
    node_front,
    node_back,
    ox,
    oy,
    oz,
    dx,
    dy,
    dz,
    max_t,
    stack_node,
    stack_t0,
    stack_t1,
    stack_plane,
):
    """Front-to-back traversal of the leaves the ray o + t d, t in [0, max_t], crosses:
    (the entry t of the first EMPTY leaf, or max_t if there is none; the node whose plane
    the ray crosses there, -1 at t = 0 or none). The four stacks (BSP_MAX_DEPTH,) are
    scratch space."""
    top = 0
    node = 0
    t0 = 0.0
    t1 = max_t
    plane = -1
    while True:
        while node >= 0:
            nx = node_plane[node, 0]
            ny = node_plane[node, 1]
            nz = node_plane[node, 2]
            s0 = nx * ox + ny * oy + nz * oz - node_plane[node, 3]
            sd = nx * dx + ny * dy + nz * dz
            tc = -s0 / sd if sd != 0.0 else -1.0
            if sd != 0.0 and t0 < tc < t1:
                # The ray crosses this plane inside [t0, t1]: near side first.
                if sd < 0.0:
                    near, far = node_front[node], node_back[node]
                else:
                    near, far = node_back[node], node_front[node]
                stack_node[top] = far
                stack_t0[top] = tc
                stack_t1[top] = t1
                stack_plane[top] = node
                top += 1
                node = near
                t1 = tc
            else:
                s = s0 + sd * (0.5 * (t0 + t1))
                node = node_front[node] if s >= -BSP_EPS else node_back[node]
        if node == BSP_EMPTY:
            return t0, plane
        if top == 0:
            return max_t, -1
        top -= 1
        node = stack_node[top]
        t0 = stack_t0[top]
        t1 = stack_t1[top]
        plane = stack_plane[top]


@njit(cache=True, nogil=True, error_model="numpy")
def bsp_ray_exit(
    node_plane: np.ndarray,
    node_front: np.ndarray,
    node_back: np.ndarray,
    origin: np.ndarray,
    direction: np.ndarray,
    max_t: float,
) -> float:
    """Distance [m] along ``direction`` (unit, (3,)) from ``origin`` ((3,)) to the first
    solid-to-empty crossing; 0 if the origin is already outside, ``max_t`` if the ray
    stays inside up to ``max_t``. Allocates its scratch stacks: for batch use see
    :func:`collide_bsp`."""
    stack_node = np.empty(BSP_MAX_DEPTH, dtype=np.int64)
    stack_t0 = np.empty(BSP_MAX_DEPTH)
    stack_t1 = np.empty(BSP_MAX_DEPTH)
    stack_plane = np.empty(BSP_MAX_DEPTH, dtype=np.int64)
    t, _ = _ray_exit(
        node_plane,
        node_front,
        node_back,
        float(origin[0]),
        float(origin[1]),
        float(origin[2]),
        float(direction[0]),
        float(direction[1]),
        float(direction[2]),
        max_t,
        stack_node,
        stack_t0,
        stack_t1,
        stack_plane,
    )
    return t


@njit(cache=True, nogil=True, error_model="numpy")
def _push_distance(
    node_plane,
    node_front,
    node_back,
    x,
    y,
    z,
    dx,
    dy,
    dz,
    margin,
    max_t,
    stack_node,
    stack_t0,
    stack_t1,
    stack_plane,
):
    """(distance to move (x, y, z) along d so that it lands ``margin`` beyond the first
    exit and outside, >= max_t if that is not found before max_t; the node whose plane
    the ray leaves the solid by there, -1 if none)."""
    start = 0.0
    for _ in range(_RECAST_COUNT):
        t, plane = _ray_exit(
            node_plane,
            node_front,
            node_back,
            x + start * dx,
            y + start * dy,
            z + start * dz,
            dx,
            dy,
            dz,
            max_t - start,
            stack_node,
            stack_t0,
            stack_t1,
            stack_plane,
        )
        t += start
        if t + margin >= max_t:
            return max_t, -1
        land = t + margin
        if not bsp_classify_point(
            node_plane, node_front, node_back, x + land * dx, y + land * dy, z + land * dz
        ):
            return land, plane
        start = land  # landed in another solid part (a gap thinner than margin): go on
    return max_t, -1


@njit(cache=True, nogil=True, error_model="numpy")
def _push_limit(best, margin):
    """[m] a ray from a pushed point wins only if its exit is below best - margin: this
    bound on it leaves room for the rounding of best - margin, of the exit and of
    exit + margin (1e-9 relative, 1e-12 m absolute)."""
    return (best - margin) * (1.0 + 1e-9) + 1e-12


@njit(cache=True, nogil=True, error_model="numpy")
def _record_near_planes(
    node_plane, node_front, node_back, x, y, z, limit, path
):  # outputs: path (BSP_MAX_DEPTH, 4)
    """Walk the point (x, y, z) from the root and keep the planes of its path nearer to
    it than ``limit`` [m]: rows (nx, ny, nz, s) with s the signed distance as _ray_exit
    computes it for a ray from the point. Returns their number, or -1 if the point lies
    within 4 BSP_EPS of any plane of the path (then :func:`_cannot_exit_before` does not
    apply)."""
    count = 0
    clear = True
    reach = limit * (1.0 + 1e-12)  # |n.d| <= 1 up to rounding for unit n and d
    node = 0
    while node >= 0:
        s = _plane_side(node_plane, node, x, y, z)
        clear &= abs(s) > 4.0 * BSP_EPS
        if abs(s) < reach:
            path[count, 0] = node_plane[node, 0]
            path[count, 1] = node_plane[node, 1]
            path[count, 2] = node_plane[node, 2]
            path[count, 3] = s
            count += 1
        node = node_front[node] if s >= -BSP_EPS else node_back[node]
    return count if clear else -1


@njit(cache=True, nogil=True, error_model="numpy")
def _cannot_exit_before(path, count, dx, dy, dz, limit):
    """True if a ray along d from the recorded point cannot exit before ``limit``.

    The point lies in a SOLID leaf, the intersection of the half-spaces on its path; a
    ray from it stays in that leaf, and inside, until it crosses one of those planes.
    With the point clear of every plane, _ray_exit follows the point's path until the
    first such crossing t_c = -s / (n.d) (the same floating-point expressions), so the
    exit it returns is at least the smallest positive t_c. Planes farther than the
    limit were left out of ``path``: their t_c is beyond it for any d."""
    for i in range(count):
        sd = path[i, 0] * dx + path[i, 1] * dy + path[i, 2] * dz
        sv = path[i, 3]
        if sv * sd < 0.0 and abs(sv) < limit * abs(sd):
            return False
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def bsp_cell_index(ox, oy, oz, inv_size, nx, ny, nz, x, y, z):
    """(inside the early-out grid, cell indices i, j, k) of the point (x, y, z) [m] for a
    grid of nx x ny x nz cells of 1 / inv_size from (ox, oy, oz); a non-finite point is
    outside. Scalars only: the sweeps call it per vertex."""
    fx = (x - ox) * inv_size
    fy = (y - oy) * inv_size
    fz = (z - oz) * inv_size
    # & rather than `and`: no branch per comparison (NaN fails every one)
    inside = (fx >= 0.0) & (fx < nx) & (fy >= 0.0) & (fy < ny) & (fz >= 0.0) & (fz < nz)
    if not inside:
        return False, 0, 0, 0
    return True, int(fx), int(fy), int(fz)


@njit(cache=True, nogil=True, error_model="numpy")
def bsp_cell_node(
    cell_origin: np.ndarray,
    cell_inv_size: float,
    cell_node: np.ndarray,
    x: float,
    y: float,
    z: float,
) -> int:
    """-1 if the point (x, y, z) [m] is surely outside the solid (it lies outside the
    early-out grid or in a cell marked -1, see :class:`BspTree`), else the node its
    walk may start at. A non-finite point is outside too (the guard resets its strand)."""
    nx, ny, nz = cell_node.shape
    inside, i, j, k = bsp_cell_index(
        cell_origin[0], cell_origin[1], cell_origin[2], cell_inv_size, nx, ny, nz, x, y, z
    )
    return cell_node[i, j, k] if inside else -1


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _outward(node_plane, plane, dx, dy, dz):
    """The unit normal of node ``plane``'s plane, turned along d (a ray that leaves the
    solid by that plane crosses it outwards)."""
    nx, ny, nz = node_plane[plane, 0], node_plane[plane, 1], node_plane[plane, 2]
    if nx * dx + ny * dy + nz * dz < 0.0:
        return -nx, -ny, -nz
    return nx, ny, nz


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _push_bsp(collider, scratch, lx, ly, lz, it, px, py, pz):
    """The push-out of the sweep (sim.kernels.sweep) for the local point l with parent p:
    none unless the early-out grid says it may be inside and the walk from the cell's
    node ends in a solid leaf. Then, with a parent outside, out through the face its
    segment came in by: the ray from l towards p finds it, and l goes to ``margin`` above
    that face's plane at the crossing (`contact_length` then slides it along that plane
    to its length), so a taut strand over a thin rim (an ear) stays on its side instead
    of leaving by the rim's far side. Otherwise (no parent, a parent inside, or that
    landing inside another part) along the cheapest ray (`collide_bsp`) to margin beyond
    its exit, none if no ray finds one. The contact normal is the exit face's. (The walk
    and the ray loop are written out: a call with the tree's arrays costs more than the
    work of most vertices.)"""
    (
        node_plane, node_front, node_back, cell_origin, cell_inv_size, cell_node, directions,
        margin,
    ) = collider  # fmt: skip
    stack_node, stack_t0, stack_t1, stack_plane, path = scratch
    cx, cy, cz = cell_node.shape
    # bsp_cell_node, then the walk from the cell's node: leaf_parent is the node whose
    # SOLID child holds the point (its plane is a face plane the point lies behind), or -1
    # if the point is outside
    inside, ci, cj, ck = bsp_cell_index(
        cell_origin[0], cell_origin[1], cell_origin[2], cell_inv_size, cx, cy, cz, lx, ly, lz
    )
    node = cell_node[ci, cj, ck] if inside else -1
    leaf_parent = -1
    while node >= 0:
        sd = _plane_side(node_plane, node, lx, ly, lz)
        leaf_parent = node
        node = node_front[node] if sd >= -BSP_EPS else node_back[node]
    if node != BSP_SOLID or leaf_parent < 0:
        return False, 0.0, lx, ly, lz, 0.0, 0.0, 0.0
    # back along the segment (NaN p: no parent; the comparisons fail)
    ex, ey, ez = px - lx, py - ly, pz - lz
    reach = math.sqrt(ex * ex + ey * ey + ez * ez)
    if reach > 0.0:
        ex, ey, ez = ex / reach, ey / reach, ez / reach
        t, plane = _ray_exit(
            node_plane, node_front, node_back, lx, ly, lz, ex, ey, ez, reach, stack_node,
            stack_t0, stack_t1, stack_plane,
        )  # fmt: skip
        if t < reach and plane >= 0:
            nx, ny, nz = _outward(node_plane, plane, ex, ey, ez)
            # along the face's normal to margin above its plane
            up = margin + t * (nx * ex + ny * ey + nz * ez)
            x = lx + up * nx
            y = ly + up * ny
            z = lz + up * nz
            if not bsp_classify_point(node_plane, node_front, node_back, x, y, z):
                moved = math.sqrt((x - lx) ** 2 + (y - ly) ** 2 + (z - lz) ** 2)
                return True, moved, x, y, z, nx, ny, nz
    bx = node_plane[leaf_parent, 0]
    by = node_plane[leaf_parent, 1]
    bz = node_plane[leaf_parent, 2]
    best, best_plane = _push_distance(
        node_plane, node_front, node_back, lx, ly, lz, bx, by, bz, margin, _FAR, stack_node,
        stack_t0, stack_t1, stack_plane,
    )  # fmt: skip
    # most other rays cannot leave the point's leaf before best
    limit = _push_limit(best, margin)
    near = _record_near_planes(node_plane, node_front, node_back, lx, ly, lz, limit, path)
    for k in range(directions.shape[0]):
        dx = directions[k, 0]
        dy = directions[k, 1]
        dz = directions[k, 2]
        limit = _push_limit(best, margin)
        if near >= 0 and _cannot_exit_before(path, near, dx, dy, dz, limit):
            continue
        t, plane = _push_distance(
            node_plane, node_front, node_back, lx, ly, lz, dx, dy, dz, margin, best,
            stack_node, stack_t0, stack_t1, stack_plane,
        )  # fmt: skip
        if t < best:
            best, best_plane = t, plane
            bx, by, bz = dx, dy, dz
    if not best < _FAR or best_plane < 0:
        return False, 0.0, lx, ly, lz, 0.0, 0.0, 0.0
    nx, ny, nz = _outward(node_plane, best_plane, bx, by, bz)
    return True, best, lx + best * bx, ly + best * by, lz + best * bz, nx, ny, nz


@njit(cache=True, nogil=True, error_model="numpy")
def _bsp_scratch():
    """The per-partition scratch of _push_bsp: traversal stacks and the near-plane path."""
    return (
        np.empty(BSP_MAX_DEPTH, dtype=np.int64),
        np.empty(BSP_MAX_DEPTH),
        np.empty(BSP_MAX_DEPTH),
        np.empty(BSP_MAX_DEPTH, dtype=np.int64),
        np.empty((BSP_MAX_DEPTH, 4)),
    )


_collide, _collide_constrain = make_collider_kernels(_push_bsp, _bsp_scratch)


@njit(cache=True, nogil=True, error_model="numpy")
def collide_bsp(
    vertex_pos: np.ndarray, vertex_inv_mass: np.ndarray, partition_vertex_offsets: np.ndarray,
    base_rot: np.ndarray, base_pos: np.ndarray, node_plane: np.ndarray,
    node_front: np.ndarray, node_back: np.ndarray, cell_origin: np.ndarray, cell_inv_size: float,
    cell_node: np.ndarray, directions: np.ndarray, margin: float,
    out_depth: np.ndarray, out_count: np.ndarray,
) -> None:  # fmt: skip
    """Push vertices that are inside the BSP solid out to ``margin`` beyond its surface.

    Each free vertex (inv_mass > 0) is taken into the base frame,
    local = base_rot.T @ (x - base_pos). If the early-out grid says it may be inside
    and the tree (walked from the cell's node) puts it in a solid leaf, rays are cast along the normal of the face
    plane that bounds that leaf (often close to the shortest way out; its exit also
    bounds the other rays) and along each of the K ``directions``; the vertex moves
    along the ray with the shortest exit, to exit + margin (if that lands in another
    solid part, the ray goes on to its next exit). The result is taken back to world
    coordinates. A vertex for which no ray finds an exit is left alone.

    Args:
        vertex_pos: [m], shape (V, 3), float32 or float64; updated in place.
        vertex_inv_mass: [1/kg], shape (V,); vertices with 0 are fixed (roots).
        partition_vertex_offsets: shape (P + 1,), int64 vertex ranges per partition.
        base_rot: shape (3, 3), float64, world-from-local rotation of the base.
        base_pos: [m], shape (3,), float64, base origin in world coordinates.
        node_plane, node_front, node_back, cell_origin, cell_inv_size, cell_node: the
            :class:`BspTree` arrays.
        directions: shape (K, 3), float64 unit vectors in the base frame
            (:func:`bsp_push_directions`).
        margin: [m] distance beyond the surface to land at (> BSP_EPS to be outside).
        out_depth: [m], shape (P,), float64: largest push distance per partition.
        out_count: shape (P,), int64: vertices pushed per partition.
    """
    _collide(
        (node_plane, node_front, node_back, cell_origin, cell_inv_size, cell_node, directions,
         margin), vertex_pos, vertex_inv_mass, partition_vertex_offsets, base_rot, base_pos,
        out_depth, out_count,
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def collide_constrain_bsp(
    strand_offsets: np.ndarray, partition_strand_offsets: np.ndarray,
    vertex_inv_mass: np.ndarray, segment_rest_length: np.ndarray,
    base_rot: np.ndarray, base_pos: np.ndarray, node_plane: np.ndarray,
    node_front: np.ndarray, node_back: np.ndarray, cell_origin: np.ndarray, cell_inv_size: float,
    cell_node: np.ndarray, directions: np.ndarray, margin: float,
    iterations: int, length_tolerance: float, inv_h: float,
    vertex_pos: np.ndarray, vertex_vel: np.ndarray,
    out_depth: np.ndarray, out_count: np.ndarray, out_bad: np.ndarray,
) -> int:  # fmt: skip
    """The post-step stages with a BSP collider, one strand at a time in one pass: root
    to tip, each vertex, once its parent is final, alternates up to ``iterations`` times
    between a push-out (as :func:`collide_bsp`'s, but first back through the face it came
    in by: `_push_bsp`) and a length step that knows the contact (`sim.kernels.sweep`;
    none when ``length_tolerance`` is 0), ending on the length step and stopping as soon
    as both hold; then v += (x - x_before) * inv_h and
    the non-finite flag (``constraints.finish_strands``). Whole-strand rounds
    (:func:`collide_bsp`, then tests/reference/rounds.py) do the same stages, but
    test every moved vertex again in every round.

    Args:
        strand_offsets: shape (S + 1,), int64.
        partition_strand_offsets: shape (P + 1,), int64 strand ranges per partition.
        vertex_inv_mass: [1/kg], shape (V,).
        segment_rest_length: [m], shape (V,) (the last vertex of a strand has none).
        base_rot, base_pos, node_plane ... margin: as for :func:`collide_bsp`.
        iterations: push-outs per vertex at most (>= 1).
        length_tolerance: relative length tolerance (0: no length projection).
        inv_h: [1/s] one over the step.
        vertex_pos: [m], shape (V, 3); updated in place.
        vertex_vel: [m/s], shape (V, 3); updated in place.
        out_depth: [m], shape (P,): largest push per partition (all iterations).
        out_count: shape (P,), int64: pushes per partition, summed over iterations.
        out_bad: shape (S,), uint8: 1 for a strand with a non-finite value.

    Returns:
        the number of strands flagged in ``out_bad``.
    """
    return _collide_constrain(
        (node_plane, node_front, node_back, cell_origin, cell_inv_size, cell_node, directions,
         margin), strand_offsets, partition_strand_offsets, vertex_inv_mass,
        segment_rest_length, base_rot, base_pos, iterations, length_tolerance, margin, inv_h,
        vertex_pos, vertex_vel, out_depth, out_count, out_bad,
    )  # fmt: skip


def bsp_push_directions(count: int = 14) -> np.ndarray:
    """Unit push directions for :func:`collide_bsp`, shape (count, 3), float64.

    Args:
        count: 6 (the +-axes), 14 (axes and the 8 cube diagonals) or 26 (also the
            12 edge diagonals).
    """
    axes = [v for v in np.eye(3)] + [-v for v in np.eye(3)]
    cube = [np.array([sx, sy, sz]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    edges = []
    for i in range(3):
        for s1 in (-1, 1):
            for s2 in (-1, 1):
                v = np.zeros(3)
                v[(i + 1) % 3] = s1
                v[(i + 2) % 3] = s2
                edges.append(v)
    table = {6: axes, 14: axes + cube, 26: axes + cube + edges}
    if count not in table:
        raise ValueError(f"bsp_push_directions: count must be 6, 14 or 26, got {count!r}")
    d = np.array(table[count], dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def default_directions() -> np.ndarray:
    """The default push directions of :func:`collide_bsp`: the 14 of
    ``bsp_push_directions(14)`` (the +-axes and the 8 cube diagonals), shape (14, 3)."""
    return bsp_push_directions(14)


def build_bsp(mesh: MeshData, *, seed: int = 0) -> BspTree:
    """:func:`build_bsp_tree` of a mesh object with ``vertices`` (N, 3) [m] and ``faces``
    (F, 3) (e.g. ``sim.bases.mesh.MeshData``; check it with ``check_closed`` first)."""
    return build_bsp_tree(mesh.vertices, mesh.faces, seed=seed)
