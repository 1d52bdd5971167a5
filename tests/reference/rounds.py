"""The whole-strand rounds the colliders' sweeps replaced, as the tests' reference:
follow-the-leader over every segment of every strand (`constrain_lengths`), run after a
collider's push over every vertex (`collide_ellipsoid`, `collide_bsp`)."""

from __future__ import annotations

from numba import njit, prange

from sim.kernels.constraints import follow_leader


@njit(cache=True, nogil=True)
def project_strand_lengths(rest_length, tolerance, a, b, pos):  # outputs: pos (a..b-1)
    """Keep every segment of strand a..b-1 within (1 +- tolerance) of its rest length by
    moving the child vertex along the segment, root to tip (follow-the-leader, Mueller et
    al. 2012): one sweep satisfies every segment, so collision response never changes hair
    length (the solvers' own pass does the same per lane: lanes.finish_lanes). Returns
    how many vertices it moved."""
    count = 0
    for v in range(a + 1, b):
        j = v - 1
        qx, qy, qz = 0.0, 0.0, -1.0  # the parent's own segment (-z at the root)
        if j > a:
            qx = pos[j, 0] - pos[j - 1, 0]
            qy = pos[j, 1] - pos[j - 1, 1]
            qz = pos[j, 2] - pos[j - 1, 2]
        move, x, y, z = follow_leader(
            rest_length[j], tolerance, qx, qy, qz, pos[j, 0], pos[j, 1], pos[j, 2],
            pos[v, 0], pos[v, 1], pos[v, 2],
        )  # fmt: skip
        if move:
            pos[v, 0] = x
            pos[v, 1] = y
            pos[v, 2] = z
            count += 1
    return count


@njit(cache=True, nogil=True, parallel=True)
def constrain_lengths(
    strand_offsets, partition_strand_offsets, rest_length, tolerance, pos
):  # outputs: pos
    """project_strand_lengths over every strand (positions only: the caller corrects the
    velocities once the collision passes are done)."""
    for p in prange(len(partition_strand_offsets) - 1):
        for s in range(partition_strand_offsets[p], partition_strand_offsets[p + 1]):
            project_strand_lengths(
                rest_length, tolerance, strand_offsets[s], strand_offsets[s + 1], pos
            )
