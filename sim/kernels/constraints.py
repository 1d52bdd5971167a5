"""Post-step stages: roots, length steps, velocity correction, guard, measures."""

from __future__ import annotations

import math

from numba import njit, prange

__all__ = [
    "contact_corner",
    "contact_length",
    "find_runaway_strands",
    "finish_strands",
    "follow_leader",
    "length_target",
    "measure_strands",
    "next_parent",
    "place_roots",
    "projection_step",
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
def follow_leader(rest, tolerance, qx, qy, qz, jx, jy, jz, x, y, z):
    """Follow-the-leader for the segment from a parent vertex at j to its child at (x, y,
    z), the parent's own segment being q (-z at the root): (moved, the child's new
    position; the old one if it did not move). Scalars only: a call with array arguments
    costs more than this step (docs/BENCHMARKS.md, "Collision share of the frame: no calls
    with arrays per strand or vertex"), so the sweeps read and write the positions
    themselves."""
    move, ex, ey, ez, f = projection_step(x - jx, y - jy, z - jz, qx, qy, qz, rest, tolerance)
    if move:
        return True, jx + ex * f, jy + ey * f, jz + ez * f
    return False, x + 0.0, y + 0.0, z + 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def contact_length(rest, tolerance, qx, qy, qz, jx, jy, jz, x, y, z, nx, ny, nz):
    """The length step for a child just pushed out to (x, y, z) on a contact plane
    through it with outward unit normal n, its parent at j and the parent's segment q:
    (moved, the child's new position). Follow-the-leader where its point stays on the
    plane's outer side; else (a taut segment whose parent lies below the plane, where
    follow-the-leader would pull the child back in along the chord) the nearest point of
    the plane at the segment's length bound, which slides the child along the plane
    towards the parent; if no point of the plane is that near the parent, the point of
    the bound highest above it. A sweep that ended on follow-the-leader left such a child
    as deep as the parent is below the plane (docs/ACCURACY.md, "Contact that knows the
    segment")."""
    go, fx, fy, fz = follow_leader(rest, tolerance, qx, qy, qz, jx, jy, jz, x, y, z)
    if not go or nx * (fx - x) + ny * (fy - y) + nz * (fz - z) >= 0.0:
        return go, fx, fy, fz
    bound = math.sqrt((fx - jx) ** 2 + (fy - jy) ** 2 + (fz - jz) ** 2)
    below = nx * (x - jx) + ny * (y - jy) + nz * (z - jz)  # the parent's depth under the plane
    if below >= bound:
        return True, jx + bound * nx, jy + bound * ny, jz + bound * nz
    # the foot of the parent on the plane, and the child's way from it within the plane
    cx, cy, cz = jx + below * nx, jy + below * ny, jz + below * nz
    ux, uy, uz = x - cx, y - cy, z - cz
    u = math.sqrt(ux * ux + uy * uy + uz * uz)
    if u < 1e-30:
        return True, fx, fy, fz
    r = math.sqrt(bound * bound - below * below) / u
    return True, cx + r * ux, cy + r * uy, cz + r * uz


CORNER_ITERATIONS = 24
"""Dykstra rounds of :func:`contact_corner` (each projects on the two planes and the ball)."""
CORNER_SLACK = 1e-6
"""[m] how far below a contact plane :func:`contact_corner` may leave a child before it
lowers the planes (Dykstra's rounds converge towards the planes, not onto them)."""


@njit(cache=True, nogil=True, error_model="numpy")
def _above(x, y, z, cx, cy, cz, nx, ny, nz):
    """(x, y, z) projected on the half-space n.(p - c) >= 0."""
    d = nx * (x - cx) + ny * (y - cy) + nz * (z - cz)
    if d >= 0.0:
        return x, y, z
    return x - d * nx, y - d * ny, z - d * nz


@njit(cache=True, nogil=True, error_model="numpy")
def _dykstra(bound, jx, jy, jz, x, y, z, ax, ay, az, mx, my, mz, bx, by, bz, nx, ny, nz):
    """The point nearest (x, y, z) above the planes through a (normal m) and b (normal
    n) and within ``bound`` of j, by Dykstra's alternating projections
    (CORNER_ITERATIONS rounds); and by how much it is still below the lower plane."""
    px, py, pz = x + 0.0, y + 0.0, z + 0.0
    e1x, e1y, e1z = 0.0, 0.0, 0.0  # Dykstra's corrections, one per set
    e2x, e2y, e2z = 0.0, 0.0, 0.0
    e3x, e3y, e3z = 0.0, 0.0, 0.0
    for _ in range(CORNER_ITERATIONS):
        tx, ty, tz = _above(px + e1x, py + e1y, pz + e1z, ax, ay, az, mx, my, mz)
        e1x, e1y, e1z = px + e1x - tx, py + e1y - ty, pz + e1z - tz
        px, py, pz = tx, ty, tz
        tx, ty, tz = _above(px + e2x, py + e2y, pz + e2z, bx, by, bz, nx, ny, nz)
        e2x, e2y, e2z = px + e2x - tx, py + e2y - ty, pz + e2z - tz
        px, py, pz = tx, ty, tz
        ux, uy, uz = px + e3x - jx, py + e3y - jy, pz + e3z - jz
        u = math.sqrt(ux * ux + uy * uy + uz * uz)
        f = bound / u if u > bound else 1.0
        tx, ty, tz = jx + f * ux, jy + f * uy, jz + f * uz
        e3x, e3y, e3z = px + e3x - tx, py + e3y - ty, pz + e3z - tz
        px, py, pz = tx, ty, tz
    below = -min(
        mx * (px - ax) + my * (py - ay) + mz * (pz - az),
        nx * (px - bx) + ny * (py - by) + nz * (pz - bz),
    )
    return px, py, pz, below


@njit(cache=True, nogil=True, error_model="numpy")
def _lengthen(short, jx, jy, jz, x, y, z, ax, ay, az, mx, my, mz, bx, by, bz, nx, ny, nz):
    """A child at (x, y, z) above both planes (through a, normal m; through b, normal n)
    but nearer than ``short`` to its parent j, moved to ``short`` from j along what keeps
    it on the planes it touches: the crease line where it touches both, its plane where
    it touches one, the segment's direction where it touches none."""
    slack = 10.0 * CORNER_SLACK
    on_m = mx * (x - ax) + my * (y - ay) + mz * (z - az) <= slack
    on_n = nx * (x - bx) + ny * (y - by) + nz * (z - bz) <= slack
    dx, dy, dz = x - jx, y - jy, z - jz
    if on_m and on_n:
        tx, ty, tz = my * nz - mz * ny, mz * nx - mx * nz, mx * ny - my * nx
        t = math.sqrt(tx * tx + ty * ty + tz * tz)
        if t > 1e-3:  # not a slot between parallel faces: along the crease
            tx, ty, tz = tx / t, ty / t, tz / t
            b = tx * dx + ty * dy + tz * dz
            c = dx * dx + dy * dy + dz * dz - short * short  # < 0: two roots, either sign
            root = math.sqrt(b * b - c)
            s = -b + root if b >= 0.0 else -b - root  # the nearer of the two
            return x + s * tx, y + s * ty, z + s * tz
        on_n = False
    if on_m or on_n:  # within the plane touched, away from the parent's foot on it
        ux, uy, uz = (mx, my, mz) if on_m else (nx, ny, nz)
        below = ux * dx + uy * dy + uz * dz
        fx, fy, fz = dx - below * ux, dy - below * uy, dz - below * uz
        f = math.sqrt(fx * fx + fy * fy + fz * fz)
        if f > 1e-30 and short > abs(below):
            r = math.sqrt(short * short - below * below) / f
            return jx + below * ux + r * fx, jy + below * uy + r * fy, jz + below * uz + r * fz
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    if d < 1e-30:
        return x + 0.0, y + 0.0, z + 0.0
    return jx + short * dx / d, jy + short * dy / d, jz + short * dz / d


@njit(cache=True, nogil=True, error_model="numpy")
def contact_corner(rest, tolerance, lift, jx, jy, jz, x, y, z, ax, ay, az, mx, my, mz, nx, ny, nz):
    """The length step for a child pushed out twice at one vertex, by two contact planes
    (through a with normal m, the earlier push; through its new place (x, y, z) with
    normal n), each ``lift`` above the surface it was pushed out of: the point nearest
    (x, y, z) above both planes and within (1 + tolerance) rest of its parent j
    (`_dykstra`), then, if nearer than (1 - tolerance) rest, moved out to it along what
    keeps both contacts (`_lengthen`). In a crease (an ear against the head) the two
    pushes of one plane at a time send the child from one side to the other; this point
    satisfies both (docs/ACCURACY.md, "Contact that knows the segment"). Where the
    crease is too narrow for both planes (the margins overlap), the planes are lowered,
    by half ``lift`` and then to the surfaces themselves."""
    for k in range(3):
        down = 0.5 * k * lift
        ax2, ay2, az2 = ax - down * mx, ay - down * my, az - down * mz
        bx, by, bz = x - down * nx, y - down * ny, z - down * nz
        px, py, pz, below = _dykstra(
            rest * (1.0 + tolerance), jx, jy, jz, x, y, z, ax2, ay2, az2, mx, my, mz, bx, by,
            bz, nx, ny, nz,
        )  # fmt: skip
        if below <= CORNER_SLACK:
            break
    short = rest * (1.0 - tolerance)
    if (px - jx) ** 2 + (py - jy) ** 2 + (pz - jz) ** 2 < short * short:
        px, py, pz = _lengthen(
            short, jx, jy, jz, px, py, pz, ax2, ay2, az2, mx, my, mz, bx, by, bz, nx, ny, nz
        )
    return px, py, pz


@njit(cache=True, nogil=True, error_model="numpy")
def next_parent(at_root, qx, qy, qz, jx, jy, jz, x, y, z):
    """Once a root-to-tip sweep has settled a vertex at (x, y, z) whose parent is at j:
    the parent segment and the parent position for its child, (q, x). The root keeps q
    (-z: follow_leader's parent segment at the root)."""
    if at_root:
        return qx, qy, qz, x, y, z
    return x - jx, y - jy, z - jz, x, y, z


@njit(cache=True, nogil=True, error_model="numpy")
def finish_strands(strand_offsets, first, last, pos, vel, before, inv_h, out_bad):
    # outputs: vel (strands first..last-1), out_bad (first..last-1)
    """After the post-step stages of strands first..last-1 (``before``: a copy of their
    vertices' positions taken before the stages): v += (x - x_before) * inv_h,
    then out_bad[s] = 1 if strand s has a non-finite value (the guard resets it), else 0.
    Returns the number flagged."""
    a0 = strand_offsets[first]
    n = 3 * (strand_offsets[last] - a0)
    x = pos[a0 : strand_offsets[last]].reshape(n)  # flat loops vectorise
    u = vel[a0 : strand_offsets[last]].reshape(n)
    x0 = before.reshape(n)
    for i in range(n):
        u[i] += (x[i] - x0[i]) * inv_h
    flagged = 0
    for s in range(first, last):
        bad = 0
        for i in range(3 * (strand_offsets[s] - a0), 3 * (strand_offsets[s + 1] - a0)):
            # x * 0 is NaN for an infinite or NaN x, else 0 (no branch: vectorises)
            bad |= x[i] * 0.0 + u[i] * 0.0 != 0.0
        out_bad[s] = bad
        flagged += bad
    return flagged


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
