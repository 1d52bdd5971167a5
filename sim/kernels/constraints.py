"""Post-step stages: roots, length steps, velocity correction, guard, measures."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = [
    "find_runaway_strands",
    "finish_strand",
    "keep_strand",
    "length_step",
    "length_target",
    "measure_strands",
    "place_roots",
    "projection_step",
    "strand_buffer",
    "strand_is_finite",
    "sweep_goes_on",
]


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def place_roots(root_local, frame_local, base_rot, base_pos, root_pos, root_frame):
    # outputs: root_pos (S, 3), root_frame (S, 3, 3)
    """World root positions and frames from the base pose (world = R local + p)."""
    for s in prange(root_local.shape[0]):
        for k in range(3):
            root_pos[s, k] = (
                base_rot[k, 0] * root_local[s, 0]
                + base_rot[k, 1] * root_local[s, 1]
                + base_rot[k, 2] * root_local[s, 2]
                + base_pos[k]
            )
            for r in range(3):
                root_frame[s, r, k] = (
                    base_rot[k, 0] * frame_local[s, r, 0]
                    + base_rot[k, 1] * frame_local[s, r, 1]
                    + base_rot[k, 2] * frame_local[s, r, 2]
                )


@njit(cache=True, nogil=True, error_model="numpy")
def length_target(ex, ey, ez, rest, tolerance):
    """(segment e out of (1 +- tolerance) rest length, its length, the nearer bound): the
    follow-the-leader decision for one segment (a zero-length segment is left alone)."""
    l = math.sqrt(ex * ex + ey * ey + ez * ez)
    lo = rest * (1.0 - tolerance)
    hi = rest * (1.0 + tolerance)
    return (l > hi or l < lo) and l >= 1e-30, l, hi if l > hi else lo


@njit(cache=True, nogil=True, error_model="numpy")
def projection_step(ex, ey, ez, px, py, pz, rest, tolerance):
    """Follow-the-leader for one segment e (child minus parent vertex) whose parent
    segment is p: (move, direction, factor), the child going to parent + direction *
    factor. A zero-length segment of non-zero rest length (two neighbours on one point, as
    a blow-up's rounding leaves them) has no direction to restore along: it takes the
    parent segment's (the caller passes -z at the root)."""
    move, l, target = length_target(ex, ey, ez, rest, tolerance)
    if not move and l < 1e-30 < rest:
        ex, ey, ez = px, py, pz
        l = math.sqrt(ex * ex + ey * ey + ez * ez)
        move, target = l >= 1e-30, rest
    return move, ex, ey, ez, target / l if move else 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def length_step(rest_length, tolerance, a, v, pos):  # outputs: pos[v]
    """Follow-the-leader for the segment from v - 1 to v of the strand starting at a
    (`projection_step`; the root's parent segment is -z): True if it moved vertex v."""
    j = v - 1
    px, py, pz = 0.0, 0.0, -1.0
    if j > a:
        px = pos[j, 0] - pos[j - 1, 0]
        py = pos[j, 1] - pos[j - 1, 1]
        pz = pos[j, 2] - pos[j - 1, 2]
    move, ex, ey, ez, f = projection_step(
        pos[v, 0] - pos[j, 0], pos[v, 1] - pos[j, 1], pos[v, 2] - pos[j, 2],
        px, py, pz, rest_length[j], tolerance,
    )  # fmt: skip
    if move:
        pos[v, 0] = pos[j, 0] + ex * f
        pos[v, 1] = pos[j, 1] + ey * f
        pos[v, 2] = pos[j, 2] + ez * f
    return move


@njit(cache=True, nogil=True, error_model="numpy")
def sweep_goes_on(rest_length, tolerance, a, v, pos, it, pushed):  # outputs: pos[v]
    """The rest of one alternation of a collider's root-to-tip sweep at vertex v of the
    strand starting at a, after its push-out (``pushed``: the push moved it): the length
    step, and whether to push again. It stops when a push after a length step found v
    outside, at the root, without a length tolerance, or when the length step left v
    alone (both constraints hold)."""
    if it > 0 and not pushed:
        return False
    if v == a or not tolerance > 0.0:
        return False
    return length_step(rest_length, tolerance, a, v, pos)


@njit(cache=True, nogil=True, error_model="numpy")
def strand_is_finite(pos, vel, a, b):
    """True if every position and velocity of strand a..b-1 is finite."""
    bad = 0
    for i in range(a, b):
        for k in range(3):
            # x * 0 is NaN for an infinite or NaN x, else 0 (no branch: vectorises)
            bad |= pos[i, k] * 0.0 + vel[i, k] * 0.0 != 0.0
    return bad == 0


@njit(cache=True, nogil=True, error_model="numpy")
def strand_buffer(strand_offsets, first, last, pos):
    """Room for the positions of the longest of strands first..last-1 (for `keep_strand`)."""
    longest = 0
    for s in range(first, last):
        longest = max(longest, strand_offsets[s + 1] - strand_offsets[s])
    return np.empty((longest, 3), dtype=pos.dtype)


@njit(cache=True, nogil=True, error_model="numpy")
def keep_strand(pos, a, b, before):  # outputs: before (at least b - a, 3)
    """Copy strand a..b-1's positions (before the post-step stages move them)."""
    for i in range(a, b):
        for k in range(3):
            before[i - a, k] = pos[i, k]


@njit(cache=True, nogil=True, error_model="numpy")
def finish_strand(pos, vel, before, a, b, inv_h):  # outputs: vel (strand a..b-1)
    """After a strand's post-step stages: v += (x - x_before) * inv_h, then 1 if any of
    its values is non-finite, else 0 (the guard resets that strand)."""
    for i in range(a, b):
        for k in range(3):
            vel[i, k] += (pos[i, k] - before[i - a, k]) * inv_h
    return 0 if strand_is_finite(pos, vel, a, b) else 1


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def find_runaway_strands(
    strand_offsets, partition_strand_offsets, strand_length, root_pos, pos, vel, max_speed, bad
):  # outputs: bad (S,) uint8
    """Flag strands that blew up without (yet) turning non-finite: a vertex faster than
    max_speed [m/s], a vertex farther than twice the strand's length from its first
    vertex (more than 100 % stretch), or a first vertex a strand length off its root.
    NaN fails every comparison, so a non-finite strand is flagged too. Returns the count."""
    count = 0
    v2max = max_speed * max_speed
    for p in prange(len(partition_strand_offsets) - 1):
        for s in range(partition_strand_offsets[p], partition_strand_offsets[p + 1]):
            a = strand_offsets[s]
            L = strand_length[s]
            r2max = 4.0 * L * L
            d0 = (
                (pos[a, 0] - root_pos[s, 0]) ** 2
                + (pos[a, 1] - root_pos[s, 1]) ** 2
                + (pos[a, 2] - root_pos[s, 2]) ** 2
            )
            ok = d0 <= L * L
            for i in range(a, strand_offsets[s + 1]):
                v2 = vel[i, 0] ** 2 + vel[i, 1] ** 2 + vel[i, 2] ** 2
                r2 = (
                    (pos[i, 0] - pos[a, 0]) ** 2
                    + (pos[i, 1] - pos[a, 1]) ** 2
                    + (pos[i, 2] - pos[a, 2]) ** 2
                )
                ok = ok and v2 <= v2max and r2 <= r2max
            flag = 0 if ok else 1
            bad[s] = flag
            count += flag
    return count


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def measure_strands(
    strand_offsets, partition_strand_offsets, rest_length, pos, vel, out_stretch, out_speed
):  # outputs: out_stretch (P,), out_speed (P,)
    """Largest |l/L - 1| and largest speed [m/s] in each partition."""
    for p in prange(len(partition_strand_offsets) - 1):
        st = 0.0
        sp = 0.0
        for s in range(partition_strand_offsets[p], partition_strand_offsets[p + 1]):
            a = strand_offsets[s]
            b = strand_offsets[s + 1]
            for j in range(a, b):
                v2 = vel[j, 0] ** 2 + vel[j, 1] ** 2 + vel[j, 2] ** 2
                sp = max(sp, math.sqrt(v2))
                if j < b - 1 and rest_length[j] > 0.0:
                    l = math.sqrt(
                        (pos[j + 1, 0] - pos[j, 0]) ** 2
                        + (pos[j + 1, 1] - pos[j, 1]) ** 2
                        + (pos[j + 1, 2] - pos[j, 2]) ** 2
                    )
                    st = max(st, abs(l / rest_length[j] - 1.0))
        out_stretch[p] = st
        out_speed[p] = sp
