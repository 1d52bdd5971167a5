"""Ellipsoid collision: radial push-out (the seed) against the closest-point projection.

Head-sized ellipsoid (0.09, 0.11, 0.12) m with a 3 mm margin; points inside the
expanded ellipsoid within ``--max-depth`` of its surface. For each response:
the error of the moved point against the exact closest point (bisection to the
last bit in float64, tests/reference/ellipsoid_ref.py), and the cost per point
(median over repeats after a warm-up, one thread and all Numba threads).

    uv run python bench/bench_ellipsoid.py [--points 100000] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # for tests.reference

from sim.kernels.collide_ellipsoid import collide_ellipsoid, project_radial
from tests.reference.ellipsoid_ref import closest_point_ref, implicit_ref

SEMI_AXES = np.array([0.09, 0.11, 0.12])  # [m]
MARGIN = 0.003  # [m]
PARTITIONS = 8


def make_points(n: int, max_depth: float, seed: int) -> np.ndarray:
    """Points [m], shape (n, 3): a random surface point of the expanded
    ellipsoid moved inward along its normal by U(0, max_depth)."""
    axes = SEMI_AXES + MARGIN
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    surface = d / np.sqrt(implicit_ref(d, axes))[:, None]
    normal = surface / axes**2
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return surface - normal * rng.uniform(0.0, max_depth, size=(n, 1))


def time_kernel(kernel, pos: np.ndarray, repeats: int, threads: int) -> float:
    """Median seconds per call; positions are restored (untimed) before each call."""
    n = pos.shape[0]
    offsets = np.linspace(0, n, PARTITIONS + 1).round().astype(np.int64)
    inv_mass = np.ones(n, dtype=pos.dtype)
    work = pos.copy()
    depth = np.zeros(PARTITIONS)
    count = np.zeros(PARTITIONS, dtype=np.int64)
    rot, trans = np.eye(3), np.zeros(3)
    previous = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        kernel(work, inv_mass, offsets, rot, trans, SEMI_AXES, MARGIN, depth, count)  # warm-up
        times = []
        for _ in range(repeats):
            np.copyto(work, pos)
            t0 = time.perf_counter()
            kernel(work, inv_mass, offsets, rot, trans, SEMI_AXES, MARGIN, depth, count)
            times.append(time.perf_counter() - t0)
    finally:
        numba.set_num_threads(previous)
    if count.sum() != n:
        raise RuntimeError(f"expected all {n} points to be moved, moved {count.sum()}")
    return float(np.median(times))


def apply(kernel, pos: np.ndarray) -> np.ndarray:
    """One call of ``kernel`` on a copy of ``pos`` (identity pose, all free)."""
    n = pos.shape[0]
    out = pos.copy()
    offsets = np.linspace(0, n, PARTITIONS + 1).round().astype(np.int64)
    depth = np.zeros(PARTITIONS)
    count = np.zeros(PARTITIONS, dtype=np.int64)
    inv_mass = np.ones(n, dtype=pos.dtype)
    kernel(out, inv_mass, offsets, np.eye(3), np.zeros(3), SEMI_AXES, MARGIN, depth, count)
    return out


def run(n: int, max_depth: float, repeats: int, seed: int) -> dict:
    pos = make_points(n, max_depth, seed)
    exact_move = None
    threads = numba.get_num_threads()
    rows = []
    for dtype in (np.float64, np.float32):
        p = pos.astype(dtype)
        p64 = p.astype(np.float64)  # the exact answer is for the rounded input
        exact = closest_point_ref(p64, SEMI_AXES + MARGIN)
        need = np.linalg.norm(exact - p64, axis=1)
        if exact_move is None:
            exact_move = need
        for name, kernel in (("radial", project_radial), ("closest", collide_ellipsoid)):
            out = apply(kernel, p).astype(np.float64)
            err = np.linalg.norm(out - exact, axis=1)
            excess = np.linalg.norm(out - p64, axis=1) / need - 1.0
            t1 = time_kernel(kernel, p, repeats, 1)
            tn = time_kernel(kernel, p, repeats, threads)
            rows.append(
                {
                    "method": name,
                    "dtype": np.dtype(dtype).name,
                    "error_max_um": float(err.max() * 1e6),
                    "error_mean_um": float(err.mean() * 1e6),
                    "excess_move_mean_pct": float(excess.mean() * 100),
                    "excess_move_max_pct": float(excess.max() * 100),
                    "ns_per_point_1_thread": t1 / n * 1e9,
                    f"ns_per_point_{threads}_threads": tn / n * 1e9,
                }
            )
    return {
        "semi_axes_m": SEMI_AXES.tolist(),
        "margin_m": MARGIN,
        "points": n,
        "max_depth_m": max_depth,
        "partitions": PARTITIONS,
        "repeats": repeats,
        "threads": threads,
        "exact_move_mean_um": float(exact_move.mean() * 1e6),
        "rows": rows,
    }


def print_table(result: dict) -> None:
    threads = result["threads"]
    print(
        f"ellipsoid {tuple(result['semi_axes_m'])} m + margin {result['margin_m']} m; "
        f"{result['points']} points up to {result['max_depth_m'] * 1e3:g} mm inside "
        f"(exact move mean {result['exact_move_mean_um']:.0f} um); "
        f"{result['partitions']} partitions; median of {result['repeats']}"
    )
    head = (
        f"| method  | dtype   | err max [um] | err mean [um] | excess move mean / max | "
        f"ns/pt 1 thr | ns/pt {threads} thr |"
    )
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    for r in result["rows"]:
        print(
            f"| {r['method']:<7} | {r['dtype']:<7} | {r['error_max_um']:12.4g} | "
            f"{r['error_mean_um']:13.4g} | {r['excess_move_mean_pct']:9.2f}% / "
            f"{r['excess_move_max_pct']:8.2f}% | "
            f"{r['ns_per_point_1_thread']:11.2f} | {r[f'ns_per_point_{threads}_threads']:9.2f} |"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--points", type=int, default=100_000, help="points inside (default 100000)"
    )
    parser.add_argument(
        "--max-depth", type=float, default=0.005, help="largest penetration [m] (default 0.005)"
    )
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per case (median)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    result = run(args.points, args.max_depth, args.repeats, args.seed)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
