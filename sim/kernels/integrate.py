"""Time steppers over partitions: symplectic Euler and XPBD.

Every stepper loops ``prange`` over partitions and serially over the strands of a
partition, so results do not depend on the thread count. Roots (vertex a of each strand)
are kinematic: they are placed at ``root_pos`` (the pose at the end of the step) with the
matching velocity.
"""

from __future__ import annotations

import math

from numba import njit, prange

from sim.kernels.forces import (
    add_bend_forces,
    add_external_forces,
    add_stretch_forces,
    angle_factor,
    compute_edges,
    transport_bend_targets,
)

__all__ = ["step_explicit", "step_pbd", "strand_forces"]


@njit(cache=True)
def strand_forces(
    pos,
    vel,
    mass,
    rest_length,
    stretch_k,
    bend_k,
    bend_rest,
    damping,
    drag,
    air_vel,
    gravity,
    root_frame,
    clamped,
    curved,
    a,
    b,
    tangent,
    length,
    bend_target,
    force,
):  # outputs: tangent, length, bend_target, force
    """All forces on strand a..b-1 at (pos, vel)."""
    for i in range(a, b):
        force[i, 0] = 0.0
        force[i, 1] = 0.0
        force[i, 2] = 0.0
    compute_edges(pos, a, b, tangent, length)
    if curved:
        transport_bend_targets(tangent, bend_rest, root_frame, clamped, a, b, bend_target)
    add_stretch_forces(tangent, length, rest_length, stretch_k, a, b, force)
    add_bend_forces(tangent, length, bend_k, bend_target, root_frame[0], clamped, a, b, force)
    add_external_forces(vel, mass, damping, drag, air_vel, gravity, a, b, force)


@njit(cache=True, parallel=True)
def step_explicit(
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
    pos,
    vel,
):  # outputs: tangent, length, bend_target, force (scratch); pos, vel (state, in place)
    """Symplectic Euler: v += h M^-1 f(x, v); x += h v (the seed's scheme)."""
    for p in prange(len(partition_strand_offsets) - 1):
        for s in range(partition_strand_offsets[p], partition_strand_offsets[p + 1]):
            a = strand_offsets[s]
            b = strand_offsets[s + 1]
            strand_forces(
                pos, vel, mass, rest_length, stretch_k, bend_k, bend_rest, damping, drag,
                air_vel, gravity, root_frame[s], clamped, curved, a, b,
                tangent, length, bend_target, force,
            )  # fmt: skip
            for i in range(a + 1, b):
                w = h * inv_mass[i]
                for k in range(3):
                    vel[i, k] += w * force[i, k]
                    pos[i, k] += h * vel[i, k]
            for k in range(3):
                vel[a, k] = (root_pos[s, k] - pos[a, k]) / h
                pos[a, k] = root_pos[s, k]


@njit(cache=True)
def _solve3_sym(s00, s01, s02, s11, s12, s22, r0, r1, r2):
    """Solve the symmetric 3x3 system S x = r by cofactors."""
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    det = s00 * c00 + s01 * c01 + s02 * c02
    if abs(det) < 1e-300:
        return 0.0, 0.0, 0.0
    c11 = s00 * s22 - s02 * s02
    c12 = s01 * s02 - s00 * s12
    c22 = s00 * s11 - s01 * s01
    inv = 1.0 / det
    x0 = (c00 * r0 + c01 * r1 + c02 * r2) * inv
    x1 = (c01 * r0 + c11 * r1 + c12 * r2) * inv
    x2 = (c02 * r0 + c12 * r1 + c22 * r2) * inv
    return x0, x1, x2


@njit(cache=True)
def _edge(pos, j):
    ex = pos[j + 1, 0] - pos[j, 0]
    ey = pos[j + 1, 1] - pos[j, 1]
    ez = pos[j + 1, 2] - pos[j, 2]
    n = math.sqrt(ex * ex + ey * ey + ez * ez)
    inv = 1.0 / n if n > 1e-30 else 0.0
    return ex * inv, ey * inv, ez * inv, inv


@njit(cache=True)
def _project_bend(pos, inv_mass, bend_target, root_dir, compliance, lam, a, i):
    # outputs: pos, lam
    """XPBD vector constraint C = t_i - t_{i-1} - r_i (3 rows) at vertex i.

    Gradients: dC/dx_{i+1} = P_i / l_i = B, dC/dx_{i-1} = P_{i-1} / l_{i-1} = A,
    dC/dx_i = -(A + B), with P = I - t t^T (all symmetric)."""
    tx, ty, tz, il = _edge(pos, i)
    if i == a:
        px, py, pz = root_dir[0], root_dir[1], root_dir[2]
        ip = 0.0
    else:
        px, py, pz, ip = _edge(pos, i - 1)
    cx = tx - px - bend_target[i, 0]
    cy = ty - py - bend_target[i, 1]
    cz = tz - pz - bend_target[i, 2]
    # B and A as symmetric 3x3 (upper triangle)
    b00 = (1.0 - tx * tx) * il
    b01 = -tx * ty * il
    b02 = -tx * tz * il
    b11 = (1.0 - ty * ty) * il
    b12 = -ty * tz * il
    b22 = (1.0 - tz * tz) * il
    a00 = (1.0 - px * px) * ip
    a01 = -px * py * ip
    a02 = -px * pz * ip
    a11 = (1.0 - py * py) * ip
    a12 = -py * pz * ip
    a22 = (1.0 - pz * pz) * ip
    wp = inv_mass[i - 1] if i > a else 0.0
    wi = inv_mass[i]
    wn = inv_mass[i + 1]
    # J_i = -(A + B)
    m00 = a00 + b00
    m01 = a01 + b01
    m02 = a02 + b02
    m11 = a11 + b11
    m12 = a12 + b12
    m22 = a22 + b22
    # S = wp A^2 + wi M^2 + wn B^2 + compliance I  (X^2 for symmetric X)
    s00 = wp * (a00 * a00 + a01 * a01 + a02 * a02) + wi * (m00 * m00 + m01 * m01 + m02 * m02)
    s00 += wn * (b00 * b00 + b01 * b01 + b02 * b02) + compliance
    s01 = wp * (a00 * a01 + a01 * a11 + a02 * a12) + wi * (m00 * m01 + m01 * m11 + m02 * m12)
    s01 += wn * (b00 * b01 + b01 * b11 + b02 * b12)
    s02 = wp * (a00 * a02 + a01 * a12 + a02 * a22) + wi * (m00 * m02 + m01 * m12 + m02 * m22)
    s02 += wn * (b00 * b02 + b01 * b12 + b02 * b22)
    s11 = wp * (a01 * a01 + a11 * a11 + a12 * a12) + wi * (m01 * m01 + m11 * m11 + m12 * m12)
    s11 += wn * (b01 * b01 + b11 * b11 + b12 * b12) + compliance
    s12 = wp * (a01 * a02 + a11 * a12 + a12 * a22) + wi * (m01 * m02 + m11 * m12 + m12 * m22)
    s12 += wn * (b01 * b02 + b11 * b12 + b12 * b22)
    s22 = wp * (a02 * a02 + a12 * a12 + a22 * a22) + wi * (m02 * m02 + m12 * m12 + m22 * m22)
    s22 += wn * (b02 * b02 + b12 * b12 + b22 * b22) + compliance
    # E = c/2 psi^2 (see forces.angle_factor): stiffer by psi / sin(psi) at a large kink
    compliance /= angle_factor(math.sqrt(cx * cx + cy * cy + cz * cz))
    r0 = -cx - compliance * lam[i, 0]
    r1 = -cy - compliance * lam[i, 1]
    r2 = -cz - compliance * lam[i, 2]
    d0, d1, d2 = _solve3_sym(s00, s01, s02, s11, s12, s22, r0, r1, r2)
    lam[i, 0] += d0
    lam[i, 1] += d1
    lam[i, 2] += d2
    # dx_j = w_j J_j dlam
    if wp > 0.0:
        pos[i - 1, 0] += wp * (a00 * d0 + a01 * d1 + a02 * d2)
        pos[i - 1, 1] += wp * (a01 * d0 + a11 * d1 + a12 * d2)
        pos[i - 1, 2] += wp * (a02 * d0 + a12 * d1 + a22 * d2)
    if wi > 0.0:
        pos[i, 0] -= wi * (m00 * d0 + m01 * d1 + m02 * d2)
        pos[i, 1] -= wi * (m01 * d0 + m11 * d1 + m12 * d2)
        pos[i, 2] -= wi * (m02 * d0 + m12 * d1 + m22 * d2)
    if wn > 0.0:
        pos[i + 1, 0] += wn * (b00 * d0 + b01 * d1 + b02 * d2)
        pos[i + 1, 1] += wn * (b01 * d0 + b11 * d1 + b12 * d2)
        pos[i + 1, 2] += wn * (b02 * d0 + b12 * d1 + b22 * d2)


@njit(cache=True)
def _solve_stretch_direct(
    pos, inv_mass, rest_length, stretch_k, inv_h2, a, b, tangent, length, lam, diag, upper, rhs
):  # outputs: pos, lam; scratch tangent, length, diag, upper, rhs (strand a..b-1)
    """All stretch constraints of a strand at once: one Newton step of the XPBD system
    (J M^-1 J^T + alpha~) dlam = -C - alpha~ lam, tridiagonal for a chain (neighbours
    couple through their shared vertex: -w_{j+1} t_j . t_{j+1}), solved by the Thomas
    algorithm. Gauss-Seidel needs O(n) sweeps to pass a tension along a strand; this
    needs one."""
    if b - 1 - a <= 0:
        return
    compute_edges(pos, a, b, tangent, length)
    for j in range(a, b - 1):
        alpha = inv_h2 / stretch_k[j]
        diag[j] = inv_mass[j] + inv_mass[j + 1] + alpha
        rhs[j] = -(length[j] - rest_length[j]) - alpha * lam[j]
        if j + 1 < b - 1:
            upper[j] = -inv_mass[j + 1] * (
                tangent[j, 0] * tangent[j + 1, 0]
                + tangent[j, 1] * tangent[j + 1, 1]
                + tangent[j, 2] * tangent[j + 1, 2]
            )
    # Thomas: forward elimination (symmetric tridiagonal), then back substitution
    for j in range(a + 1, b - 1):
        w = upper[j - 1] / diag[j - 1]
        diag[j] -= w * upper[j - 1]
        rhs[j] -= w * rhs[j - 1]
    rhs[b - 2] /= diag[b - 2]
    for j in range(b - 3, a - 1, -1):
        rhs[j] = (rhs[j] - upper[j] * rhs[j + 1]) / diag[j]
    for j in range(a, b - 1):
        d = rhs[j]
        lam[j] += d
        wa = inv_mass[j]
        wb = inv_mass[j + 1]
        for k in range(3):
            pos[j, k] -= wa * d * tangent[j, k]
            pos[j + 1, k] += wb * d * tangent[j, k]


@njit(cache=True, parallel=True)
def step_pbd(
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
    iterations,
    tangent,
    length,
    bend_target,
    pos_prev,
    lam_stretch,
    lam_bend,
    diag,
    upper,
    rhs,
    pos,
    vel,
):  # outputs: scratch (tangent .. rhs); pos, vel (state, in place)
    """XPBD (Macklin, Mueller, Chentanez 2016): predict with gravity and (implicit) drag,
    then per iteration a direct (tridiagonal) solve of the stretch constraints and a
    Gauss-Seidel sweep over the bending constraints from root to tip, with compliances
    L/EA and l_vor/EI; v = (x - x_prev) / h."""
    inv_h2 = 1.0 / (h * h)
    for p in prange(len(partition_strand_offsets) - 1):
        for s in range(partition_strand_offsets[p], partition_strand_offsets[p + 1]):
            a = strand_offsets[s]
            b = strand_offsets[s + 1]
            if curved:
                compute_edges(pos, a, b, tangent, length)
                transport_bend_targets(
                    tangent, bend_rest, root_frame[s], clamped, a, b, bend_target
                )
            for i in range(a, b):
                m = mass[i]
                cd = drag[i]
                den = m + h * (cd + damping[i])
                for k in range(3):
                    pos_prev[i, k] = pos[i, k]
                    if i > a:
                        vel[i, k] = (
                            m * vel[i, k] + h * (m * gravity[k] + cd * air_vel[i, k])
                        ) / den
                        pos[i, k] += h * vel[i, k]
                    else:
                        pos[i, k] = root_pos[s, k]
            for j in range(a, b):
                lam_stretch[j] = 0.0
                lam_bend[j, 0] = 0.0
                lam_bend[j, 1] = 0.0
                lam_bend[j, 2] = 0.0
            first_bend = a if clamped else a + 1
            for _ in range(iterations):
                _solve_stretch_direct(
                    pos, inv_mass, rest_length, stretch_k, inv_h2, a, b, tangent, length,
                    lam_stretch, diag, upper, rhs,
                )  # fmt: skip
                for j in range(a, b - 1):
                    if j >= first_bend and bend_k[j] > 0.0:
                        _project_bend(
                            pos, inv_mass, bend_target, root_frame[s, 0], inv_h2 / bend_k[j],
                            lam_bend, a, j,
                        )  # fmt: skip
            for i in range(a, b):
                for k in range(3):
                    vel[i, k] = (pos[i, k] - pos_prev[i, k]) / h
