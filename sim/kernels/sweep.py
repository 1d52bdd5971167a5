"""The collide-and-constrain strand sweep, written once for every collider.

A collider gives its push-out as an njit function of a point in the base frame,

    push(collider, scratch, x, y, z, it, px, py, pz) -> (pushed, moved, x', y', z', nx, ny, nz)

with ``collider`` a tuple of its data (scalars and arrays), ``scratch`` what
``new_scratch()`` made for the partition, (x, y, z) [m] the vertex taken into the base
frame, ``it`` the push's index at that vertex (0: the first), (px, py, pz) its parent
vertex in the base frame (NaN where the sweep has none: a push may use it to leave
through the surface the segment came in by), and the result the vertex's new place [m],
the length of the push [m] and the outward unit normal of the surface it was pushed out
of, at the new place (the contact plane), if ``pushed`` (else the point as given).
:func:`make_collider_kernels` specialises the sweep and its two parallel drivers on one
push at compile time: the push is a constant of their closure, called directly (and, with
``inline="always"``, written into the loop), so the loop is what a sweep written out for
that collider would be, with the same floating-point operations in the same order.

The drivers cannot be cached themselves (Numba keys a closure's cache entry by its cells,
and a dispatcher's pickle carries a per-process id): each collider module calls them
from its own cached kernels, whose cache entries hold the specialised code. So an edit
to this module is not seen through a warm cache, not even after touching the collider
modules (found on 2026-12-22): delete their entries (sim/kernels/__pycache__/bsp.*,
sdf.*, collide_ellipsoid.*) or run with a fresh NUMBA_CACHE_DIR.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit, prange

from sim.kernels.constraints import (
    contact_corner,
    contact_length,
    finish_strands,
    follow_leader,
    next_parent,
)

__all__ = ["make_collider_kernels", "make_sweep", "no_scratch"]


@njit(cache=True, nogil=True, error_model="numpy")
def no_scratch():
    """The per-partition scratch of a push that needs none."""
    return np.empty(0)


def make_sweep(push: Callable[..., Any]) -> Callable[..., Any]:
    """The strand sweep with ``push`` as its push-out (see the module docstring)."""

    @njit(nogil=True, error_model="numpy")
    def sweep(
        collider, scratch, vertex_pos, vertex_vel, h, vertex_inv_mass, rest_length, tolerance,
        offsets, first, last, iterations, margin, base_rot, base_pos,
    ):  # fmt: skip  # outputs: vertex_pos (rows offsets[first] .. offsets[last] - 1)
        """Push-out and length steps for the vertex ranges offsets[s]..offsets[s+1]-1 of
        s in first..last-1: returns (largest push [m], pushes).

        With ``tolerance`` 0 each free vertex (inv_mass > 0) is pushed out once.
        Otherwise each range is one strand, swept root to tip: each vertex, once its
        parent is final, alternates up to ``iterations`` times between the push-out and
        a length step, ending on the length step and stopping as soon as both hold, as
        the whole-strand rounds (push every vertex, then project every segment,
        tests/reference/rounds.py) do, but with the parent already settled. The length
        step after a push knows the contact (`constraints.contact_length`: the child
        slides along the contact plane to its length bound where follow-the-leader would
        pull it back in; after a second push by another face, `constraints.contact_corner`
        keeps it above both planes); without a push it is follow-the-leader. The frame change and
        the position reads are written out in the loop: a call with array arguments costs
        more than the work of most vertices. Local point = base_rot.T @ (x - base_pos),
        back by base_rot @ local + base_pos."""
        p0, p1, p2 = base_pos[0], base_pos[1], base_pos[2]
        r00, r01, r02 = base_rot[0, 0], base_rot[0, 1], base_rot[0, 2]
        r10, r11, r12 = base_rot[1, 0], base_rot[1, 1], base_rot[1, 2]
        r20, r21, r22 = base_rot[2, 0], base_rot[2, 1], base_rot[2, 2]
        depth = 0.0
        count = 0
        lengths = tolerance > 0.0
        for s in range(first, last):
            a = offsets[s]
            qx, qy, qz = 0.0, 0.0, -1.0  # the parent's own segment (-z at the root)
            jx, jy, jz = vertex_pos[a, 0], vertex_pos[a, 1], vertex_pos[a, 2]  # the parent
            for v in range(a, offsets[s + 1]):
                free = vertex_inv_mass[v] > 0.0
                # where the vertex came from, in the base frame: before the step
                # (x - h v) for the first push, the parent for the pushes after a length
                # step (none at the root or without lengths)
                k0, k1, k2 = np.nan, np.nan, np.nan
                m0, m1, m2 = np.nan, np.nan, np.nan
                if free and lengths and v > a:
                    w0, w1, w2 = jx - p0, jy - p1, jz - p2
                    k0 = r00 * w0 + r10 * w1 + r20 * w2
                    k1 = r01 * w0 + r11 * w1 + r21 * w2
                    k2 = r02 * w0 + r12 * w1 + r22 * w2
                    w0 = vertex_pos[v, 0] - h * vertex_vel[v, 0] - p0
                    w1 = vertex_pos[v, 1] - h * vertex_vel[v, 1] - p1
                    w2 = vertex_pos[v, 2] - h * vertex_vel[v, 2] - p2
                    m0 = r00 * w0 + r10 * w1 + r20 * w2
                    m1 = r01 * w0 + r11 * w1 + r21 * w2
                    m2 = r02 * w0 + r12 * w1 + r22 * w2
                earlier = False  # a contact plane of this vertex's earlier push: c, u
                c0, c1, c2, u0, u1, u2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
                for it in range(iterations):
                    pushed = False
                    if it > 0:
                        m0, m1, m2 = k0, k1, k2
                    if free:
                        w0 = np.float64(vertex_pos[v, 0]) - p0
                        w1 = np.float64(vertex_pos[v, 1]) - p1
                        w2 = np.float64(vertex_pos[v, 2]) - p2
                        pushed, moved, x0, x1, x2, n0, n1, n2 = push(
                            collider, scratch, r00 * w0 + r10 * w1 + r20 * w2,
                            r01 * w0 + r11 * w1 + r21 * w2, r02 * w0 + r12 * w1 + r22 * w2, it,
                            m0, m1, m2,
                        )  # fmt: skip
                        if pushed:
                            vertex_pos[v, 0] = r00 * x0 + r01 * x1 + r02 * x2 + p0
                            vertex_pos[v, 1] = r10 * x0 + r11 * x1 + r12 * x2 + p1
                            vertex_pos[v, 2] = r20 * x0 + r21 * x1 + r22 * x2 + p2
                            depth = max(depth, moved)
                            count += 1
                    if v == a or not lengths or (it > 0 and not pushed):
                        break
                    if pushed:
                        # the contact plane in the world: through the new place, normal w
                        w0 = r00 * n0 + r01 * n1 + r02 * n2
                        w1 = r10 * n0 + r11 * n1 + r12 * n2
                        w2 = r20 * n0 + r21 * n1 + r22 * n2
                        y0, y1, y2 = vertex_pos[v, 0], vertex_pos[v, 1], vertex_pos[v, 2]
                        if earlier and u0 * w0 + u1 * w1 + u2 * w2 < 1.0 - 1e-9:
                            go = True
                            x0, x1, x2 = contact_corner(
                                rest_length[v - 1], tolerance, margin, jx, jy, jz, y0, y1, y2,
                                c0, c1, c2, u0, u1, u2, w0, w1, w2,
                            )  # fmt: skip
                        else:
                            go, x0, x1, x2 = contact_length(
                                rest_length[v - 1], tolerance, qx, qy, qz, jx, jy, jz, y0, y1,
                                y2, w0, w1, w2,
                            )  # fmt: skip
                        earlier = True
                        c0, c1, c2, u0, u1, u2 = y0, y1, y2, w0, w1, w2
                    else:
                        go, x0, x1, x2 = follow_leader(
                            rest_length[v - 1], tolerance, qx, qy, qz, jx, jy, jz,
                            vertex_pos[v, 0], vertex_pos[v, 1], vertex_pos[v, 2],
                        )  # fmt: skip
                    if not go:
                        break
                    vertex_pos[v, 0] = x0
                    vertex_pos[v, 1] = x1
                    vertex_pos[v, 2] = x2
                qx, qy, qz, jx, jy, jz = next_parent(
                    v == a, qx, qy, qz, jx, jy, jz, vertex_pos[v, 0], vertex_pos[v, 1],
                    vertex_pos[v, 2],
                )  # fmt: skip
        return depth, count

    return sweep


def make_collider_kernels(
    push: Callable[..., Any], new_scratch: Callable[..., Any] = no_scratch
) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """(collide, collide_constrain): the parallel kernels of a collider whose push-out is
    ``push`` and whose per-partition scratch ``new_scratch()`` makes (module docstring).

    collide(collider, vertex_pos, vertex_inv_mass, partition_vertex_offsets, base_rot,
    base_pos, out_depth, out_count) pushes every free vertex out once.

    collide_constrain(collider, strand_offsets, partition_strand_offsets, vertex_inv_mass,
    segment_rest_length, base_rot, base_pos, iterations, length_tolerance, margin, inv_h,
    vertex_pos, vertex_vel, out_depth, out_count, out_bad) is the post-step stages, one
    strand at a time in one pass: the sweep with length steps, then
    v += (x - x_before) * inv_h and the non-finite flag (`constraints.finish_strands`);
    it returns the number of strands flagged in out_bad.

    Both write out_depth (P,) [m], the largest push, and out_count (P,), the pushes
    summed, per partition."""
    sweep = make_sweep(push)

    @njit(nogil=True, error_model="numpy", parallel=True)
    def collide(
        collider, vertex_pos, vertex_inv_mass, partition_vertex_offsets, base_rot, base_pos,
        out_depth, out_count,
    ):  # fmt: skip  # outputs: vertex_pos, out_depth, out_count
        no_lengths = np.empty(0)
        for p in prange(partition_vertex_offsets.shape[0] - 1):
            depth, count = sweep(
                collider, new_scratch(), vertex_pos, vertex_pos, 0.0, vertex_inv_mass, no_lengths,
                0.0, partition_vertex_offsets, p, p + 1, 1, 0.0, base_rot, base_pos,
            )  # fmt: skip
            out_depth[p] = depth
            out_count[p] = count

    @njit(nogil=True, error_model="numpy", parallel=True)
    def collide_constrain(
        collider, strand_offsets, partition_strand_offsets, vertex_inv_mass,
        segment_rest_length, base_rot, base_pos, iterations, length_tolerance, margin, inv_h,
        vertex_pos, vertex_vel, out_depth, out_count, out_bad,
    ):  # fmt: skip  # outputs: vertex_pos, vertex_vel, out_depth, out_count, out_bad
        bad_count = 0
        for p in prange(partition_strand_offsets.shape[0] - 1):
            first = partition_strand_offsets[p]
            last = partition_strand_offsets[p + 1]
            scratch = new_scratch()
            before = vertex_pos[strand_offsets[first] : strand_offsets[last]].copy()
            depth, count = sweep(
                collider, scratch, vertex_pos, vertex_vel, 1.0 / inv_h, vertex_inv_mass,
                segment_rest_length, length_tolerance, strand_offsets, first, last, iterations,
                margin, base_rot, base_pos,
            )  # fmt: skip
            bad_count += finish_strands(
                strand_offsets, first, last, vertex_pos, vertex_vel, before, inv_h, out_bad
            )
            out_depth[p] = depth
            out_count[p] = count
        return bad_count

    return collide, collide_constrain
