"""Benchmark: grooms under gravity, as authored against sag-free rest (sim/sagfree.py).

    uv run python -m bench.bench_sag_free [--json OUT] [--plot OUT.png]

For the Sintel scene (no wind) and the Ratboy mohawk (wisp preset, 16 segments, damping
3 /s, implicit at 60 Hz): tip displacement over strand length after 3 s under gravity
(median, 90th percentile, max), and for the sag-free rest the solve's residual, the
strands it could not hold and its time at load. Then Sintel's dynamic check: a steady
5 m/s wind for 2 s (along the scene's wind), then 3 s calm: the median tip displacement
at the gust's end and after the calm, and the deepest vertex inside the bust over the
whole run, measured against the mesh every frame (docs/ACCURACY.md, "Sag-free rest").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sim.scene import SceneSpec, load_scene, parse_scene
from sim.simulation import Simulation
from tests.data import data_file


def sintel(rest: str, wind: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> SceneSpec:
    spec = load_scene("sintel")
    calm = dataclasses.replace(spec.wind, velocity=wind, turbulence=0.0)
    return dataclasses.replace(spec, wind=calm, hair=dataclasses.replace(spec.hair, rest=rest))


def mohawk(rest: str) -> SceneSpec:
    doc = {
        "simulation": {"integrator": "implicit"},
        "hair": {"file": str(data_file("Ratboy_mohawk.tfx")), "segments": 16, "preset": "wisp",
                 "damping": 3.0, "rest": rest},
        "base": {"kind": "explicit", "scale": 0.01, "up": "y"},
    }  # fmt: skip
    return parse_scene(doc, name="mohawk")


def _tips(sim: Simulation) -> np.ndarray:
    return sim.state.vertex_pos[sim.model.strand_offsets[1:] - 1].astype(np.float64)


def _spread(d: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
            "max": float(d.max())}  # fmt: skip


def under_gravity(
    spec: SceneSpec, seconds: float = 3.0, shapes: dict[str, np.ndarray] | None = None
) -> dict[str, Any]:
    """Tip displacement / strand length after ``seconds`` from the rest state (``shapes``
    gets the positions before and after, and the strand offsets)."""
    t0 = time.perf_counter()
    sim = Simulation(spec)
    out: dict[str, Any] = {"build_s": time.perf_counter() - t0}
    fit = sim.base.rest_fit
    if fit is not None:
        out.update(solve_s=fit.seconds, residual_median=float(np.median(fit.residual)),
                   residual_max=float(fit.residual.max()), not_held=int((~fit.held).sum()),
                   strands=len(fit.held), contacts=fit.contacts)  # fmt: skip
    start = _tips(sim)
    before = sim.state.vertex_pos.astype(np.float64)
    for _ in range(round(seconds / sim.frame_dt)):
        sim.step_frame()
    if shapes is not None:
        shapes.update(before=before, after=sim.state.vertex_pos.astype(np.float64),
                      offsets=sim.model.strand_offsets)  # fmt: skip
    out["tip_displacement"] = _spread(
        np.linalg.norm(_tips(sim) - start, axis=1) / sim.model.strand_length
    )
    return out


def gust_and_back(gust: float = 5.0, blow: float = 2.0, calm: float = 3.0) -> dict[str, Any]:
    """Sintel, sag-free: a steady gust along the scene's wind, then calm."""
    direction = np.asarray(load_scene("sintel").wind.velocity, dtype=np.float64)
    wind = tuple(float(v) for v in gust * direction / np.linalg.norm(direction))
    sim = Simulation(sintel("sag_free", wind))  # type: ignore[arg-type]
    start, L = _tips(sim), sim.model.strand_length
    deepest = 0.0
    frames = round(blow / sim.frame_dt)
    for _ in range(frames):
        sim.step_frame()
        deepest = max(deepest, sim.measure()["max_penetration"])
    blown = np.linalg.norm(_tips(sim) - start, axis=1) / L
    sim.control.wind_velocity[:] = 0.0
    for _ in range(round(calm / sim.frame_dt)):
        sim.step_frame()
        deepest = max(deepest, sim.measure()["max_penetration"])
    back = np.linalg.norm(_tips(sim) - start, axis=1) / L
    return {"wind": wind, "during_gust": _spread(blown), "after_calm": _spread(back),
            "max_penetration_mm": 1e3 * deepest}  # fmt: skip


def plot(shapes: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    """Sintel from her right (y, z): the groom (grey) and the hair after 3 s, as authored
    and sag-free."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 5.5), sharex=True, sharey=True)
    for ax, rest in zip(axes, ("as_authored", "sag_free"), strict=True):
        got = shapes[rest]
        so = got["offsets"]
        for s in range(len(so) - 1):
            a, b = so[s], so[s + 1]
            ax.plot(got["before"][a:b, 1], got["before"][a:b, 2], color="0.75", lw=0.8)
            ax.plot(got["after"][a:b, 1], got["after"][a:b, 2], color="tab:brown", lw=0.8)
        ax.set_title(f"rest = {rest!r}, after 3 s (grey: the groom)", fontsize=10)
        ax.set_aspect("equal")
        ax.set_xlabel("y [m]")
    axes[0].set_ylabel("z [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--plot", type=Path, help="Sintel before and after, as authored and sag-free")
    args = ap.parse_args(argv)
    found: dict[str, Any] = {}
    shapes: dict[str, dict[str, np.ndarray]] = {}
    for name, make in (("sintel", sintel), ("mohawk", mohawk)):
        for rest in ("as_authored", "sag_free"):
            print(f"{name}, {rest} ...", file=sys.stderr, flush=True)
            keep = shapes.setdefault(rest, {}) if name == "sintel" else None
            found[f"{name}/{rest}"] = under_gravity(make(rest), shapes=keep)
    print("sintel, gust and calm ...", file=sys.stderr, flush=True)
    found["sintel/gust"] = gust_and_back()
    print(json.dumps(found, indent=1))
    if args.json:
        args.json.write_text(json.dumps(found, indent=1))
    if args.plot:
        plot(shapes, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
