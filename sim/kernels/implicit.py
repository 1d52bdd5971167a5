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

from sim.kernels.integrate import strand_forces

__all__ = ["BAND", "banded_cholesky_solve", "step_implicit"]

BAND = 8  # lower half-bandwidth in scalar rows (3 x 2 vertices + 2)


@njit(cache=True)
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


@njit(cache=True)
def _add_block(band, rhs, vt, a, p, q, B, scale):  # outputs: band, rhs
    """Add scale * B to K[p, q] (and its transpose to K[q, p]) of one strand.

    p >= q are global vertex indices; free vertices are a+1.., row 3 (i - a - 1). The
    product -scale * K v~ goes to the right-hand side for every block; only free-free
    blocks go into the matrix."""
    for al in range(3):
        for be in range(3):
            v = scale * B[al, be]
            rhs_p = 3 * (p - a - 1) + al
            if p > a:
                rhs[rhs_p] -= v * vt[q, be]
            if p != q and q > a:
                rhs[3 * (q - a - 1) + be] -= v * vt[p, al]
            if p > a and q > a:
                r = rhs_p
                c = 3 * (q - a - 1) + be
                if r >= c:
                    band[r, r - c] += v


@njit(cache=True)
def _stretch_block(t, l, rest, k, out):  # outputs: out (3, 3)
    """k [t t^T + max(0, 1 - L/l) (I - t t^T)]: PSD stretch stiffness of one segment."""
    g = 1.0 - rest / l if l > rest else 0.0
    for al in range(3):
        for be in range(3):
            tt = t[al] * t[be]
            out[al, be] = k * (tt + g * ((1.0 if al == be else 0.0) - tt))


@njit(cache=True)
def _projector(t, inv_l, out):  # outputs: out (3, 3)
    for al in range(3):
        for be in range(3):
            out[al, be] = ((1.0 if al == be else 0.0) - t[al] * t[be]) * inv_l


@njit(cache=True)
def _matmul3(X, Y, c, out):  # outputs: out = c X Y
    for al in range(3):
        for be in range(3):
            s = 0.0
            for g in range(3):
                s += X[al, g] * Y[g, be]
            out[al, be] = c * s


@njit(cache=True, parallel=True)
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
):  # outputs: scratch (tangent .. blocks); pos, vel (state, in place). Returns failures.
    """One linearly implicit Euler step of every strand; band (P, 3 n_max, BAND+1),
    rhs (P, 3 n_max) and blocks (P, 6, 3, 3) are float64 scratch per partition."""
    h2 = h * h
    failures = 0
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
            # stretch: K[j,j] = K[j+1,j+1] = S, K[j+1,j] = -S
            for j in range(a, b - 1):
                _stretch_block(tangent[j], length[j], rest_length[j], stretch_k[j], J[0])
                _add_block(bnd, r, vel_tilde, a, j, j, J[0], h2)
                _add_block(bnd, r, vel_tilde, a, j + 1, j + 1, J[0], h2)
                _add_block(bnd, r, vel_tilde, a, j + 1, j, J[0], -h2)
            # bending (Gauss-Newton): K[p,q] = c J_p J_q with J_{i-1} = P_{i-1}/l_{i-1},
            # J_{i+1} = P_i/l_i, J_i = -(J_{i-1} + J_{i+1}); the clamp has no J_{i-1}.
            first = a if clamped else a + 1
            for i in range(first, b - 1):
                c = bend_k[i]
                if c == 0.0:
                    continue
                _projector(tangent[i], 1.0 / max(length[i], 1e-30), J[1])  # J_{i+1}
                if i > a:
                    _projector(tangent[i - 1], 1.0 / max(length[i - 1], 1e-30), J[2])
                else:
                    for al in range(3):
                        for be in range(3):
                            J[2, al, be] = 0.0
                for al in range(3):
                    for be in range(3):
                        J[3, al, be] = -(J[1, al, be] + J[2, al, be])  # J_i
                _matmul3(J[1], J[1], c, J[4])
                _add_block(bnd, r, vel_tilde, a, i + 1, i + 1, J[4], h2)
                _matmul3(J[1], J[3], c, J[4])
                _add_block(bnd, r, vel_tilde, a, i + 1, i, J[4], h2)
                _matmul3(J[3], J[3], c, J[4])
                _add_block(bnd, r, vel_tilde, a, i, i, J[4], h2)
                if i > a:
                    _matmul3(J[1], J[2], c, J[4])
                    _add_block(bnd, r, vel_tilde, a, i + 1, i - 1, J[4], h2)
                    _matmul3(J[3], J[2], c, J[4])
                    _add_block(bnd, r, vel_tilde, a, i, i - 1, J[4], h2)
                    _matmul3(J[2], J[2], c, J[4])
                    _add_block(bnd, r, vel_tilde, a, i - 1, i - 1, J[4], h2)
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
    return failures
