"""Engine benchmark: vertex-steps per second of each scheme (bench.SCHEMES), and compile times.

    hairsim bench engine [--quick] [--json]

5,000 strands x 32 vertices of real human hair (EI 4e-9 N m^2, EA 13 N, 5e-6 kg/m),
clamped horizontally (a cantilever forest). Each configuration runs after a warm-up;
the figure is the median over repeats of (vertices x steps) / wall time.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

import sim.scene  # noqa: F401  (sim sets OMP_WAIT_POLICY=PASSIVE before numba starts threads)
from bench import SCHEMES, scheme_keys

STRANDS = 5000
VERTICES = 32

_COMPILE_SNIPPET = """
import json, time
t0 = time.perf_counter()
from bench.engine import make_simulation
for name in ("explicit", "implicit", "bdf2", "pbd"):
    sim = make_simulation(name, "float32", strands=4)
    sim.advance(1)
print(json.dumps({"first_call_s": time.perf_counter() - t0}))
"""


def make_simulation(integrator: str, dtype: str, *, strands: int = STRANDS) -> Any:
    """integrator: a scheme of bench.SCHEMES."""
    from sim.scene import parse_scene
    from sim.simulation import Simulation

    side = int(np.ceil(np.sqrt(strands)))
    roots = [[0.0, 0.01 * (i % side), 0.01 * (i // side)] for i in range(strands)]
    dt = 3.5e-6 if integrator == "explicit" else 1.0 / 600.0
    doc = {
        "simulation": {**scheme_keys(integrator), "dt": dt, "dtype": dtype, "substeps": 1},
        "hair": {"preset": "human", "length": 0.2, "segments": VERTICES - 1},
        "base": {"kind": "explicit", "roots": roots, "directions": [[1.0, 0.0, 0.0]]},
    }
    return Simulation(parse_scene(doc, name="bench"))


def measure(integrator: str, dtype: str, threads: int, *, repeats: int, seconds: float) -> dict:
    import numba

    numba.set_num_threads(threads)
    sim = make_simulation(integrator, dtype)
    sim.advance(2)  # compile / warm
    t0 = time.perf_counter()
    sim.advance(2)
    per_step = max((time.perf_counter() - t0) / 2, 1e-6)
    steps = max(1, int(seconds / repeats / per_step))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sim.advance(steps)
        rates.append(sim.model.vertex_count * steps / (time.perf_counter() - t0))
    return {
        "integrator": integrator,
        "dtype": dtype,
        "threads": threads,
        "strand_count": STRANDS,
        "vertices_per_strand": VERTICES,
        "steps": steps * repeats,
        "vertex_steps_per_s": statistics.median(rates),
        "max_stretch": sim.measure()["max_stretch"],
    }


def measure_scene(name: str, *, seconds: float) -> dict:
    """A shipped scene after warm-up: ms per frame, real-time factor, and the share of
    the frame spent in collision and length projection."""
    from sim.scene import load_scene
    from sim.simulation import Simulation

    sim = Simulation(load_scene(name))
    sim.warm_up()
    frames = max(1, round(seconds / sim.frame_dt))
    sim.stats.wall_seconds = sim.stats.collide_seconds = 0.0
    for _ in range(frames):
        sim.step_frame()
    wall = sim.stats.wall_seconds
    return {
        "scene": name,
        "strand_count": sim.model.strand_count,
        "vertex_count": sim.model.vertex_count,
        "integrator": sim.spec.simulation.integrator,
        "ms_per_frame": 1e3 * wall / frames,
        "real_time_factor": frames * sim.frame_dt / wall,
        "collision_share": sim.stats.collide_seconds / wall,
        "max_penetration": sim.measure()["max_penetration"],
    }


def compile_times() -> dict:
    """First-call time (import + build + first step of every scheme) in a fresh
    process: with an empty Numba cache (cold compile) and again with that cache (warm)."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("no_cache", "cache"):
            res = subprocess.run(
                [sys.executable, "-c", _COMPILE_SNIPPET],
                env=env,
                capture_output=True,
                text=True,
                check=True,
                timeout=900,
            )
            out[label] = json.loads(res.stdout.strip().splitlines()[-1])["first_call_s"]
    return out


def main(*, quick: bool = False, as_json: bool = False) -> int:
    import numba

    dtypes = ("float32",) if quick else ("float32", "float64")
    threads = (1, 2) if numba.config.NUMBA_NUM_THREADS >= 2 else (1,)
    configs = [(i, d, t) for i in SCHEMES for d in dtypes for t in threads]
    results: list[dict] = []
    for n, (integ, dtype, th) in enumerate(configs, 1):
        print(
            f"[{n}/{len(configs)}] {integ} {dtype} {th} thread(s) ...", file=sys.stderr, flush=True
        )
        results.append(
            measure(integ, dtype, th, repeats=3 if quick else 5, seconds=1.5 if quick else 6.0)
        )
    for scene in ("head", "penguin"):
        print(f"scene {scene} ...", file=sys.stderr, flush=True)
        results.append(measure_scene(scene, seconds=2.0 if quick else 5.0))
    if not quick:
        print("compile times (fresh processes) ...", file=sys.stderr, flush=True)
        ct = compile_times()
        results.append({"compile_first_call_s": ct})
    if as_json:
        print(json.dumps(results))
    else:
        print(f"{'integrator':>10} {'dtype':>8} {'threads':>7} {'M vertex-steps/s':>17}")
        for r in results:
            if "scene" in r:
                print(
                    f"scene {r['scene']}: {r['ms_per_frame']:.1f} ms/frame, real-time factor "
                    f"{r['real_time_factor']:.2f}, collision + constraints "
                    f"{100 * r['collision_share']:.0f}% of the frame, max penetration "
                    f"{r['max_penetration'] * 1e3:.2f} mm"
                )
            elif "integrator" in r:
                print(
                    f"{r['integrator']:>10} {r['dtype']:>8} {r['threads']:>7} "
                    f"{r['vertex_steps_per_s'] / 1e6:>17.2f}"
                )
            else:
                c = r["compile_first_call_s"]
                print(f"first call: {c['no_cache']:.1f} s cold compile, {c['cache']:.2f} s cached")
    return 0
