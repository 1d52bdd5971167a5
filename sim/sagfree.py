"""Sag-free rest: the rest kinks and lengths that make a groom's authored shape a static
equilibrium under gravity and its contacts with the base (after Hsu, Wang, Pan, Gao,
Yuksel & Wu, "Sag-Free Initialization for Strand-Based Hybrid Hair Simulation", 2023).

At the authored positions x*, each free vertex must balance its weight:

    sum_i -c_i J_i^T delta_i + sum_j T_j (t_j at j, -t_j at j + 1) + lambda_k n_k = -m g

with delta_i = d_i - r_i the bend a vertex is left holding (d_i = t_i - t_{i-1} the
authored kink, r_i the rest kink: E_i = c_i / 2 |d_i - r_i|^2, sim.kernels.forces),
T_j = k_j (l_j - L_j) the tension a shorter rest length L_j gives, and lambda_k >= 0 the
push of the base's surface on a vertex that touches it (normal n_k). The equations are
linear in (delta, T, lambda): each strand's least-squares problem, its unknowns scaled
to unit columns and a small Tikhonov term picking the least pre-stress among the
solutions (there are more unknowns than equations), is solved for every strand at once
(strands of one vertex count in a batch). Contacts that come out pulling are dropped and
the solve is repeated. A solve is what it reports: the largest force left unbalanced
over a vertex's weight (``residual``), and the strands it cannot hold within the bounds
(a kink held of at most MAX_HELD, rest lengths within MAX_STRAIN): their bends are cut
to the bound and they sag as far as that leaves them.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass

import numpy as np

from sim.kernels.forces import ANGLE_FACTOR_MAX

__all__ = ["MAX_HELD", "MAX_STRAIN", "RestFit", "fit_sag_free"]

MAX_HELD = 0.5  # largest |delta| a bend may hold (|t_i - t_{i-1}|: 0.5 is ~29 degrees)
MAX_STRAIN = 0.005  # largest |l / L - 1| of a rest length (half the default tolerance)
HELD = 0.01  # a strand is held when no vertex is left with more than this of its weight
CONTACT = 1.02  # vertices at the margin (within 2 %: the builder lifts them there) may lean
REGULARISE = 1e-4  # Tikhonov weight in unit columns: the least pre-stress, a 1e-8 bias


@dataclass
class RestFit:
    """What the sag-free solve did (reported by `run --json` and in docs/ACCURACY.md)."""

    delta: np.ndarray  # (V, 3) the bend each vertex holds, base frame (zero: tip, root)
    rest_length: np.ndarray  # [m] (V,) the new rest lengths (segment j at vertex j)
    residual: np.ndarray  # (S,) largest unbalanced force over a vertex's weight
    held: np.ndarray  # (S,) bool
    contacts: int  # vertices leaning on the surface
    seconds: float
    inputs: bytes = b""  # a digest of what the solve read (fit_sag_free's ``previous``)


def _geometry(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangents (S, n-1, 3), lengths (S, n-1), projectors P / l (S, n-1, 3, 3)."""
    e = X[:, 1:] - X[:, :-1]
    length = np.linalg.norm(e, axis=2)
    t = e / length[..., None]
    P = np.eye(3) - t[..., :, None] * t[..., None, :]
    return t, length, P / length[..., None, None]


def _system(X: np.ndarray, c: np.ndarray, normal: np.ndarray, clamped: bool) -> np.ndarray:
    """The force each unknown puts on each free vertex, (S, 3 (n-1), 5 (n-1)): columns
    delta (3 a bend vertex 0 .. n-2), T (one a segment), lambda (one a free vertex)."""
    S, n, _ = X.shape
    t, _, Pl = _geometry(X)
    nb = n - 1  # bend vertices 0 .. n-2 (vertex 0 only when clamped)
    A = np.zeros((S, 3 * (n - 1), 3 * nb + (n - 1) + (n - 1)))

    def put(vertex: int, col: int, block: np.ndarray) -> None:
        if vertex >= 1:  # the root is kinematic: no equation
            A[:, 3 * (vertex - 1) : 3 * vertex, col : col + block.shape[-1]] += block

    for i in range(nb):
        if i == 0 and not clamped:
            continue
        ci = -c[:, i][:, None, None]
        B = Pl[:, i]
        Ai = Pl[:, i - 1] if i > 0 else np.zeros_like(B)
        put(i + 1, 3 * i, ci * B)
        put(i, 3 * i, -ci * (Ai + B))
        if i > 0:
            put(i - 1, 3 * i, ci * Ai)
    for j in range(n - 1):
        col = 3 * nb + j
        put(j, col, t[:, j][..., None])
        put(j + 1, col, -t[:, j][..., None])
    for v in range(1, n):
        put(v, 3 * nb + (n - 1) + (v - 1), normal[:, v][..., None])
    return A


def _solve(A: np.ndarray, b: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Regularised least squares of every strand at once over its active columns."""
    norm = np.linalg.norm(A, axis=1)  # (S, U)
    scale = np.where(active & (norm > 0), 1.0 / np.where(norm > 0, norm, 1.0), 0.0)
    As = A * scale[:, None, :]
    N = np.matmul(As.transpose(0, 2, 1), As)
    diag = np.einsum("suu->su", N)  # a view: the diagonals
    diag += REGULARISE**2 + (scale == 0)  # inactive columns: pinned to zero
    y = np.linalg.solve(N, np.matmul(As.transpose(0, 2, 1), b[..., None]))[..., 0]
    return y * scale


def _hold(
    A: np.ndarray,
    b: np.ndarray,
    active: np.ndarray,
    nb: int,
    n: int,
    strain_force: np.ndarray,
    weight: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The solve over ``active`` columns with its bends cut to MAX_HELD and its tensions to
    MAX_STRAIN (strain_force: k l of each segment), and each strand's residual: the largest
    force left on a vertex over its weight."""
    u = _solve(A, b, active)
    d = u[:, : 3 * nb].reshape(len(u), nb, 3)
    size = np.linalg.norm(d, axis=2)
    d *= np.minimum(1.0, MAX_HELD / np.maximum(size, 1e-300))[..., None]
    u[:, : 3 * nb] = d.reshape(len(u), -1)
    T = u[:, 3 * nb : 3 * nb + (n - 1)]
    u[:, 3 * nb : 3 * nb + (n - 1)] = np.clip(
        T, -MAX_STRAIN * strain_force, MAX_STRAIN * strain_force
    )
    left = np.matmul(A, u[..., None])[..., 0] - b
    per_vertex = np.linalg.norm(left.reshape(len(u), n - 1, 3), axis=2)
    return u, (per_vertex / weight).max(axis=1)


def _angle_factor(d: np.ndarray) -> np.ndarray:
    """psi / sin(psi) of a kink |d| = 2 sin(psi / 2) (sim.kernels.forces.angle_factor)."""
    psi = 2.0 * np.arcsin(np.minimum(0.5 * d, 1.0))
    sp = np.sin(psi)
    return np.where(psi < 1e-8, 1.0, np.minimum(psi / np.maximum(sp, 1e-300), ANGLE_FACTOR_MAX))


def _fit(
    A: np.ndarray,
    b: np.ndarray,
    near: np.ndarray,
    n: int,
    clamped: bool,
    strain_force: np.ndarray,
    weight: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Each strand held by its own bending and tension first (a rest that leans on the
    surface drifts: the collider pushes back only after a step has moved a vertex in); a
    strand that cannot be held alone leans on the surface where it touches it (``near``:
    (s, n-1) its free vertices), contacts that pull let go. Returns the unknowns, the
    residuals and the count of contacts leant on."""
    nb = n - 1
    lam = 3 * nb + (n - 1)  # the first contact column
    active = np.ones(A.shape[::2], dtype=bool)
    if not clamped:
        active[:, :3] = False
    active[:, lam:] = False
    u, res = _hold(A, b, active, nb, n, strain_force, weight)
    lean = (res > HELD) & near.any(axis=1)
    if not lean.any():
        return u, res, 0
    act = active[lean]
    act[:, lam:] = near[lean]
    for _ in range(3):
        u2, res2 = _hold(A[lean], b[lean], act, nb, n, strain_force[lean], weight[lean])
        pull = act[:, lam:] & (u2[:, lam:] < 0)
        if not pull.any():
            break
        act[:, lam:] &= ~pull
    better = res2 < res[lean]
    rows = np.flatnonzero(lean)[better]
    u[rows], res[rows] = u2[better], res2[better]
    return u, res, int(act[better][:, lam:].sum())


def fit_sag_free(
    points: np.ndarray,
    strand_offsets: np.ndarray,
    mass: np.ndarray,
    bend_k: np.ndarray,
    stretch_k: np.ndarray,
    clamped: bool,
    gravity: np.ndarray,
    surface: object | None = None,
    margin: float = 0.0,
    previous: RestFit | None = None,
) -> RestFit:
    """The sag-free rest of a groom at ``points`` (V, 3) [m], base frame: per-vertex mass
    [kg], bend_k [N m] (zero where nothing bends), stretch_k [N/m] (segment j at vertex
    j), the scene's gravity [m/s^2] (base frame at its initial pose); ``surface`` (a
    MeshSurface, or None: no contacts) and the collider's margin [m]. ``previous`` is
    returned as it is if it was solved from the same inputs (a hair edit of colour, damping
    or drag rebuilds the model but not the rest: the view's slider does not stall on it)."""
    t0 = time.perf_counter()
    digest = hashlib.blake2b(digest_size=16)
    for a in (points, strand_offsets, mass, bend_k, stretch_k, gravity):
        digest.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    if surface is not None:
        digest.update(np.ascontiguousarray(surface.tri).tobytes())  # type: ignore[attr-defined]
    digest.update(repr((clamped, float(margin), surface is None)).encode())
    inputs = digest.digest()
    if previous is not None and previous.inputs == inputs:
        return previous
    V = len(points)
    S = len(strand_offsets) - 1
    counts = np.diff(strand_offsets)
    delta = np.zeros((V, 3))
    rest = np.zeros(V)
    residual = np.zeros(S)
    contacts = 0
    g = np.asarray(gravity, dtype=np.float64)
    weight_g = max(float(np.linalg.norm(g)), 1e-12)
    near = np.zeros(V, dtype=bool)
    normal = np.zeros((V, 3))
    if surface is not None:
        closest, signed = surface.closest(points)  # type: ignore[attr-defined]
        away = points - closest
        dist = np.linalg.norm(away, axis=1)
        near = signed < CONTACT * margin + 1e-6
        normal = np.where(dist[:, None] > 1e-9, away / np.maximum(dist, 1e-12)[:, None], 0.0)
        normal *= np.sign(signed + 1e-300)[:, None]  # outwards also for a point inside
    for n in np.unique(counts):
        strands = np.flatnonzero(counts == n)
        idx = strand_offsets[strands][:, None] + np.arange(n)  # (s, n) vertex indices
        X = points[idx]
        m = mass[idx][:, 1:]
        b = -(m[..., None] * g).reshape(len(strands), -1)
        k = stretch_k[idx][:, :-1]
        length = np.linalg.norm(X[:, 1:] - X[:, :-1], axis=2)
        c = bend_k[idx]
        for _ in range(3):  # the angle factor of the bends held, to a fixed point
            A = _system(X, c, normal[idx], clamped)
            u, res, leaning = _fit(A, b, near[idx][:, 1:], n, clamped, k * length, m * weight_g)
            d = np.linalg.norm(u[:, : 3 * (n - 1)].reshape(len(strands), n - 1, 3), axis=2)
            c = bend_k[idx] * np.concatenate([_angle_factor(d), np.ones((len(d), 1))], axis=1)
        contacts += leaning
        residual[strands] = res
        delta[idx[:, :-1]] = u[:, : 3 * (n - 1)].reshape(len(strands), n - 1, 3)
        rest[idx[:, :-1]] = length - u[:, 3 * (n - 1) : 4 * (n - 1)] / k
    return RestFit(
        delta=delta,
        rest_length=rest,
        residual=residual,
        held=residual <= HELD,
        contacts=contacts,
        seconds=time.perf_counter() - t0,
        inputs=inputs,
    )
