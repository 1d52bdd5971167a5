"""Benchmark: a shipped scene's time a frame with each scheme, alternated in one run.

Each scheme of bench.SCHEMES named on the command line replaces the scene's integrator
(bdf2: implicit with order 2); every simulation is built and warmed up first, then they
take turns, ``--frames`` frames of `Simulation.step_frame` a turn, for ``--rounds``
rounds, the order of the turns reversed every other round, so that the VM's slow spells
fall on all of them. Prints the median ms a frame of each, its ratio to the first
scheme's, and the max stretch and penetration at the end.

Run: ``uv run python -m bench.bench_schemes [SCENE] [--schemes implicit,bdf2]
[--rounds 10] [--frames 30] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Any

from bench import SCHEMES, scheme_keys


def compare(scene: str, schemes: list[str], *, rounds: int, frames: int) -> dict[str, Any]:
    from sim.scene import load_scene
    from sim.simulation import Simulation

    base = load_scene(scene)
    sims = {}
    for name in schemes:
        sims[name] = Simulation(base.with_simulation(**{"order": 1, **scheme_keys(name)}))
        sims[name].warm_up()
    times: dict[str, list[float]] = {name: [] for name in schemes}
    for r in range(rounds):
        print(f"round {r + 1}/{rounds}", file=sys.stderr, flush=True)
        for name in schemes if r % 2 == 0 else schemes[::-1]:
            t0 = time.perf_counter()
            for _ in range(frames):
                sims[name].step_frame()
            times[name].append(1e3 * (time.perf_counter() - t0) / frames)
    first = statistics.median(times[schemes[0]])
    rows = []
    for name in schemes:
        m = sims[name].measure()
        med = statistics.median(times[name])
        rows.append({
            "scheme": name, "ms_per_frame": med, "ratio": med / first,
            "rounds_ms": times[name], "max_stretch": m["max_stretch"],
            "max_penetration": m["max_penetration"],
        })  # fmt: skip
    return {"scene": scene, "rounds": rounds, "frames": frames, "rows": rows,
            "date": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default="head")
    ap.add_argument(
        "--schemes", default="implicit,bdf2", help="comma-separated, of " + ", ".join(SCHEMES)
    )
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    schemes = [s for s in args.schemes.split(",") if s]
    bad = [s for s in schemes if s not in SCHEMES]
    if bad or not schemes or args.rounds < 1 or args.frames < 1:
        print(f"bench_schemes: schemes must be of {', '.join(SCHEMES)} (got {args.schemes!r}); "
              "rounds and frames at least 1", file=sys.stderr)  # fmt: skip
        return 2
    out = compare(args.scene, schemes, rounds=args.rounds, frames=args.frames)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['scene']}: {args.rounds} rounds of {args.frames} frames, {out['date']} UTC")
        for r in out["rows"]:
            print(f"  {r['scheme']:>9}: {r['ms_per_frame']:6.2f} ms a frame ({r['ratio']:.3f}x), "
                  f"max stretch {r['max_stretch']:.4f}, max penetration "
                  f"{1e3 * r['max_penetration']:.2f} mm")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
