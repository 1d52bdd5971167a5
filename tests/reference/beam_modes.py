"""Natural frequencies of a clamped-free Euler-Bernoulli beam (accuracy reference).

A uniform beam of bending stiffness EI [N m^2], mass per length mu [kg/m] and
length L [m], clamped at x = 0 and free at x = L, small transverse vibration
w(x, t): EI w'''' + mu w_tt = 0, w(0) = w'(0) = 0, w''(L) = w'''(L) = 0.
Modes w = W(x) cos(omega t) with W'''' = beta^4 W, beta^4 = mu omega^2 / EI,
exist where

    1 + cos(beta L) cosh(beta L) = 0,

so omega_i = (beta_i L)^2 sqrt(EI / (mu L^4)). The roots are
beta_1 L = 1.87510406871..., 4.69409113297..., 7.85475743823..., and approach
(2 i - 1) pi / 2 for large i.

For an ideal hair (EI = 4e-9 N m^2, mu = 5e-6 kg/m, L = 0.2 m) the first
mode is omega_1 = 2.49 rad/s (0.40 Hz). Gravity is not part of this model.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

__all__ = ["cantilever_beta_l", "cantilever_frequencies"]


def _characteristic(beta_l: float) -> float:
    # (1 + cos b cosh b) / cosh b: the same roots, but O(1) instead of growing like e^b.
    return np.cos(beta_l) + 1.0 / np.cosh(beta_l)


def cantilever_beta_l(count: int = 3) -> np.ndarray:
    """First `count` roots beta_i L of 1 + cos(beta L) cosh(beta L) = 0, shape (count,).

    Root i lies in ((i - 1) pi, i pi): there cos + sech changes sign once
    (it is monotone where it can vanish), so brentq needs no guess.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    return np.array(
        [
            brentq(_characteristic, (i - 1) * np.pi, i * np.pi, xtol=1e-15, rtol=1e-15)
            for i in range(1, count + 1)
        ]
    )


def cantilever_frequencies(EI: float, mu: float, L: float, count: int = 3) -> np.ndarray:
    """Angular natural frequencies of a clamped-free beam [rad/s], shape (count,).

    Args:
        EI: bending stiffness [N m^2], > 0.
        mu: mass per length [kg/m], > 0.
        L: length [m], > 0.
        count: number of modes, lowest first.

    Returns:
        omega_i = (beta_i L)^2 sqrt(EI / (mu L^4)) [rad/s] (divide by 2 pi for Hz).
    """
    for name, value in (("EI", EI), ("mu", mu), ("L", L)):
        if not value > 0.0:
            raise ValueError(f"{name} must be > 0, got {value}")
    return cantilever_beta_l(count) ** 2 * np.sqrt(EI / (mu * L**4))
