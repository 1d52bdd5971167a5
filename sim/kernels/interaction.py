"""Hair-hair interaction on a grid: the hair as a volume (sim.interaction runs the stage).

The free vertices' mass is splatted onto the nodes of a uniform grid with trilinear
(cloud-in-cell) weights, their mass and momentum onto their nearest node; the node
fields then act back on the vertices (figures: docs/ACCURACY.md, "Hair as a volume"):

- friction (Petrovic, Henne & Anderson 2005, "Volumetric Methods for Simulation and
  Rendering of Hair", sec. 4; the PIC transfer of McAdams et al. 2009), per cell: the
  vertices nearest to node n blend their velocities towards their mass-averaged velocity
  V_n = P_n / M_n by beta_n, dv_i = beta_n (V_n - v_i). Summed over those vertices with
  their masses that is beta_n (P_n - M_n V_n) = 0 for any beta_n: momentum is conserved,
  a uniform velocity is left alone, and kinetic energy never grows: it damps relative
  velocity only. Nearest-node rather than trilinear because it needs one node a vertex
  instead of eight (the stage's cost fell by a third), and a friction has no potential
  whose gradient a jump between cells could spoil.
- volume (Petrovic et al. sec. 4.2: hair repelled along the density gradient where it is
  denser than a target), on the trilinear density, which is smooth in the positions:
  where a node is denser than the target rho_0 the vertices move down the gradient of the trilinear interpolant of psi_n = max(0, 1 - rho_0 / rho_n),
  dx_i = -c grad psi(x_i), and take dx / h as velocity (as the collision push does).
  psi is the Jacobi step of a unilateral density constraint C_n = rho_n / rho_0 - 1 <= 0
  (position-based fluids, Macklin & Mueller 2013, eq. 9-11, on grid nodes): its size is
  bounded by 1, so no density, however high, makes the push explode.

Deterministic for any partition or thread count: the splat sums fixed-point integers
(mass and momentum scaled to int64 by powers of two), which add exactly in any order, so
each group of partitions splats into its own integer grid and the groups are summed
without a floating-point reduction whose order could matter. Everything else is per node
or per vertex.

The grid is a window of the lattice of nodes (L + i) * cell, L = floor(min / cell): a
vertex's weights depend on its position only, never on the window.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from sim.kernels.constraints import finish_strands, follow_leader

__all__ = [
    "apply_interaction",
    "constrain_lengths",
    "hair_bounds",
    "plan_window",
    "reduce_grid",
    "splat_hair",
]

_U1 = np.uint64(1)


@njit(cache=True, nogil=True, error_model="numpy")
def hair_bounds(partition_vertex_offsets, pos, vel, out_bounds):
    # outputs: out_bounds (P, 7): min x y z, max x y z [m], largest |v component| [m/s]
    """Per partition: the bounding box of its vertices and their largest velocity
    component (the fixed-point scale of the momentum). Comparisons with NaN are false, so
    a non-finite value (the guard's to reset) is passed over; the loop has no branch and
    vectorises. An empty partition gives min +inf, max -inf, 0. Serial: at ~1 ns a vertex
    it costs less than waking the threads for it."""
    for p in range(partition_vertex_offsets.shape[0] - 1):
        a = partition_vertex_offsets[p]
        n = 3 * (partition_vertex_offsets[p + 1] - a)
        x = pos[a : partition_vertex_offsets[p + 1]].reshape(n)
        u = vel[a : partition_vertex_offsets[p + 1]].reshape(n)
        lo0 = lo1 = lo2 = math.inf
        hi0 = hi1 = hi2 = -math.inf
        vmax = 0.0
        for i in range(0, n, 3):
            x0, x1, x2 = float(x[i]), float(x[i + 1]), float(x[i + 2])
            lo0 = x0 if x0 < lo0 else lo0
            lo1 = x1 if x1 < lo1 else lo1
            lo2 = x2 if x2 < lo2 else lo2
            hi0 = x0 if x0 > hi0 else hi0
            hi1 = x1 if x1 > hi1 else hi1
            hi2 = x2 if x2 > hi2 else hi2
        for i in range(n):
            s = abs(float(u[i]))
            vmax = s if s > vmax else vmax
        out_bounds[p, 0] = lo0
        out_bounds[p, 1] = lo1
        out_bounds[p, 2] = lo2
        out_bounds[p, 3] = hi0
        out_bounds[p, 4] = hi1
        out_bounds[p, 5] = hi2
        out_bounds[p, 6] = vmax if vmax < math.inf else 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def plan_window(bounds, inv_cell, max_dims, lattice, dims):
    # outputs: lattice (3,) int64, dims (3,) int64
    """The grid window over the partitions' bounds (hair_bounds): its first node's
    lattice index floor(min / cell) and node counts (one node past the last cell), at
    most max_dims (a runaway vertex that the guard resets after the frame must not grow
    the grid: the window keeps its bound and such vertices fall outside). Returns the
    largest velocity component [m/s], or -1 when there is nothing to grid."""
    lo = np.full(3, math.inf)
    hi = np.full(3, -math.inf)
    vmax = 0.0
    for p in range(bounds.shape[0]):
        for k in range(3):
            lo[k] = min(lo[k], bounds[p, k])
            hi[k] = max(hi[k], bounds[p, 3 + k])
        vmax = max(vmax, bounds[p, 6])
    for k in range(3):
        if not lo[k] <= hi[k]:
            return -1.0
        first = math.floor(lo[k] * inv_cell)
        lattice[k] = np.int64(first)
        dims[k] = min(np.int64(math.floor(hi[k] * inv_cell) - first) + 2, max_dims[k])
    return vmax


@njit(cache=True, nogil=True, error_model="numpy")
def _cell_of(x0, x1, x2, inv_cell, lattice, dims):
    """(inside, lower node index i0, i1, i2, fractions f0, f1, f2) of a point in the grid
    window whose first node is lattice * cell; NaN is outside."""
    g0 = x0 * inv_cell - lattice[0]
    g1 = x1 * inv_cell - lattice[1]
    g2 = x2 * inv_cell - lattice[2]
    inside = (
        (g0 >= 0.0) & (g0 < dims[0] - 1) & (g1 >= 0.0) & (g1 < dims[1] - 1) & (g2 >= 0.0)
        & (g2 < dims[2] - 1)
    )  # fmt: skip
    if not inside:
        return False, 0, 0, 0, 0.0, 0.0, 0.0
    i0 = int(g0)
    i1 = int(g1)
    i2 = int(g2)
    return True, i0, i1, i2, g0 - i0, g1 - i1, g2 - i2


@njit(cache=True, nogil=True, error_model="numpy")
def _add_pair(flat, k, a, b):
    # outputs: flat[k], flat[k + 1]
    """Two z-neighbour nodes take a and b, truncated to integers. The index goes unsigned:
    a signed one costs a wraparound test per access (~10 % of the splat)."""
    u = np.uint64(k)
    flat[u] += np.int64(a)
    flat[u + _U1] += np.int64(b)


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def splat_hair(
    partition_vertex_offsets,
    group_count,
    inv_mass,
    mass,
    pos,
    vel,
    inv_cell,
    lattice,
    dims,
    mass_scale,
    momentum_scale,
    grid_mass,
    grid_near,
):  # outputs: grid_mass (G, N) int64; grid_near (G, N, 4) int64: mass, momentum x y z
    """Splat each free vertex's mass m onto the 8 nodes around it with trilinear weights w,
    as int64(w m mass_scale), and its mass and momentum m v onto its nearest node, as
    int64(m mass_scale) and int64(m v momentum_scale): group g (< group_count) splats
    partitions g, g + G, ... into grid_mass[g] and grid_near[g], which must be zero on
    entry (reduce_grid leaves them so as it reads them: no pass of its own over 5 int64 a
    node of every group), over the window's dims[0] * dims[1] * dims[2] nodes (node
    index (i0 * n1 + i1) * n2 + i2). The
    scales must keep every sum within int64 (sim.interaction picks them); the truncation
    makes each term an integer, and integers add exactly in any order."""
    n1 = dims[1]
    n2 = dims[2]
    s0 = n1 * n2  # strides of the x and y neighbours
    P = partition_vertex_offsets.shape[0] - 1
    for g in prange(group_count):
        flat = grid_mass[g]
        near = grid_near[g]
        for p in range(g, P, group_count):
            for i in range(partition_vertex_offsets[p], partition_vertex_offsets[p + 1]):
                if inv_mass[i] <= 0.0:
                    continue
                inside, i0, i1, i2, f0, f1, f2 = _cell_of(
                    float(pos[i, 0]), float(pos[i, 1]), float(pos[i, 2]), inv_cell, lattice,
                    dims,
                )  # fmt: skip
                qp = float(mass[i]) * momentum_scale
                q1 = qp * float(vel[i, 0])
                q2 = qp * float(vel[i, 1])
                q3 = qp * float(vel[i, 2])
                if not (inside and math.isfinite(q1 + q2 + q3)):
                    continue
                q0 = float(mass[i]) * mass_scale
                e0 = 1.0 - f0
                e1 = 1.0 - f1
                e2 = 1.0 - f2
                k = ((i0 * n1) + i1) * n2 + i2
                w = q0 * e0 * e1
                _add_pair(flat, k, w * e2, w * f2)
                w = q0 * e0 * f1
                _add_pair(flat, k + n2, w * e2, w * f2)
                w = q0 * f0 * e1
                _add_pair(flat, k + s0, w * e2, w * f2)
                w = q0 * f0 * f1
                _add_pair(flat, k + s0 + n2, w * e2, w * f2)
                # nearest node: round each coordinate
                j = k + (s0 if f0 >= 0.5 else 0) + (n2 if f1 >= 0.5 else 0) + (f2 >= 0.5)
                u = np.uint64(j)
                near[u, 0] += np.int64(q0)
                near[u, 1] += np.int64(q1)
                near[u, 2] += np.int64(q2)
                near[u, 3] += np.int64(q3)


_REDUCE_CHUNKS = 16  # node ranges of reduce_grid's parallel loop


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def reduce_grid(
    grid_mass,
    grid_near,
    group_count,
    node_count,
    mass_scale,
    momentum_scale,
    cell_volume,
    target_density,
    blend,
    out_density,
    out_psi,
    out_friction,
):  # outputs: out_density, out_psi (N,); out_friction (N, 4); grid_mass, grid_near: 0
    """Sum the groups' integer grids (exact), leaving them zero, and derive per node: the
    density rho = M / cell^3 [kg/m^3] (the node's trilinear share of mass over a cell's volume),
    the push potential psi = max(0, 1 - rho_0 / rho), and for the vertices nearest to it
    the friction blend beta = blend * min(1, rho / rho_0) (hair sparser than the target
    touches less) with beta V, V = P / M their mean velocity [m/s]: out_friction holds
    (beta V x y z, beta). Returns the largest density. In parallel over node ranges
    (each node on its own: the same result for any thread count); ~10 ns a node, most of
    them empty, and the head's window has ~90,000."""
    inv_mass_scale = 1.0 / mass_scale
    to_vel = mass_scale / momentum_scale
    tops = np.zeros(_REDUCE_CHUNKS)
    for c in prange(_REDUCE_CHUNKS):
        top = 0.0
        for n in range(c * node_count // _REDUCE_CHUNKS, (c + 1) * node_count // _REDUCE_CHUNKS):
            m = np.int64(0)
            mn = np.int64(0)
            p0 = np.int64(0)
            p1 = np.int64(0)
            p2 = np.int64(0)
            for g in range(group_count):
                m += grid_mass[g, n]
                mn += grid_near[g, n, 0]
                p0 += grid_near[g, n, 1]
                p1 += grid_near[g, n, 2]
                p2 += grid_near[g, n, 3]
                grid_mass[g, n] = 0  # the next splat starts from zero
                for k in range(4):
                    grid_near[g, n, k] = 0
            rho = float(m) * inv_mass_scale / cell_volume
            top = max(top, rho)
            out_density[n] = rho
            out_psi[n] = max(0.0, 1.0 - target_density / rho) if m > 0 else 0.0
            if mn > 0:
                beta = blend * min(1.0, rho / target_density)
                s = beta * to_vel / float(mn)
                out_friction[n, 0] = s * float(p0)
                out_friction[n, 1] = s * float(p1)
                out_friction[n, 2] = s * float(p2)
                out_friction[n, 3] = beta
            else:
                for k in range(4):
                    out_friction[n, k] = 0.0
        tops[c] = top
    return tops.max()


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def apply_interaction(
    partition_vertex_offsets,
    inv_mass,
    inv_cell,
    lattice,
    dims,
    psi,
    friction,
    push,
    inv_h,
    pos,
    vel,
):  # outputs: pos, vel (V, 3) of the free vertices inside the grid
    """Each free vertex inside the grid: friction from its nearest node n,
    v += (beta V)_n - beta_n v, then the push dx = -push grad psi(x) (the gradient of the
    trilinear interpolant; push in m^2), x += dx, v += dx * inv_h."""
    n1 = dims[1]
    n2 = dims[2]
    s0 = n1 * n2
    s = push * inv_cell
    for p in prange(partition_vertex_offsets.shape[0] - 1):
        for i in range(partition_vertex_offsets[p], partition_vertex_offsets[p + 1]):
            if inv_mass[i] <= 0.0:
                continue
            x0, x1, x2 = float(pos[i, 0]), float(pos[i, 1]), float(pos[i, 2])
            inside, i0, i1, i2, f0, f1, f2 = _cell_of(x0, x1, x2, inv_cell, lattice, dims)
            if not inside:
                continue
            e0 = 1.0 - f0
            e1 = 1.0 - f1
            e2 = 1.0 - f2
            k = ((i0 * n1) + i1) * n2 + i2
            # psi at the four z-pairs (x, y) = (0, 0), (0, 1), (1, 0), (1, 1); unsigned
            # indices: no wraparound test per access (see _add_pair)
            ua = np.uint64(k)
            ub = np.uint64(k + n2)
            uc = np.uint64(k + s0)
            ud = np.uint64(k + s0 + n2)
            a0, a1 = psi[ua], psi[ua + _U1]
            b0, b1 = psi[ub], psi[ub + _U1]
            c0, c1 = psi[uc], psi[uc + _U1]
            d0, d1 = psi[ud], psi[ud + _U1]
            za, zb = e2 * a0 + f2 * a1, e2 * b0 + f2 * b1
            zc, zd = e2 * c0 + f2 * c1, e2 * d0 + f2 * d1
            # grad psi in cell units: the derivative of the trilinear interpolant
            g0 = e1 * (zc - za) + f1 * (zd - zb)
            g1 = e0 * (zb - za) + f0 * (zd - zc)
            g2 = e0 * (e1 * (a1 - a0) + f1 * (b1 - b0)) + f0 * (e1 * (c1 - c0) + f1 * (d1 - d0))
            dx0 = -s * g0
            dx1 = -s * g1
            dx2 = -s * g2
            j = k + (s0 if f0 >= 0.5 else 0) + (n2 if f1 >= 0.5 else 0) + (f2 >= 0.5)
            u = np.uint64(j)
            beta = friction[u, 3]
            v0, v1, v2 = float(vel[i, 0]), float(vel[i, 1]), float(vel[i, 2])
            vel[i, 0] = v0 + friction[u, 0] - beta * v0 + dx0 * inv_h
            vel[i, 1] = v1 + friction[u, 1] - beta * v1 + dx1 * inv_h
            vel[i, 2] = v2 + friction[u, 2] - beta * v2 + dx2 * inv_h
            pos[i, 0] = x0 + dx0
            pos[i, 1] = x1 + dx1
            pos[i, 2] = x2 + dx2


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def constrain_lengths(
    strand_offsets,
    partition_strand_offsets,
    rest_length,
    tolerance,
    inv_h,
    pos,
    vel,
    before,
    out_bad,
):  # outputs: pos, vel (V, 3), before (V, 3) scratch, out_bad (S,) uint8
    """Stages c and d for a scene without a collider once the interaction has moved its
    vertices: per strand, root to tip, follow-the-leader into (1 +- tolerance) of each
    rest length (none at tolerance 0), the velocity taking the move * inv_h, and the
    non-finite flag (constraints.finish_strands). Returns the number of strands flagged."""
    flagged = 0
    for p in prange(partition_strand_offsets.shape[0] - 1):
        s0 = partition_strand_offsets[p]
        s1 = partition_strand_offsets[p + 1]
        a0 = strand_offsets[s0]
        b0 = strand_offsets[s1]
        for i in range(a0, b0):
            for k in range(3):
                before[i, k] = pos[i, k]
        if tolerance > 0.0:
            for s in range(s0, s1):
                a = strand_offsets[s]
                qx, qy, qz = 0.0, 0.0, -1.0
                jx, jy, jz = float(pos[a, 0]), float(pos[a, 1]), float(pos[a, 2])
                for v in range(a + 1, strand_offsets[s + 1]):
                    moved, x, y, z = follow_leader(
                        float(rest_length[v - 1]), tolerance, qx, qy, qz, jx, jy, jz,
                        float(pos[v, 0]), float(pos[v, 1]), float(pos[v, 2]),
                    )  # fmt: skip
                    if moved:
                        pos[v, 0] = x
                        pos[v, 1] = y
                        pos[v, 2] = z
                    x, y, z = float(pos[v, 0]), float(pos[v, 1]), float(pos[v, 2])
                    qx, qy, qz = x - jx, y - jy, z - jz
                    jx, jy, jz = x, y, z
        flagged += finish_strands(strand_offsets, s0, s1, pos, vel, before[a0:b0], inv_h, out_bad)
    return flagged
