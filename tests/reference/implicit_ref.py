"""Dense NumPy twin of one linearly implicit Euler step of a single strand."""

from __future__ import annotations

import numpy as np

from tests.reference import forces_ref as ref


def stiffness(x, rest, k, c, root_dir):
    """K = -df/dx as used by the implicit solver: PSD stretch blocks and the bending
    Gauss-Newton term c J^T J. Dense (3n, 3n) over every vertex, root included."""
    n = len(x)
    t, l = ref.tangents(x)
    K = np.zeros((3 * n, 3 * n))
    eye = np.eye(3)
    for j in range(n - 1):
        g = max(0.0, 1 - rest[j] / l[j])
        S = k[j] * (np.outer(t[j], t[j]) + g * (eye - np.outer(t[j], t[j])))
        for p, q, sign in ((j, j, 1), (j + 1, j + 1, 1), (j, j + 1, -1), (j + 1, j, -1)):
            K[3 * p : 3 * p + 3, 3 * q : 3 * q + 3] += sign * S
    for i in range(n - 1):
        if c[i] == 0 or (i == 0 and root_dir is None):
            continue
        J = np.zeros((3, 3 * n))
        B = (eye - np.outer(t[i], t[i])) / l[i]
        J[:, 3 * (i + 1) : 3 * (i + 2)] += B
        J[:, 3 * i : 3 * i + 3] -= B
        if i > 0:
            A = (eye - np.outer(t[i - 1], t[i - 1])) / l[i - 1]
            J[:, 3 * (i - 1) : 3 * i] += A
            J[:, 3 * i : 3 * i + 3] -= A
        prev = root_dir if i == 0 else t[i - 1]
        psi = 2 * np.arcsin(min(0.5 * np.linalg.norm(t[i] - prev), 1.0))
        K += c[i] * (psi / np.sin(psi) if psi > 0 else 1.0) * J.T @ J
    return K


def implicit_step(x, v, v_root_next, mass, damp, force, K, h):
    """(M + h C + h^2 K) dv = h f - h^2 K v~ over the free vertices 1..n-1."""
    n = len(x)
    vt = v.copy()
    vt[0] = v_root_next
    rhs = h * force.reshape(-1) - h * h * K @ vt.reshape(-1)
    A = h * h * K + np.diag(np.repeat(mass + h * damp, 3))
    free = slice(3, 3 * n)
    dv = np.linalg.solve(A[free, free], rhs[free])
    v_new = vt.copy()
    v_new[1:] += dv.reshape(-1, 3)
    return x + h * v_new, v_new


def project_stretch(x_start, x, v, inv_mass, rest, h, iterations):
    """The step's stretch projection: Newton steps of |e_j| = max(t_j . e_j, rest_j / 2)
    (t_j the tangents at x_start, the targets fixed from the stepped x), each a dense
    mass-weighted solve (J W J^T) dlam = -C, dx = W J^T dlam; then v += (x' - x) / h."""
    n = len(x)
    t0, _ = ref.tangents(x_start)
    e = np.diff(x, axis=0)
    target = np.maximum(np.einsum("ij,ij->i", t0, e), 0.5 * rest)
    W = np.diag(np.repeat(inv_mass, 3))
    y = x.copy()
    for _ in range(iterations):
        t, length = ref.tangents(y)
        J = np.zeros((n - 1, 3 * n))
        for j in range(n - 1):
            J[j, 3 * j : 3 * j + 3] = -t[j]
            J[j, 3 * j + 3 : 3 * j + 6] = t[j]
        dlam = np.linalg.solve(J @ W @ J.T, -(length - target))
        y = y + (W @ J.T @ dlam).reshape(-1, 3)
    return y, v + (y - x) / h


def bdf2_step(x_prev, v_prev, x, v, root_next, mass, damp, elastic, K, h):
    """One linearised BDF2 step from (x, v) with the state one step before (x_prev,
    v_prev): x+ = xh + b v+, (M + b C + b^2 K) (v+ - vh) = b f(x, vh) - b^2 K v~ over the
    free vertices, with xh = (4 x - x_prev) / 3, vh = (4 v - v_prev) / 3, b = 2 h / 3,
    v~ = vh + (xh - x) / b (the root's: (root_next - x) / b), f = elastic + gravity
    - C vh (elastic: the position-dependent forces at x, gravity included; damp: C's
    diagonal per vertex, kg/s)."""
    n = len(x)
    xh, vh, b = (4 * x - x_prev) / 3, (4 * v - v_prev) / 3, 2 * h / 3
    force = elastic - damp[:, None] * vh
    vt = vh + (xh - x) / b
    vt[0] = (root_next - x[0]) / b
    rhs = b * force.reshape(-1) - b * b * K @ vt.reshape(-1)
    A = b * b * K + np.diag(np.repeat(mass + b * damp, 3))
    free = slice(3, 3 * n)
    v_new = vh.copy()
    v_new[1:] += np.linalg.solve(A[free, free], rhs[free]).reshape(-1, 3)
    v_new[0] = (root_next - xh[0]) / b
    return xh + b * v_new, v_new, b
