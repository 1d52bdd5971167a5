"""Benchmark: how deep hair gets into Sintel's bust, measured against the mesh itself.

    uv run python -m bench.bench_penetration [--json OUT]

Seven runs of 300 frames (5 s) of the `sintel` scene: six steady 5 m/s gusts from six
directions for 2 s, each followed by 3 s of calm, and the scene as shipped (its gusty
wind). Every frame `Simulation.measure()` gives the deepest free vertex inside the mesh
(exact against its triangles) and the largest |l/L - 1|. Per run: the deepest vertex
[mm], the frames with one deeper than 1 mm and than 0.5 mm, and the largest stretch over
the run (docs/ACCURACY.md, "Contact that knows the segment").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim.scene import load_scene
from sim.simulation import Simulation

GUSTS = ((1, 4, 1), (-1, 4, 1), (1, -4, 0), (4, 1, 0), (-4, 0, 1), (0, 4, -1))
FRAMES, CALM_FROM = 300, 120  # 5 s at 60 Hz; the gust stops after 2 s


def run(gust: tuple[int, int, int] | None) -> dict[str, Any]:
    """One run: a steady 5 m/s gust along ``gust`` then calm, or the scene as shipped."""
    spec = load_scene("sintel")
    if gust is not None:
        wind = tuple(float(v) for v in 5.0 * np.asarray(gust) / np.linalg.norm(gust))
        spec = dataclasses.replace(
            spec, wind=dataclasses.replace(spec.wind, velocity=wind, turbulence=0.0)
        )
    sim = Simulation(spec)
    deep, stretch = np.zeros(FRAMES), 0.0
    for f in range(FRAMES):
        if gust is not None and f == CALM_FROM:
            sim.control.wind_velocity[:] = 0.0
        sim.step_frame()
        m = sim.measure()
        deep[f], stretch = 1e3 * m["max_penetration"], max(stretch, m["max_stretch"])
    return {
        "run": "shipped" if gust is None else f"gust {list(gust)}",
        "deepest_mm": float(deep.max()),
        "frames_over_1mm": int((deep > 1.0).sum()),
        "frames_over_half_mm": int((deep > 0.5).sum()),
        "max_stretch": stretch,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write the runs here")
    args = parser.parse_args(argv)
    runs = []
    print("| run | deepest [mm] | frames > 1 mm | frames > 0.5 mm | max stretch |")
    print("|---|---|---|---|---|")
    for gust in (*GUSTS, None):
        r = run(gust)
        runs.append(r)
        print(f"| {r['run']} | {r['deepest_mm']:.2f} | {r['frames_over_1mm']} | "
              f"{r['frames_over_half_mm']} | {r['max_stretch']:.4f} |", flush=True)  # fmt: skip
    total = sum(r["frames_over_1mm"] for r in runs)
    print(f"frames deeper than 1 mm: {total} of {FRAMES * len(runs)}; deepest "
          f"{max(r['deepest_mm'] for r in runs):.2f} mm", file=sys.stderr)  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(runs, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
