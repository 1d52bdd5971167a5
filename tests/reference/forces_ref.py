"""NumPy twins of sim.kernels.forces: energies and forces of one strand, written
independently (vectorised, float64) for seeded comparisons and finite differences."""

from __future__ import annotations

import numpy as np


def tangents(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = np.diff(x, axis=0)
    l = np.linalg.norm(e, axis=1)
    return e / l[:, None], l


def stretch_energy(x: np.ndarray, rest: np.ndarray, k: np.ndarray) -> float:
    """sum k_j/2 (l_j - L_j)^2 over the strand's segments (rest, k: one per segment)."""
    _, l = tangents(x)
    return float(np.sum(0.5 * k * (l - rest) ** 2))


def bend_energy(
    x: np.ndarray, c: np.ndarray, target: np.ndarray, root_dir: np.ndarray | None
) -> float:
    """sum c_i/2 psi_i^2 with 2 sin(psi_i / 2) = |t_i - t_{i-1} - r_i|; with root_dir the clamp term at vertex 0 uses
    t_{-1} = root_dir. c, target: per vertex (the last vertex has no term)."""
    t, _ = tangents(x)
    prev = np.vstack([root_dir[None, :] if root_dir is not None else t[:1] * np.nan, t[:-1]])
    d = t - prev - target[: len(t)]
    psi = 2 * np.arcsin(np.minimum(0.5 * np.linalg.norm(d, axis=1), 1.0))
    terms = 0.5 * c[: len(t)] * psi**2
    if root_dir is None:
        terms[0] = 0.0
    return float(np.sum(terms))


def stretch_forces(x: np.ndarray, rest: np.ndarray, k: np.ndarray) -> np.ndarray:
    t, l = tangents(x)
    f = np.zeros_like(x)
    fs = (k * (l - rest))[:, None] * t
    f[:-1] += fs
    f[1:] -= fs
    return f


def bend_forces(
    x: np.ndarray, c: np.ndarray, target: np.ndarray, root_dir: np.ndarray | None
) -> np.ndarray:
    t, l = tangents(x)
    n = len(x)
    f = np.zeros_like(x)
    eye = np.eye(3)
    for i in range(n - 1):
        if i == 0 and root_dir is None:
            continue
        prev = root_dir if i == 0 else t[i - 1]
        d = t[i] - prev - target[i]
        psi = 2 * np.arcsin(min(0.5 * np.linalg.norm(d), 1.0))
        g = c[i] * (psi / np.sin(psi) if psi > 0 else 1.0) * d
        B = (eye - np.outer(t[i], t[i])) / l[i]
        f[i + 1] -= B @ g
        f[i] += B @ g
        if i > 0:
            A = (eye - np.outer(t[i - 1], t[i - 1])) / l[i - 1]
            f[i - 1] -= A @ g
            f[i] += A @ g
    return f


def numeric_gradient(energy, x: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """Central differences of a scalar energy(x) over every coordinate."""
    g = np.zeros_like(x)
    for i in range(x.shape[0]):
        for k in range(3):
            xp = x.copy()
            xm = x.copy()
            xp[i, k] += eps
            xm[i, k] -= eps
            g[i, k] = (energy(xp) - energy(xm)) / (2 * eps)
    return g
