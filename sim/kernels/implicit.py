"""Linearly implicit backward Euler with a per-strand banded solve.

One Newton step of backward Euler (Baraff & Witkin 1998, eq. 6-7):
    (M + h C + h^2 K) dv = h f(x, v) - h^2 K v~,   x+ = x + h (v + dv)
with K = -df/dx made positive semi-definite (stretch: the transverse term clamped at
l < L; bending: the Gauss-Newton term c J^T J) and C = -df/dv (drag + damping, diagonal).
v~ is v with each kinematic root's end-of-step velocity. Bending couples vertices two
apart, so A is block-pentadiagonal: a symmetric band of half-width 8 over the 3(n-1)
free coordinates of a strand, factored by banded Cholesky in float64. Cost per strand is
linear in its vertex count.
"""

from __future__ import annotations

import math

from numba import njit, prange

from sim.kernels.constraints import finish_strand
from sim.kernels.forces import angle_factor
from sim.kernels.integrate import strand_forces

__all__ = ["BAND", "banded_cholesky_solve", "step_implicit"]

BAND = 8  # lower half-bandwidth in scalar rows (3 x 2 vertices + 2)


@njit(cache=True, nogil=True)
def banded_cholesky_solve(band, rhs, n):  # outputs: band (factor), rhs (solution)
    """Solve A x = rhs in place; band[r, d] = A[r, r - d] for d in 0..BAND (lower band).

    Returns False if A is not positive definite (the system is then left unsolved)."""
    w = BAND
    for j in range(n):
        s = band[j, 0]
        for k in range(max(0, j - w), j):
            v = band[j, j - k]
            s -= v * v
        if s <= 0.0 or not math.isfinite(s):
            return False
        d = math.sqrt(s)
        band[j, 0] = d
        inv = 1.0 / d
        for i in range(j + 1, min(n, j + w + 1)):
            s = band[i, i - j]
            for k in range(max(0, i - w), j):
                s -= band[i, i - k] * band[j, j - k]
            band[i, i - j] = s * inv
    # forward: L y = rhs
    for i in range(n):
        s = rhs[i]
        for k in range(max(0, i - w), i):
            s -= band[i, i - k] * rhs[k]
        rhs[i] = s / band[i, 0]
    # backward: L^T x = y
    for i in range(n - 1, -1, -1):
        s = rhs[i]
        for k in range(i + 1, min(n, i + w + 1)):
            s -= band[k, k - i] * rhs[k]
        rhs[i] = s / band[i, 0]
    return True


@njit(cache=True, nogil=True)
def _band_add(bnd, a, p, q, B, scale):  # outputs: bnd
    """Add scale * B (3, 3) to the free-free block A[p, q] (p >= q, global vertex indices;
    free vertices are a+1.., row 3 (i - a - 1)); blocks touching the root are skipped."""
    if q <= a:
        return
    rp = 3 * (p - a - 1)
    if p == q:
        for al in range(3):
            for be in range(al + 1):
                bnd[rp + al, al - be] += scale * B[al, be]
    else:
        off = rp - 3 * (q - a - 1)
        for al in range(3):
            for be in range(3):
                bnd[rp + al, off + al - be] += scale * B[al, be]


@njit(cache=True, nogil=True)
def _projector(t0, t1, t2, inv_l2, out):  # outputs: out = (I - t t^T) / l^2
    out[0, 0] = (1.0 - t0 * t0) * inv_l2
    out[1, 1] = (1.0 - t1 * t1) * inv_l2
    out[2, 2] = (1.0 - t2 * t2) * inv_l2
    out[0, 1] = out[1, 0] = -t0 * t1 * inv_l2
    out[0, 2] = out[2, 0] = -t0 * t2 * inv_l2
    out[1, 2] = out[2, 1] = -t1 * t2 * inv_l2


@njit(cache=True, nogil=True)
def _project(t0, t1, t2, inv_l, x0, x1, x2):
    """(I - t t^T) x / l."""
    d = t0 * x0 + t1 * x1 + t2 * x2
    return (x0 - d * t0) * inv_l, (x1 - d * t1) * inv_l, (x2 - d * t2) * inv_l


@njit(cache=True, nogil=True)
def _rhs_sub(r, a, i, scale, y0, y1, y2):  # outputs: r
    if i > a:
        q = 3 * (i - a - 1)
        r[q] -= scale * y0
        r[q + 1] -= scale * y1
        r[q + 2] -= scale * y2


@njit(cache=True, nogil=True, parallel=True)
def step_implicit(
    strand_offsets,
    partition_strand_offsets,
    mass,
    inv_mass,
    rest_length,
    stretch_k,
    bend_k,
    bend_rest,
    damping,
    drag,
    clamped,
    curved,
    gravity,
    air_vel,
    root_pos,
    root_frame,
    h,
    length_tolerance,
    finish,
    tangent,
    length,
    bend_target,
    force,
    vel_tilde,
    band,
    rhs,
    blocks,
    pos,
    vel,
    bad,
):  # outputs: scratch (tangent .. blocks); pos, vel (state, in place); bad
    """One linearly implicit Euler step of every strand; band (P, 3 n_max, BAND+1),
    rhs (P, 3 n_max) and blocks (P, 6, 3, 3) are float64 scratch per partition.
    ``finish``: as integrate.step_explicit. Returns (failures, flagged strands)."""
    h2 = h * h
    failures = 0
    count = 0
    for p in prange(len(partition_strand_offsets) - 1):
        bnd = band[p]
        r = rhs[p]
        J = blocks[p]
        for s in range(partition_strand_offsets[p], partition_strand_offsets[p + 1]):
            a = strand_offsets[s]
            b = strand_offsets[s + 1]
            n = 3 * (b - a - 1)
            strand_forces(
                pos, vel, mass, rest_length, stretch_k, bend_k, bend_rest, damping, drag,
                air_vel, gravity, root_frame[s], clamped, curved, a, b,
                tangent, length, bend_target, force,
            )  # fmt: skip
            for i in range(a, b):
                for k in range(3):
                    vel_tilde[i, k] = vel[i, k]
            for k in range(3):
                vel_tilde[a, k] = (root_pos[s, k] - pos[a, k]) / h
            for row in range(n):
                for d in range(BAND + 1):
                    bnd[row, d] = 0.0
            for i in range(a + 1, b):
                row = 3 * (i - a - 1)
                diag = mass[i] + h * (drag[i] + damping[i])
                for k in range(3):
                    bnd[row + k, 0] += diag
                    r[row + k] = h * force[i, k]
            # stretch segment j: K[j,j] = K[j+1,j+1] = S, K[j+1,j] = -S with
            # S = k [t t^T + g (I - t t^T)], g = max(0, 1 - L/l). The right-hand side
            # takes -h^2 K v~ matrix-free.
            S = J[0]
            for j in range(a, b - 1):
                t0, t1, t2 = tangent[j, 0], tangent[j, 1], tangent[j, 2]
                l = length[j]
                k = stretch_k[j]
                g = 1.0 - rest_length[j] / l if l > rest_length[j] else 0.0
                _projector(t0, t1, t2, k * g, S)  # k g (I - t t^T) ...
                S[0, 0] += k * t0 * t0  # ... + k t t^T
                S[1, 1] += k * t1 * t1
                S[2, 2] += k * t2 * t2
                S[0, 1] += k * t0 * t1
                S[1, 0] += k * t0 * t1
                S[0, 2] += k * t0 * t2
                S[2, 0] += k * t0 * t2
                S[1, 2] += k * t1 * t2
                S[2, 1] += k * t1 * t2
                _band_add(bnd, a, j, j, S, h2)
                _band_add(bnd, a, j + 1, j + 1, S, h2)
                _band_add(bnd, a, j + 1, j, S, -h2)
                d0 = vel_tilde[j + 1, 0] - vel_tilde[j, 0]
                d1 = vel_tilde[j + 1, 1] - vel_tilde[j, 1]
                d2 = vel_tilde[j + 1, 2] - vel_tilde[j, 2]
                td = t0 * d0 + t1 * d1 + t2 * d2
                y0 = k * (td * t0 + g * (d0 - td * t0))
                y1 = k * (td * t1 + g * (d1 - td * t1))
                y2 = k * (td * t2 + g * (d2 - td * t2))
                _rhs_sub(r, a, j + 1, h2, y0, y1, y2)
                _rhs_sub(r, a, j, -h2, y0, y1, y2)
            # bending at i (Gauss-Newton, c J^T J): J_{i-1} = A = P_{i-1}/l_{i-1},
            # J_{i+1} = B = P_i/l_i, J_i = -(A + B); A A = P_{i-1}/l_{i-1}^2 (P is a
            # projector), so the only product is A B. The clamp (i = a) has A = 0.
            AA = J[1]
            BB = J[2]
            AB = J[3]
            T = J[4]
            first = a if clamped else a + 1
            for i in range(first, b - 1):
                c = bend_k[i]
                if c == 0.0:
                    continue
                tb0, tb1, tb2 = tangent[i, 0], tangent[i, 1], tangent[i, 2]
                if i > a:
                    q0, q1, q2 = tangent[i - 1, 0], tangent[i - 1, 1], tangent[i - 1, 2]
                else:
                    q0, q1, q2 = root_frame[s, 0, 0], root_frame[s, 0, 1], root_frame[s, 0, 2]
                k0 = tb0 - q0 - bend_target[i, 0]
                k1 = tb1 - q1 - bend_target[i, 1]
                k2 = tb2 - q2 - bend_target[i, 2]
                ch2 = c * angle_factor(math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)) * h2
                inv_lb = 1.0 / max(length[i], 1e-30)
                _projector(tb0, tb1, tb2, inv_lb * inv_lb, BB)
                # J v~ and its distribution
                e0 = vel_tilde[i + 1, 0] - vel_tilde[i, 0]
                e1 = vel_tilde[i + 1, 1] - vel_tilde[i, 1]
                e2 = vel_tilde[i + 1, 2] - vel_tilde[i, 2]
                w0, w1, w2 = _project(tb0, tb1, tb2, inv_lb, e0, e1, e2)
                if i > a:
                    ta0, ta1, ta2 = tangent[i - 1, 0], tangent[i - 1, 1], tangent[i - 1, 2]
                    inv_la = 1.0 / max(length[i - 1], 1e-30)
                    f0 = vel_tilde[i - 1, 0] - vel_tilde[i, 0]
                    f1 = vel_tilde[i - 1, 1] - vel_tilde[i, 1]
                    f2 = vel_tilde[i - 1, 2] - vel_tilde[i, 2]
                    u0, u1, u2 = _project(ta0, ta1, ta2, inv_la, f0, f1, f2)
                    w0 += u0
                    w1 += u1
                    w2 += u2
                bw0, bw1, bw2 = _project(tb0, tb1, tb2, inv_lb, w0, w1, w2)
                _rhs_sub(r, a, i + 1, ch2, bw0, bw1, bw2)
                _rhs_sub(r, a, i, -ch2, bw0, bw1, bw2)
                _band_add(bnd, a, i + 1, i + 1, BB, ch2)
                if i > a:
                    aw0, aw1, aw2 = _project(ta0, ta1, ta2, inv_la, w0, w1, w2)
                    _rhs_sub(r, a, i - 1, ch2, aw0, aw1, aw2)
                    _rhs_sub(r, a, i, -ch2, aw0, aw1, aw2)
                    _projector(ta0, ta1, ta2, inv_la * inv_la, AA)
                    lab = max(length[i - 1], 1e-30) * max(length[i], 1e-30)
                    for al in range(3):  # A B = (AA)(BB) l_{i-1} l_i
                        for be in range(3):
                            acc = 0.0
                            for gg in range(3):
                                acc += AA[al, gg] * BB[gg, be]
                            AB[al, be] = acc * lab
                    # K[i+1,i] = -c (BA + BB); K[i,i] = c (AA + AB + BA + BB)
                    # K[i+1,i-1] = c BA; K[i,i-1] = -c (AA + BA); K[i-1,i-1] = c AA
                    for al in range(3):
                        for be in range(3):
                            T[al, be] = AB[be, al] + BB[al, be]
                    _band_add(bnd, a, i + 1, i, T, -ch2)
                    for al in range(3):
                        for be in range(3):
                            T[al, be] = AA[al, be] + AB[al, be] + AB[be, al] + BB[al, be]
                    _band_add(bnd, a, i, i, T, ch2)
                    for al in range(3):
                        for be in range(3):
                            T[al, be] = AB[be, al]
                    _band_add(bnd, a, i + 1, i - 1, T, ch2)
                    for al in range(3):
                        for be in range(3):
                            T[al, be] = AA[al, be] + AB[be, al]
                    _band_add(bnd, a, i, i - 1, T, -ch2)
                    _band_add(bnd, a, i - 1, i - 1, AA, ch2)
            ok = banded_cholesky_solve(bnd, r, n)
            if not ok:
                failures += 1
            for i in range(a + 1, b):
                row = 3 * (i - a - 1)
                for k in range(3):
                    if ok:
                        vel[i, k] += r[row + k]
                    pos[i, k] += h * vel[i, k]
            for k in range(3):
                vel[a, k] = vel_tilde[a, k]
                pos[a, k] = root_pos[s, k]
            if finish:
                count += finish_strand(rest_length, length_tolerance, h, a, b, pos, vel, bad, s)
    return failures, count
