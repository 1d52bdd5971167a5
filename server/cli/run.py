"""`hairsim run`, `check` and `bench`: headless runs that end by themselves."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from server.cli.common import (
    CliError,
    add_scene_options,
    lazy,
    load_spec,
    run_frames,
    warm_simulation,
)

__all__ = ["cmd_bench", "cmd_check", "cmd_run", "register"]


def cmd_run(args: argparse.Namespace) -> int:
    """Headless run for a finite simulated time; prints stats, writes results."""
    import numpy as np

    if not args.seconds > 0:
        raise CliError(f"--seconds: must be > 0, got {args.seconds}")
    spec = load_spec(args.scene, args)
    if args.frames and not args.out:
        raise CliError("--frames needs --out FILE.npz")
    t_build = time.perf_counter()
    sim = warm_simulation(spec)
    frame_count = max(1, round(args.seconds / sim.frame_dt))
    frames: list[np.ndarray] = [sim.state.vertex_pos.copy()] if args.frames else []
    times: list[float] = [0.0] if args.frames else []
    build_s = time.perf_counter() - t_build

    def keep(_i: int, frame: Any) -> bool:
        frames.append(frame.positions)
        times.append(frame.time)
        return True

    t0 = time.perf_counter()
    run_frames(sim, frame_count, after_frame=keep if args.frames else None, progress=not args.json)
    wall = time.perf_counter() - t0
    stats = _run_stats(sim, frame_count, wall=wall, build_s=build_s)
    if args.out:
        out = Path(args.out)
        payload: dict[str, Any] = {
            "positions": sim.state.vertex_pos,
            "strand_offsets": sim.model.strand_offsets,
        }
        if args.frames:
            payload["frames"] = np.stack(frames)
            payload["frame_times"] = np.asarray(times)
        try:
            np.savez_compressed(out, **payload)
        except OSError as exc:
            raise CliError(f"--out: cannot write {out}: {exc}") from exc
        stats["out"] = str(out)
    if args.json:
        print(json.dumps(stats))
    else:
        for key, value in stats.items():
            print(f"{key:>20}: {value}")
    return 0


def _run_stats(sim: Any, frame_count: int, *, wall: float, build_s: float) -> dict[str, Any]:
    """`run --json`'s object (DESIGN §4 names the keys other tools read)."""
    spec = sim.spec
    measures = sim.measure()
    return {
        "scene": spec.name,
        "integrator": spec.simulation.integrator,
        "dtype": spec.simulation.dtype,
        "dt": spec.simulation.dt,
        "substeps": spec.simulation.substeps,
        "strands": sim.model.strand_count,
        "vertices": sim.model.vertex_count,
        **_followers(sim),
        "frames": frame_count,
        "steps": sim.stats.steps,
        "sim_s": sim.state.time,
        "wall_s": wall,
        "build_s": build_s,
        "real_time_factor": sim.state.time / wall if wall > 0 else float("inf"),
        "vertex_steps_per_s": sim.model.vertex_count * sim.stats.steps / wall if wall > 0 else 0,
        **measures,
        "nonfinite_resets": sim.stats.nonfinite_resets,
        "runaway_resets": sim.stats.runaway_resets,
        "solver_failures": sim.stats.solver_failures,
        **_root_shift(sim.base.root_shift),
        **_rest_fit(sim.base.rest_fit),
        "warnings": sim.stats.warnings,
    }


def _followers(sim: Any) -> dict[str, Any]:
    """With [hair] followers: guides, drawn_strands and the wall time [s] of the follower
    stage on the last frame (follower_s; `measure` ran it)."""
    if sim.followers is None:
        return {}
    S = sim.model.strand_count
    return {
        "guides": S,
        "drawn_strands": S + sim.followers.binding.follower_count,
        "follower_s": sim.stats.follower_seconds,
    }


def _rest_fit(fit: Any) -> dict[str, float]:
    """A groom's sag-free solve (sim.sagfree.RestFit): its residual (force left over a
    vertex's weight), the strands it could not hold, its seconds at load."""
    import numpy as np

    if fit is None:
        return {}
    return {
        "rest_residual_median": float(np.median(fit.residual)),
        "rest_residual_max": float(fit.residual.max()),
        "rest_not_held": int((~fit.held).sum()),
        "rest_solve_s": fit.seconds,
    }


def _root_shift(shift: Any) -> dict[str, float]:
    """How far a groom's roots were moved onto its mesh [m] (none without a groom there)."""
    import numpy as np

    if shift is None:
        return {}
    return {"root_shift_max": float(shift.max()), "root_shift_median": float(np.median(shift))}


def cmd_check(args: argparse.Namespace) -> int:
    """`hairsim check`: the smoke run of server.check, its report printed and written."""
    from server.check import junit_report, run_check

    if not args.seconds > 0:
        raise CliError(f"--seconds: must be > 0, got {args.seconds}")
    report = run_check(
        args.scene,
        seconds=args.seconds,
        max_stretch=args.max_stretch,
        max_penetration=args.max_penetration,
    )
    text = json.dumps(report, indent=1)
    try:
        if args.report:
            Path(args.report).write_text(text)
        if args.junit:
            Path(args.junit).write_bytes(junit_report(report))
    except OSError as exc:
        raise CliError(f"cannot write the report: {exc}") from exc
    print(text)
    for w in report["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    if "error" in report:
        print(f"hairsim check: error: {report['error']}", file=sys.stderr)
        return 2
    return 0 if report["passed"] else 1


def cmd_bench(args: argparse.Namespace) -> int:
    """`hairsim bench WHAT`: the benchmark module, loaded by name (server does not import
    bench)."""
    hint = "bench/ ships with the source tree"
    if args.what == "engine":
        engine = lazy("bench.engine", "main", "bench engine", hint)
        return int(engine(quick=args.quick, as_json=args.json))
    if args.what == "peers" and args.summarize:
        summary = lazy("bench.peers", "summary_main", "bench peers", hint)
        return int(summary(args.summarize))
    module = "bench.peers" if args.what == "peers" else "bench.accuracy"
    bench = lazy(module, "main", f"bench {args.what}", hint)
    return int(bench(quick=args.quick, out_dir=args.out, as_json=args.json))


def register(sub: Any) -> None:
    """Add run, bench and check."""
    run = sub.add_parser(
        "run",
        help="run a scene headless for a finite time and print its stats",
        description="Run SCENE headless for --seconds of simulated time. Prints stats (one "
        "JSON object with --json: wall_s, sim_s, steps, vertex_steps_per_s, max_stretch, "
        "max_penetration [m], max_speed [m/s], nonfinite_resets, ...). --out writes the final "
        "positions (V x 3, root first in each strand) and strand_offsets (S+1) to an .npz; "
        "--frames adds every frame.",
    )
    add_scene_options(run)
    run.add_argument("--seconds", type=float, default=1.0, help="simulated time [s] (default 1)")
    run.add_argument("--out", help="write results to FILE.npz")
    run.add_argument("--frames", action="store_true", help="with --out: store every frame too")
    run.add_argument("--json", action="store_true", help="print one JSON object of stats")
    run.set_defaults(func=cmd_run)

    bench = sub.add_parser(
        "bench",
        help="run a benchmark and print its figures",
        description="engine: vertex-steps per second of each integrator on 5,000 strands x 32 "
        "vertices, float32 and float64, 1 and 2 threads, and first-call compile time with and "
        "without Numba's cache. accuracy: work-precision chart (error against wall time per "
        "simulated second) of every integrator on a released strand and a head in a gust, "
        "and the cantilever's spatial convergence; writes accuracy.json and "
        "work_precision.png to --out. peers: the released hair and the cantilever in hairsim, "
        "PyElastica and MuJoCo's 1D flex rod with the same physics (needs the extras: uv sync "
        "--extra peers; about 11 minutes, --quick about 6); writes peers.json and peers.png to "
        "--out. --quick runs a reduced set.",
    )
    bench.add_argument("what", choices=("engine", "accuracy", "peers"), help="which benchmark")
    bench.add_argument("--out", default="docs/img", help="accuracy, peers: folder for JSON and PNG")
    bench.add_argument("--quick", action="store_true", help="reduced set (under a minute)")
    bench.add_argument(
        "--summarize", nargs="+", metavar="JSON",
        help="peers: instead of a run, print the median and range of each ratio over these "
        "runs' peers.json (a Markdown table; needs no extras)",
    )  # fmt: skip
    bench.add_argument("--json", action="store_true", help="print a JSON list of results")
    bench.set_defaults(func=cmd_bench)

    check = sub.add_parser(
        "check",
        help="headless smoke run of a scene with a pass/fail report (for CI)",
        description="Run SCENE headless for --seconds and check that the scene has no "
        "unknown key or table, that it stays finite and bounded (no strand reset by the guard "
        "for a non-finite value or a blow-up), that the largest stretch and penetration stay "
        "within limits; warn where the scene models more than it needs (substeps far below "
        "the stability limit, segments finer than the viewing scale, float64 where float32 "
        "meets the tolerance, [interaction] for hair too sparse to touch). Prints the JSON "
        "report; exit 0 pass, 1 fail, 2 unusable scene "
        "(a report is still written).",
    )
    check.add_argument(
        "scene", nargs="?", default="head", help="scene file or name (default: head)"
    )
    check.add_argument("--seconds", type=float, default=1.0, help="simulated time [s] (default 1)")
    check.add_argument("--max-stretch", type=float, default=0.02, help="limit on |l/L - 1| (0.02)")
    check.add_argument(
        "--max-penetration", type=float, default=1e-3, help="limit [m] (default 0.001)"
    )
    check.add_argument("--report", help="write the JSON report to this file")
    check.add_argument("--junit", help="write a JUnit XML report to this file")
    check.set_defaults(func=cmd_check)
