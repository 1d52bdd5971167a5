"""Old code against new, measurement by measurement: two checkouts in two long-lived
processes, each figure taken in one and then the other (the order flipped every round),
so that the machine's drift (other jobs, its speed from minute to minute) falls on both.

    git worktree add /tmp/old REV
    uv run python -m bench.bench_checkouts /tmp/old . [--rounds 6] [--json OUT]

Figures: the engine's vertex-steps per second (bench.engine's cantilever forest, float32,
1 and 2 threads, 1 s per figure) and ms a frame of the head, the penguin, the bunny and Sintel at
2 threads, each scene taken from the *old* checkout's scene file so that both run the same
model (a scene the new code changed, such as a table it turned on, is not compared). It
prints a Markdown table: medians (range) of old and new, and the median of the per-round
ratios new / old.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

FIGURES = (
    "engine/explicit/1",
    "engine/explicit/2",
    "engine/implicit/1",
    "engine/implicit/2",
    "engine/pbd/1",
    "engine/pbd/2",
    "scene/head/2",
    "scene/penguin/2",
    "scene/bunny/2",
    "scene/sintel/2",
)

# Runs inside each checkout (its own PYTHONPATH): reads a figure's key a line, answers its
# value a line; the simulations are built once and kept warm.
_WORKER = r"""
import json, sys, time
import numba
from bench.engine import make_simulation
from sim.scene import load_scene
from sim.simulation import Simulation

SCENES = sys.argv[1]
sims = {}


def simulation(kind, name):
    key = (kind, name)
    if key not in sims:
        if kind == "engine":
            sim = make_simulation(name, "float32")
            sim.advance(3)
        else:
            sim = Simulation(load_scene(f"{SCENES}/{name}.toml"))
            sim.warm_up()
            for _ in range(5):
                sim.step_frame()
        sims[key] = sim
    return sims[key]


for line in sys.stdin:
    kind, name, threads = line.strip().split("/")
    numba.set_num_threads(int(threads))
    sim = simulation(kind, name)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < 1.0:
        if kind == "engine":
            sim.advance(2)
            n += 2
        else:
            sim.step_frame()
            n += 1
    wall = time.perf_counter() - t0
    value = sim.model.vertex_count * n / wall / 1e6 if kind == "engine" else wall / n * 1e3
    print(json.dumps(value), flush=True)
"""


class Checkout:
    """One checkout's worker process."""

    def __init__(self, tree: Path, scenes: Path) -> None:
        env = dict(os.environ, PYTHONPATH=str(tree), OMP_WAIT_POLICY="PASSIVE")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _WORKER, str(scenes)],
            cwd=tree, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip

    def measure(self, figure: str) -> float:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(figure + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the worker in {self.proc.args} stopped (exit {self.proc.wait()})")
        return float(json.loads(line))

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(timeout=30)


def compare(old: Path, new: Path, rounds: int) -> dict[str, dict[str, list[float]]]:
    """{figure: {"old": [...], "new": [...]}}, one value per round each."""
    scenes = old / "assets" / "scenes"
    checkouts = {"old": Checkout(old, scenes), "new": Checkout(new, scenes)}
    try:
        for figure in FIGURES:  # compile and warm both before anything counts
            for checkout in checkouts.values():
                checkout.measure(figure)
        found: dict[str, dict[str, list[float]]] = {f: {"old": [], "new": []} for f in FIGURES}
        for r in range(rounds):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            for figure in FIGURES:
                for code in order:
                    found[figure][code].append(checkouts[code].measure(figure))
            print(f"round {r + 1}/{rounds}, load {os.getloadavg()[0]:.1f}", file=sys.stderr)
        return found
    finally:
        for checkout in checkouts.values():
            checkout.close()


def table(found: dict[str, dict[str, list[float]]]) -> str:
    def spread(values: list[float]) -> str:
        return f"{statistics.median(values):.2f} ({min(values):.2f}–{max(values):.2f})"

    lines = [
        "| figure | unit | old | new | new / old |",
        "|---|---|---|---|---|",
    ]
    for figure, got in found.items():
        ratios = [b / a for a, b in zip(got["old"], got["new"], strict=True)]
        unit = "M vertex-steps/s" if figure.startswith("engine") else "ms / frame"
        lines.append(
            f"| {figure} | {unit} | {spread(got['old'])} | {spread(got['new'])} | {spread(ratios)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", type=Path, help="the old checkout (a git worktree)")
    ap.add_argument("new", type=Path, help="the new checkout")
    ap.add_argument("--rounds", type=int, default=6, help="alternated rounds (6)")
    ap.add_argument("--json", type=Path, help="also write every value here")
    args = ap.parse_args(argv)
    for tree in (args.old, args.new):
        if not (tree / "sim" / "simulation.py").is_file():
            print(f"bench_checkouts: {tree} is not a hairsim checkout", file=sys.stderr)
            return 2
    found = compare(args.old.resolve(), args.new.resolve(), args.rounds)
    print(table(found))
    if args.json:
        args.json.write_text(json.dumps(found, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
