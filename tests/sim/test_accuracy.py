"""Accuracy against references nobody tuned: the elastica, the Euler-Bernoulli beam, and
the integrators' temporal orders. docs/ACCURACY.md has the full study
(`hairsim bench accuracy`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.scene import parse_scene
from sim.simulation import Simulation
from tests.reference.beam_modes import cantilever_beta_l, cantilever_frequencies
from tests.reference.elastica import cantilever_tip

L, EI, MU = 0.2, 4e-9, 5e-6  # one real human hair


def cantilever(gamma: float, segments: int, integrator: str = "implicit", **sim) -> Simulation:
    g = gamma * EI / (MU * L**3)
    doc = {
        "simulation": {"integrator": integrator, "dt": 2e-3, "dtype": "float64",
                       "length_tolerance": 0.0, "gravity": [0.0, 0.0, -g], **sim},
        "hair": {"length": L, "segments": segments, "mass_per_length": MU, "bend_stiffness": EI,
                 "stretch_stiffness": 1e4, "damping": 5.0, "drag": 0.0},
        "base": {"kind": "explicit", "roots": [[0, 0, 0]], "directions": [[1, 0, 0]]},
    }  # fmt: skip
    return Simulation(parse_scene(doc))


def tip_error(
    gamma: float, segments: int, integrator: str = "implicit", settle: float = 16.0, **sim
) -> float:
    s = cantilever(gamma, segments, integrator, **sim)
    s.advance(round(settle / s.spec.simulation.dt))  # settled: the first mode decays as e^(-2.5 t)
    assert s.measure()["max_speed"] < 1e-6
    ref = np.array(cantilever_tip(gamma)) * L
    return float(np.linalg.norm(s.state.vertex_pos[-1, [0, 2]] - ref) / L)


@pytest.mark.parametrize(("gamma", "bound"), [(1, 2e-3), (10, 2e-3), (100, 2e-3), (1000, 5e-3)])
def test_cantilever_tip_within_target_at_32_segments(gamma: float, bound: float) -> None:
    assert tip_error(gamma, 32) <= bound


# pbd at its defaults (2 Newton iterations, each a direct solve of the whole strand) on
# #20's cantilever: real hair's mass (6.535e-6 kg/m), EA 13 N, damping 15 /s, dt 1 ms.
# Overdamped, its slow mode decays as e^(-omega^2 t / 15): 6 s leaves Gamma <= 10 short
# of rest, so it settles for 60 s. Its rest is the implicit one's, the rod's own
# discretisation (docs/ACCURACY.md, "pbd's direct solve").
@pytest.mark.parametrize(
    ("gamma", "bound", "implicit"),
    [(1, 5e-3, 1.2e-4), (10, 5e-3, 5.65e-4), (100, 5e-3, 1.508e-3), (1000, 1e-2, 4.81e-3)],
)  # fmt: skip
def test_pbd_cantilever_tip_within_target_at_its_defaults(
    gamma: float, bound: float, implicit: float
) -> None:
    g = gamma * EI / (6.535e-6 * L**3)
    doc = {
        "simulation": {"integrator": "pbd", "dt": 1e-3, "gravity": [0.0, 0.0, -g]},
        "hair": {"length": L, "segments": 32, "mass_per_length": 6.535e-6, "bend_stiffness": EI,
                 "stretch_stiffness": 13.0, "damping": 15.0, "drag": 0.0},
        "base": {"kind": "explicit", "roots": [[0, 0, 0]], "directions": [[1, 0, 0]]},
    }  # fmt: skip
    s = Simulation(parse_scene(doc))
    assert s.solver.iterations == 2
    s.advance(60_000)
    assert s.measure()["max_speed"] < 1e-6
    ref = np.array(cantilever_tip(gamma)) * L
    err = float(np.linalg.norm(s.state.vertex_pos[-1, [0, 2]] - ref) / L)
    assert err <= bound
    assert err == pytest.approx(implicit, rel=0.05, abs=2e-5)


def test_cantilever_converges_at_second_order() -> None:
    errors = [tip_error(100, n) for n in (16, 32, 64)]
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(abs(p - 2.0) < 0.3 for p in orders), (errors, orders)


def test_first_bending_mode_within_one_percent() -> None:
    """Small-amplitude first mode of a clamped-free rod: omega_1 = 1.8751^2 sqrt(EI/(mu L^4))."""
    n = 32
    doc = {
        "simulation": {"integrator": "implicit", "dt": 2e-3, "dtype": "float64",
                       "length_tolerance": 0.0, "gravity": [0.0, 0.0, 0.0]},
        "hair": {"length": L, "segments": n, "mass_per_length": MU, "bend_stiffness": EI,
                 "stretch_stiffness": 0.05, "damping": 0.0, "drag": 0.0},
        "base": {"kind": "explicit", "roots": [[0, 0, 0]], "directions": [[1, 0, 0]]},
    }  # fmt: skip
    sim = Simulation(parse_scene(doc))
    bl = float(cantilever_beta_l(1)[0])
    b = bl / L
    s = np.linspace(0, L, n + 1)
    sig = (math.cosh(bl) + math.cos(bl)) / (math.sinh(bl) + math.sin(bl))
    shape = np.cosh(b * s) - np.cos(b * s) - sig * (np.sinh(b * s) - np.sin(b * s))
    sim.state.vertex_pos[:, 2] = 1e-3 * L * shape / shape[-1]
    omega = float(cantilever_frequencies(EI, MU, L, 1)[0])
    steps = int(2.3 * 2 * math.pi / omega / 2e-3)
    z = np.empty(steps)
    for k in range(steps):
        sim.advance(1)
        z[k] = sim.state.vertex_pos[-1, 2]
    down = np.flatnonzero((z[:-1] > 0) & (z[1:] <= 0))
    t = (down + z[down] / (z[down] - z[down + 1]) + 1) * 2e-3
    assert len(t) >= 2
    measured = 2 * math.pi / float(np.mean(np.diff(t)))
    assert measured == pytest.approx(omega, rel=1e-2)


def released_tip(
    integrator: str,
    dt: float,
    T: float = 0.1,
    preset: str = "wisp",
    segments: int = 16,
    order: int = 1,
) -> np.ndarray:
    """A strand (default: a soft wisp of 16 segments) released from horizontal, clamped,
    undamped, after T seconds (order: implicit's, 2 for BDF2)."""
    doc = {
        "simulation": {"integrator": integrator, "dt": dt, "dtype": "float64",
                       "length_tolerance": 0.0, "order": order},
        "hair": {"preset": preset, "length": 0.2, "segments": segments, "damping": 0.0,
                 "drag": 0.0},
        "base": {"kind": "explicit", "roots": [[0, 0, 0]], "directions": [[1, 0, 0]]},
    }  # fmt: skip
    sim = Simulation(parse_scene(doc))
    sim.advance(round(T / dt))
    return sim.state.vertex_pos.copy()


@pytest.mark.parametrize(
    ("integrator", "scheme", "dt", "order"),
    [("explicit", 1, 2e-5, 1.0), ("implicit", 1, 4e-4, 1.0), ("implicit", 2, 4e-4, 2.0),
     ("pbd", 1, 4e-4, 1.0)],
)  # fmt: skip
def test_temporal_order(integrator: str, scheme: int, dt: float, order: float) -> None:
    """Differences between successive halvings of dt shrink as dt^order (scheme: the
    implicit order, 2 for BDF2; measured 1.96)."""
    x = [released_tip(integrator, dt / 2**k, order=scheme) for k in range(3)]
    d1 = np.abs(x[0] - x[1]).max()
    d2 = np.abs(x[1] - x[2]).max()
    assert math.log2(d1 / d2) == pytest.approx(order, abs=0.2)


def test_implicit_follows_released_hair() -> None:
    """One real human hair (32 segments, EI 4e-9 N m^2, EA 13 N: nearly inextensible, its
    tip whips round) under the implicit step's stretch projection: without it one
    linearised step lengthens each turning segment and the stiff spring's recoil drains
    the swing (0.51 of L at 1/240 s, 0.45 at 1/960 s); with it the error is first order
    and small."""

    def hair(integrator: str, dt: float) -> np.ndarray:
        return released_tip(integrator, dt, T=0.2, preset="human", segments=32)

    ref = hair("explicit", 2.5e-6)
    err = [np.linalg.norm(hair("implicit", dt) - ref, axis=1).max() / 0.2
           for dt in (1 / 240, 1 / 960)]  # fmt: skip
    assert err[0] < 0.05 and err[1] < 0.015
    assert math.log(err[0] / err[1], 4) == pytest.approx(1.0, abs=0.2)


def test_bdf2_follows_released_hair_at_second_order() -> None:
    """The same hair with BDF2 (order 2): the same solve a step, five times closer at
    1/240 s (measured 0.0072 of L against backward Euler's 0.036) and converging at second
    order (measured 1.88 from 1/240 to 1/960 s)."""

    def hair(integrator: str, dt: float, order: int = 2) -> np.ndarray:
        return released_tip(integrator, dt, T=0.2, preset="human", segments=32, order=order)

    ref = hair("explicit", 2.5e-6, order=1)
    err = [np.linalg.norm(hair("implicit", dt) - ref, axis=1).max() / 0.2
           for dt in (1 / 240, 1 / 960)]  # fmt: skip
    assert err[0] < 0.01 and err[1] < 1e-3
    assert math.log(err[0] / err[1], 4) == pytest.approx(2.0, abs=0.2)


@pytest.mark.parametrize(("order", "steps"), [(1, 16), (1, 1), (2, 1)])
def test_float32_runs_its_steps_in_float64(order: int, steps: int) -> None:
    """float32 state, float64 lanes: a 0.2 m float32 position is rounded to ~1e-8 m, more
    than the stretch a hair's weight gives a segment, so lengths from float32 positions
    carry a tension of rounding noise and the stiff spring's transverse term with it
    (0.019 of L off at 1/960 s against 0.011 in float64 when the steps ran in float32).
    Within a call the steps run on float64 copies, and between calls the solver keeps the
    positions' float64 copy: the released hair at 16 steps or 1 step a 60 Hz frame stays
    within 2e-3 of L of the float64 run (measured: 4.6e-8 at 16 steps; at 1, 4.7e-4 for
    backward Euler and 1.0e-3 for BDF2, where the float32 velocities and parameters
    remain; without the copy 1.9e-4 at 16 steps and 0.070 and 0.069 at 1)."""

    def hair(dtype: str) -> np.ndarray:
        doc = {
            "simulation": {"integrator": "implicit", "order": order, "dt": 1 / (60 * steps),
                           "dtype": dtype, "length_tolerance": 0.0},
            "hair": {"preset": "human", "length": 0.2, "segments": 32, "damping": 0.0,
                     "drag": 0.0},
            "base": {"kind": "explicit", "roots": [[0, 0, 0]], "directions": [[1, 0, 0]]},
        }  # fmt: skip
        sim = Simulation(parse_scene(doc))
        for _ in range(12):  # 0.2 s in 60 Hz frames, stored in `dtype` between them
            sim.advance(steps)
        assert sim.state.vertex_pos.dtype == np.dtype(dtype)
        return sim.state.vertex_pos.astype(np.float64)

    gap = np.linalg.norm(hair("float32") - hair("float64"), axis=1).max() / 0.2
    assert gap < 2e-3, gap
