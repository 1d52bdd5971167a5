"""Forces: the Numba kernels (one strand as a lane group) against their NumPy twins,
against finite differences of the energy, and their invariants (sum to zero, no net
torque)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.kernels.forces import (
    W_F,
    W_FORCE_ROWS,
    compute_edges,
    lane_bend_gradients,
    lane_bend_targets,
    lane_forces,
    measure_bend_rest,
)
from sim.kernels.lanes import (
    Q_BEND,
    Q_BEND_REST,
    Q_REST,
    Q_ROWS,
    Q_STRETCH,
    W_R,
    X_POS,
    X_ROWS,
    lane_edges,
)
from tests.reference import forces_ref as ref

RTOL = 1e-10  # float64 kernel vs twin


def random_strand(rng: np.random.Generator, n: int = 12) -> np.ndarray:
    steps = rng.normal(size=(n - 1, 3))
    steps /= np.linalg.norm(steps, axis=1, keepdims=True)
    steps = 0.5 * steps + np.array([1.0, 0.0, 0.0])  # bent but not folded
    return np.vstack([np.zeros(3), np.cumsum(0.01 * steps, axis=0)])


def lane_blocks(x: np.ndarray, rest, k, c, clamped: bool):
    """One strand as a lane group of one lane: static rows q, state x, work w, with the
    bending stiffness masked as the solvers mask it (no bending at the tip, nor at a
    spring root)."""
    n = len(x)
    q = np.zeros((Q_ROWS, n))
    q[Q_REST, : n - 1] = rest
    q[Q_STRETCH, : n - 1] = k
    q[Q_BEND] = c
    q[Q_BEND, -1] = 0.0
    if not clamped:
        q[Q_BEND, 0] = 0.0
    xb = np.zeros((X_ROWS, n + 1))
    xb[X_POS : X_POS + 3, :n] = x.T
    return q, xb, np.zeros((W_FORCE_ROWS, n + 1))


def kernel_forces(x, rest, k, c, target, root_dir, clamped):
    """(stretch, bending) forces on every vertex from the lane kernels."""
    n = len(x)
    out = []
    for ks, cs in ((k, np.zeros(n)), (np.zeros(n - 1), c)):
        q, xb, w = lane_blocks(x, rest, ks, cs, clamped)
        lane_edges(q, xb, 1, n, w)
        w[W_R : W_R + 3, :n] = target.T
        lane_bend_gradients(q, w, root_dir[None, :], True, clamped, 0, 1, n)
        lane_forces(q, w, np.zeros(3), 1, n, xb)
        out.append(w[W_F : W_F + 3, :n].T.copy())
    return out[0], out[1]


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("clamped", [False, True])
def test_forces_match_twin_and_energy_gradient(seed: int, clamped: bool) -> None:
    rng = np.random.default_rng(seed)
    x = random_strand(rng)
    n = len(x)
    rest = 0.01 * rng.uniform(0.8, 1.2, n - 1)
    k = rng.uniform(100, 2000, n - 1)
    c = rng.uniform(1e-7, 1e-6, n)
    c[-1] = 0.0
    target = 0.05 * rng.normal(size=(n, 3))
    root_dir = np.array([1.0, 0.2, -0.1])
    root_dir /= np.linalg.norm(root_dir)
    rd = root_dir if clamped else None
    if not clamped:
        target[0] = 0.0
    fs, fb = kernel_forces(x, rest, k, c, target, root_dir, clamped)
    np.testing.assert_allclose(fs, ref.stretch_forces(x, rest, k), rtol=RTOL, atol=1e-14)
    np.testing.assert_allclose(fb, ref.bend_forces(x, c, target, rd), rtol=RTOL, atol=1e-14)
    # F = -grad E
    g_s = ref.numeric_gradient(lambda y: ref.stretch_energy(y, rest, k), x)
    g_b = ref.numeric_gradient(lambda y: ref.bend_energy(y, c, target, rd), x)
    np.testing.assert_allclose(fs, -g_s, rtol=1e-5, atol=1e-9 * np.abs(g_s).max())
    np.testing.assert_allclose(fb, -g_b, rtol=1e-5, atol=1e-7 * np.abs(g_b).max())


@pytest.mark.parametrize("seed", range(5))
def test_internal_forces_sum_to_zero_and_have_no_torque(seed: int) -> None:
    """Without the clamp and with a straight rest shape the energy is invariant under
    translation and rotation: net force and net torque vanish."""
    rng = np.random.default_rng(100 + seed)
    x = random_strand(rng, 20)
    n = len(x)
    rest = np.full(n - 1, 0.011)
    k = np.full(n - 1, 1000.0)
    c = np.full(n, 5e-7)
    target = np.zeros((n, 3))
    fs, fb = kernel_forces(x, rest, k, c, target, np.array([1.0, 0, 0]), False)
    for f in (fs, fb):
        scale = np.abs(f).max()
        assert np.abs(f.sum(axis=0)).max() < 1e-12 * scale * n
        assert np.abs(np.cross(x, f).sum(axis=0)).max() < 1e-12 * scale * n


def test_bend_forces_sum_to_zero_with_rest_curvature() -> None:
    rng = np.random.default_rng(7)
    x = random_strand(rng, 15)
    n = len(x)
    target = 0.1 * rng.normal(size=(n, 3))
    target[0] = 0
    c = np.full(n, 1e-6)
    _, fb = kernel_forces(x, np.full(n - 1, 0.01), np.ones(n - 1), c, target, x[1] - x[0], False)
    assert np.abs(fb.sum(axis=0)).max() < 1e-12 * np.abs(fb).max() * n


def test_bending_is_smooth_at_the_straight_shape() -> None:
    """Energy ~ c/2 psi^2 near straight: the force on a small kink is linear in it."""
    n = 3
    c = np.array([0.0, 1e-6, 0.0])
    forces = []
    for eps in (1e-4, 2e-4):
        x = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, eps, 0]])
        _, fb = kernel_forces(
            x, np.full(2, 0.01), np.ones(2), c, np.zeros((n, 3)), np.array([1.0, 0, 0]), False
        )
        forces.append(fb[2, 1])
    assert forces[0] != 0.0
    assert forces[1] == pytest.approx(2 * forces[0], rel=1e-3)


def test_rest_shape_has_zero_bending_force() -> None:
    """measure_bend_rest then lane_bend_targets reproduce the rest shape's kinks:
    a curly rest shape, rotated rigidly, feels no bending force."""
    rng = np.random.default_rng(3)
    x = random_strand(rng, 16)
    n = len(x)
    frame = np.linalg.qr(rng.normal(size=(3, 3)))[0].T
    frame[0] = (x[1] - x[0]) / np.linalg.norm(x[1] - x[0])
    frame[1] -= frame[1] @ frame[0] * frame[0]
    frame[1] /= np.linalg.norm(frame[1])
    frame[2] = np.cross(frame[0], frame[1])
    tangent = np.zeros((n, 3))
    length = np.zeros(n)
    compute_edges(x, 0, n, tangent, length)
    bend_rest = np.zeros((n, 3))
    measure_bend_rest(tangent, frame, True, 0, n, np.zeros((n, 3)), bend_rest)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    if np.linalg.det(R) < 0:
        R[:, 0] *= -1
    y = x @ R.T + 0.3
    rframe = frame @ R.T
    c = np.full(n, 1e-6)
    c[-1] = 0
    q, xb, w = lane_blocks(y, np.full(n - 1, 0.01), np.ones(n - 1), c, True)
    q[Q_BEND_REST : Q_BEND_REST + 3] = bend_rest.T
    lane_edges(q, xb, 1, n, w)
    lane_bend_targets(q, w, rframe[None], True, 0, 1, n)
    target = w[W_R : W_R + 3, :n].T.copy()
    _, fb = kernel_forces(y, np.full(n - 1, 0.01), np.ones(n - 1), c, target, rframe[0], True)
    assert np.abs(fb).max() < 1e-12
