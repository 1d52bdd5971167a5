"""Static planar elastica of a cantilever sagging under its own weight (accuracy reference).

An inextensible rod of length L, bending stiffness EI [N m^2] and weight per
length w = mu g [N/m] is clamped at the origin with its tangent along +x;
gravity acts along -z. theta(s) is the tangent's angle from +x, positive
counter-clockwise in the x-z plane (from +x towards +z), s the arc length.

Derivation (Kirchhoff rod, planar). Let n(s), m(s) be the force and the
moment that the part beyond s exerts on the part before it. Equilibrium of a
piece ds: n' + f = 0 with f = (0, -w), and m' + t x n = 0 with the tangent
t = (cos theta, sin theta) and the 2-D cross product a x b = a_x b_z - a_z b_x.
The free tip carries nothing, n(L) = 0, so n(s) = (0, -w (L - s)): the
overhang's weight pulls down. Then t x n = -w (L - s) cos theta, and with
the constitutive law m = EI theta':

    EI theta''(s) = + w (L - s) cos theta(s),   theta(0) = 0,  theta'(L) = 0.

(The sign is +: near the root theta'' > 0 and theta'(L) = 0 give theta' < 0,
so the rod bends down. The opposite sign would bend it up.) In units of L
(s -> s/L) with Gamma = w L^3 / EI:

    theta'' = Gamma (1 - s) cos theta,   x' = cos theta,   z' = sin theta.

Small Gamma: theta = -Gamma (1 - (1 - s)^3) / 6, so z_tip = -Gamma / 8 (the
Euler-Bernoulli tip deflection w L^4 / (8 EI)) and x_tip = 1 - Gamma^2 / 112.

Method: `scipy.integrate.solve_bvp` with tol 1e-10 on the system above,
with x and z integrated as two more unknowns (so the tip comes from the same
collocation), by continuation in Gamma (steps of at most x2) from
min(Gamma, 1) with the linear solution as first guess. For Gamma < 1 the
unknowns are scaled by Gamma (theta = Gamma psi) so that the residual
tolerance stays relative. `tip_by_shooting` is an independent check
(solve_ivp + brentq on theta'(1) = 0, refined by two-sided shooting); it is
tested for Gamma <= 1000 (beyond, single shooting is too ill-conditioned to
seed it).

Tip positions, in units of L (BVP and shooting agree to about 1e-13):

    Gamma      x_tip / L          z_tip / L
    1          0.991246395347     -0.123471401983
    10         0.656353761239     -0.700199715514
    100        0.159223382628     -0.937523935396
    1000       0.045986454757     -0.981141269269
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.integrate import solve_bvp, solve_ivp
from scipy.optimize import brentq
from scipy.optimize import root as root_solve

__all__ = [
    "BVP_TOL",
    "cantilever_elastica",
    "cantilever_tip",
    "elastica_residual",
    "tip_by_shooting",
]

BVP_TOL = 1e-10
"""solve_bvp's tolerance on the relative collocation residual (and boundary conditions)."""
_CONTINUATION_RATIO = 2.0  # largest Gamma step factor between continuation solves
_CONTINUATION_TOL = 1e-6  # the intermediate solves only seed the next one
_MAX_NODES = 200_000


def _system(gamma: float, c: float):
    """Right-hand side and Jacobians of y = (psi, psi', x, zeta), theta = c psi, z = c zeta."""
    a = gamma / c

    def fun(s: np.ndarray, y: np.ndarray) -> np.ndarray:
        theta = c * y[0]
        return np.vstack((y[1], a * (1.0 - s) * np.cos(theta), np.cos(theta), np.sin(theta) / c))

    def fun_jac(s: np.ndarray, y: np.ndarray) -> np.ndarray:
        theta = c * y[0]
        jac = np.zeros((4, 4, s.shape[0]))
        jac[0, 1] = 1.0
        jac[1, 0] = -gamma * (1.0 - s) * np.sin(theta)
        jac[2, 0] = -c * np.sin(theta)
        jac[3, 0] = np.cos(theta)
        return jac

    return fun, fun_jac


def _bc(ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
    return np.array([ya[0], yb[1], ya[2], ya[3]])


def _bc_jac(ya: np.ndarray, yb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dya = np.zeros((4, 4))
    dyb = np.zeros((4, 4))
    dya[0, 0] = dya[2, 2] = dya[3, 3] = 1.0
    dyb[1, 1] = 1.0
    return dya, dyb


def _solve(gamma: float, c: float, s: np.ndarray, y: np.ndarray, tol: float):
    fun, fun_jac = _system(gamma, c)
    sol = solve_bvp(
        fun,
        _bc,
        s,
        y,
        fun_jac=fun_jac,
        bc_jac=_bc_jac,
        tol=tol,
        bc_tol=tol,
        max_nodes=_MAX_NODES,
    )
    if not sol.success:
        raise RuntimeError(f"solve_bvp failed for Gamma={gamma}: {sol.message}")
    return sol


@lru_cache(maxsize=64)
def _bvp(gamma: float):
    """(solve_bvp result, scale c): theta = c * sol.sol(s)[0], z = c * sol.sol(s)[3]."""
    if not gamma > 0.0 or not np.isfinite(gamma):
        raise ValueError(f"gamma = w L^3 / EI must be finite and > 0, got {gamma}")
    c = min(gamma, 1.0)
    # First guess: the linear (small-deflection) solution at Gamma = c, in scaled units.
    s = np.linspace(0.0, 1.0, 41)
    psi = -(1.0 - (1.0 - s) ** 3) / 6.0
    dpsi = -((1.0 - s) ** 2) / 2.0
    zeta = np.concatenate(([0.0], np.cumsum(np.sin(c * psi[1:])) * (s[1] - s[0]))) / c
    y = np.vstack((psi, dpsi, s, zeta))  # rough in x and z: the solver refines them
    steps = max(1, int(np.ceil(np.log(gamma / c) / np.log(_CONTINUATION_RATIO))))
    schedule = np.geomspace(c, gamma, steps + 1)
    schedule[-1] = gamma
    for g in schedule[:-1]:
        step = _solve(float(g), c, s, y, _CONTINUATION_TOL)
        s, y = step.x, step.y
    sol = _solve(gamma, c, s, y, BVP_TOL)
    return sol, c


def cantilever_elastica(
    gamma: float, n: int = 2001
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Shape of the self-weight cantilever, in units of L.

    Args:
        gamma: w L^3 / EI (weight per length w [N/m], length L [m], EI [N m^2]), > 0.
        n: number of samples, uniform in arc length.

    Returns:
        s, x, z, theta, each shape (n,): arc length s/L in [0, 1], position
        x/L and z/L (z < 0: the rod sags), tangent angle theta [rad] from +x
        (counter-clockwise in x-z, so negative). Multiply s, x, z by L for
        metres.
    """
    sol, c = _bvp(float(gamma))
    s = np.linspace(0.0, 1.0, n)
    y = sol.sol(s)
    return s, y[2], c * y[3], c * y[0]


def cantilever_tip(gamma: float) -> tuple[float, float]:
    """Tip position (x_tip/L, z_tip/L) of the self-weight cantilever, Gamma = w L^3 / EI."""
    sol, c = _bvp(float(gamma))
    y = sol.y[:, -1]
    return float(y[2]), float(c * y[3])


def elastica_residual(gamma: float, n: int = 2001) -> float:
    """Largest |theta'' - Gamma (1 - s) cos theta| / Gamma of the solver's C1 interpolant.

    Evaluated at n points from the interpolant's own derivative (theta'' is
    the derivative of the interpolated theta'), i.e. the ODE residual of the
    returned solution, relative to the load scale Gamma.
    """
    sol, c = _bvp(float(gamma))
    s = np.linspace(0.0, 1.0, n)
    y = sol.sol(s)
    dy = sol.sol(s, 1)
    theta = c * y[0]
    residual = c * dy[1] - gamma * (1.0 - s) * np.cos(theta)
    return float(np.max(np.abs(residual)) / gamma)


def _shoot(gamma: float, y0: list[float], span: tuple[float, float], events=None):
    def rhs(s: float, y: np.ndarray) -> list[float]:
        return [y[1], gamma * (1.0 - s) * np.cos(y[0]), np.cos(y[0]), np.sin(y[0])]

    return solve_ivp(
        rhs, span, y0, method="DOP853", rtol=_SHOOT_TOL, atol=_SHOOT_TOL, events=events
    )


def _turns_up(s: float, y: np.ndarray) -> float:
    return y[1]  # theta' crosses 0 upwards: the root curvature was too weak


def _overturns(s: float, y: np.ndarray) -> float:
    return y[0] + np.pi / 2.0  # the tangent passes straight down: too strong


_turns_up.terminal = True  # type: ignore[attr-defined]
_turns_up.direction = 1.0  # type: ignore[attr-defined]
_overturns.terminal = True  # type: ignore[attr-defined]
_overturns.direction = -1.0  # type: ignore[attr-defined]
_SHOOT_TOL = 1e-13


def tip_by_shooting(gamma: float, *, match_at: float = 0.4) -> tuple[float, float, float]:
    """Independent check of the BVP: shooting with solve_ivp and brentq.

    1. Single shooting on the root curvature kappa0 = theta'(0): integrate
       theta'' = Gamma (1 - s) cos theta from the clamp (DOP853, rtol 1e-13)
       and solve theta'(1; kappa0) = 0 with brentq. theta'(1) has several
       roots for large Gamma (equilibria that curl around); the physical one
       is where theta stays in (-pi/2, 0] with theta' < 0. Before either
       event, d theta / d kappa0 > 0 along the whole trajectory (the
       variational equation has -sin theta > 0 there), so "theta' turns up
       first" holds exactly for kappa0 above the physical root: bisection on
       that event brackets it, and brentq finishes inside the bracket.
    2. Single shooting is ill-conditioned for large Gamma: the hanging rod is
       the unstable equilibrium of theta'' = Gamma (1 - s) cos theta, so an
       error grows like exp(int sqrt(Gamma (1 - s)) ds) ~ exp(21) at
       Gamma = 1000 and leaves ~3e-8 in x_tip. The result is refined by
       shooting from both ends, from the clamp with kappa0 and from the tip
       with theta(1) (theta'(1) = 0), matching theta and theta' at
       s = match_at (scipy.optimize.root from the single-shooting values),
       which splits the growth between the two halves.

    Returns:
        (x_tip, z_tip, theta'(0)) in units of L (curvature in 1/L).
    """
    gamma = float(gamma)

    def turns_up(kappa0: float) -> bool:
        sol = _shoot(gamma, [0.0, kappa0, 0.0, 0.0], (0.0, 1.0), [_turns_up, _overturns])
        return sol.t_events[0].size > 0

    def tip_curvature(kappa0: float) -> float:
        return float(_shoot(gamma, [0.0, kappa0, 0.0, 0.0], (0.0, 1.0)).y[1, -1])

    hi, lo = 0.0, -np.sqrt(gamma)
    while turns_up(lo):
        hi, lo = lo, 2.0 * lo
    while hi - lo > 1e-6 * abs(lo) or not tip_curvature(lo) < 0.0 < tip_curvature(hi):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if turns_up(mid):
            hi = mid
        else:
            lo = mid
    kappa0 = brentq(tip_curvature, lo, hi, xtol=1e-15, rtol=1e-15, maxiter=500)
    theta_tip = float(_shoot(gamma, [0.0, kappa0, 0.0, 0.0], (0.0, 1.0)).y[0, -1])

    def halves(unknowns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        root = _shoot(gamma, [0.0, unknowns[0], 0.0, 0.0], (0.0, match_at)).y[:, -1]
        tip = _shoot(gamma, [unknowns[1], 0.0, 0.0, 0.0], (1.0, match_at)).y[:, -1]
        return root, tip

    def mismatch(unknowns: np.ndarray) -> np.ndarray:
        root, tip = halves(unknowns)
        return root[:2] - tip[:2]

    refined = root_solve(mismatch, [kappa0, theta_tip], method="hybr", tol=1e-14)
    # hybr may stop at "no further improvement" at machine precision: judge the mismatch.
    if np.max(np.abs(mismatch(refined.x))) > 1e-10 * max(1.0, abs(kappa0)):
        raise RuntimeError(f"two-sided shooting failed for Gamma={gamma}: {refined.message}")
    root, tip = halves(refined.x)
    # The tip half starts at x = z = 0 at s = 1: its end values are -(x(1) - x(match_at)).
    return float(root[2] - tip[2]), float(root[3] - tip[3]), float(refined.x[0])
