"""The banded implicit step against a dense NumPy solve of the same linear system."""

from __future__ import annotations

import numpy as np
import pytest

from sim.kernels.constraints import place_roots
from sim.kernels.implicit import BAND, banded_cholesky_solve
from sim.scene import parse_scene
from sim.simulation import Simulation
from tests.reference import forces_ref as ref
from tests.reference.implicit_ref import implicit_step, stiffness


def test_banded_cholesky_matches_dense_solve() -> None:
    rng = np.random.default_rng(1)
    n = 30
    M = np.zeros((n, n))
    for d in range(BAND + 1):
        v = rng.normal(size=n - d)
        M += np.diag(v, -d) + (np.diag(v, d) if d else 0)
    A = M @ M.T + n * np.eye(n)  # SPD; bandwidth 2 * BAND after the product: truncate
    A = np.where(np.abs(np.subtract.outer(np.arange(n), np.arange(n))) <= BAND, A, 0.0)
    A += np.eye(n) * np.abs(A).sum(axis=1).max()  # keep it positive definite
    band = np.zeros((n, BAND + 1))
    for r in range(n):
        for d in range(min(r, BAND) + 1):
            band[r, d] = A[r, r - d]
    b = rng.normal(size=n)
    x = b.copy()
    assert banded_cholesky_solve(band, x, n)
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-12, atol=1e-12)


def test_banded_cholesky_reports_indefinite() -> None:
    band = np.zeros((3, BAND + 1))
    band[:, 0] = [1.0, -1.0, 1.0]
    assert not banded_cholesky_solve(band, np.ones(3), 3)


@pytest.mark.parametrize("root", ["clamped", "spring"])
@pytest.mark.parametrize("seed", range(3))
def test_implicit_step_matches_dense_twin(root: str, seed: int) -> None:
    doc = {
        "simulation": {"integrator": "implicit", "dt": 0.01, "dtype": "float64",
                       "length_tolerance": 0.0, "gravity": [0.0, 0.0, -9.81]},
        "hair": {"preset": "wisp", "length": 0.2, "segments": 7, "root": root, "drag": 0.0},
        "base": {"kind": "explicit", "roots": [[0, 0, 0]], "directions": [[1, 0, 0]]},
    }  # fmt: skip
    sim = Simulation(parse_scene(doc))
    m = sim.model
    rng = np.random.default_rng(seed)
    sim.state.vertex_pos[1:] += 0.01 * rng.normal(size=(7, 3))
    sim.state.vertex_vel[1:] += 0.1 * rng.normal(size=(7, 3))
    # the base moves a little during the step: the root is kinematic
    place_roots(m.strand_root_local, m.strand_frame_local, np.eye(3), np.array([0.0, 0.001, 0.0]),
                sim.root_pos, sim.root_frame)  # fmt: skip
    x, v, h = sim.state.vertex_pos.copy(), sim.state.vertex_vel.copy(), 0.01
    rd = sim.root_frame[0, 0] if root == "clamped" else None
    rest, k, c = m.segment_rest_length[:-1], m.segment_stretch_k[:-1], m.vertex_bend_k
    f = ref.stretch_forces(x, rest, k) + ref.bend_forces(x, c, np.zeros((8, 3)), rd)
    f += m.vertex_mass[:, None] * sim.control.gravity - m.vertex_damping[:, None] * v
    K = stiffness(x, rest, k, c, rd)
    x_ref, v_ref = implicit_step(x, v, (sim.root_pos[0] - x[0]) / h, m.vertex_mass,
                                 m.vertex_damping, f, K, h)  # fmt: skip
    from sim.solvers import StepInputs

    sim.solver.step(sim.state, StepInputs(sim.control.gravity, sim.air_vel, sim.root_pos,
                                          sim.root_frame), h)  # fmt: skip
    np.testing.assert_allclose(sim.state.vertex_vel, v_ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sim.state.vertex_pos, x_ref, rtol=1e-8, atol=1e-10)
