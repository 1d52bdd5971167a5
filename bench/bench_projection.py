"""Benchmark: the implicit step's cost against its stretch projection's iterations.

The peers' released hair (bench.peers.HAIR: 32 segments, real hair), ``--strands``
strands clamped in a row, one thread, at ``--dt``; for each iteration count the step
is timed over ``--steps`` steps, ``--rounds`` rounds taken in turns; prints the median
microseconds a step and nanoseconds per vertex-step of each, and its tip error after
0.2 s of the released fall against the first count's (what fewer iterations cost in
accuracy).

Run: ``uv run python -m bench.bench_projection [--scheme bdf2] [--strands 100]
[--dt 0.016667] [--iterations 4,2,1,0]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scheme", default="bdf2", choices=("implicit", "bdf2"))
    ap.add_argument("--strands", type=int, default=100)
    ap.add_argument("--dt", type=float, default=1.0 / 60.0)
    ap.add_argument("--iterations", default="4,2,1,0")
    ap.add_argument("--steps", type=int, default=360)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args(argv)
    counts = [int(k) for k in args.iterations.split(",") if k]
    if not counts or min(counts) < 0 or args.strands < 1 or args.steps < 1 or args.dt <= 0:
        print("bench_projection: iterations >= 0, strands and steps >= 1, dt > 0",
              file=sys.stderr)  # fmt: skip
        return 2
    import numba

    from bench.peers import HAIR, RELEASED_S, RunHairsim, advance

    numba.set_num_threads(1)
    runs = {}
    tips = {}
    for k in counts:
        run = RunHairsim(HAIR, args.scheme, args.dt, args.strands)
        run.sim.solver.iterations = k
        advance(run, RELEASED_S, 600.0)
        tips[k] = run.positions()[0, -1]
        runs[k] = run
    times: dict[int, list[float]] = {k: [] for k in counts}
    for r in range(args.rounds):
        for k in counts if r % 2 == 0 else counts[::-1]:
            t0 = time.perf_counter()
            runs[k].step(args.steps)
            times[k].append((time.perf_counter() - t0) / args.steps)
    vertices = args.strands * (HAIR.segments + 1)
    print(f"{args.scheme}, {args.strands} strands x {HAIR.segments + 1} vertices, dt "
          f"{args.dt:.4g} s, one thread, {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC")  # fmt: skip
    for k in counts:
        med = statistics.median(times[k])
        gap = float(np.linalg.norm(tips[k] - tips[counts[0]])) / HAIR.length
        print(f"  iterations {k:>2}: {1e6 * med:7.1f} us a step, {1e9 * med / vertices:5.1f} ns "
              f"per vertex-step, tip at {RELEASED_S:g} s off the first count's by {gap:.2e} of L")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
