"""Work-precision study: error against wall time per simulated second, per integrator.

    hairsim bench accuracy [--quick] [--out DIR]

Cases (the same physical parameters for every scheme):
- ``released``: 100 real human hairs (L = 0.2 m, 32 segments, EI 4e-9 N m^2, EA 13 N,
  5e-6 kg/m, no damping or drag) released from horizontal, clamped; error = largest vertex
  distance at T = 0.2 s to a converged reference (explicit, dt = 1e-6 s), over L.
- ``gust``: a 300-strand ellipsoid head of wisps in a gusty wind (turbulence 0.5) with
  collisions, T = 0.5 s; reference: BDF2 at 1/6000 s; error = the largest and the median
  vertex distance over L (the largest is of the few strands whose contacts diverge).

Integrators: explicit, implicit (backward Euler), bdf2 (implicit with order 2), pbd.
- ``cantilever``: the static elastica (Gamma = 98) against segment count (spatial order).

Writes accuracy.json and work_precision.png (log error against log wall s / sim s) in DIR.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench import scheme_keys

FRAME = 1.0 / 60.0
# pbd's rows as Gauss-Seidel XPBD measured them (docs/img/accuracy_xpbd.json: when)
OLD_PBD = Path(__file__).resolve().parent.parent / "docs" / "img" / "accuracy_xpbd.json"


def _released(integrator: str, dt: float, dtype: str = "float64", strands: int = 100) -> Any:
    from sim.scene import parse_scene
    from sim.simulation import Simulation

    roots = [[0.0, 0.005 * i, 0.0] for i in range(strands)]
    doc = {
        "simulation": {**scheme_keys(integrator), "dt": dt, "dtype": dtype,
                       "length_tolerance": 0.0},
        "hair": {"preset": "human", "length": 0.2, "segments": 32, "damping": 0.0, "drag": 0.0},
        "base": {"kind": "explicit", "roots": roots, "directions": [[1.0, 0.0, 0.0]]},
    }  # fmt: skip
    return Simulation(parse_scene(doc, name="released"))


def _gust(integrator: str, dt: float, dtype: str = "float64") -> Any:
    from sim.scene import parse_scene
    from sim.simulation import Simulation

    doc = {
        "simulation": {**scheme_keys(integrator), "dt": dt, "dtype": dtype},
        "wind": {"velocity": [0.0, -3.0, 0.0], "turbulence": 0.5},
        "hair": {"preset": "wisp", "length": 0.3, "segments": 16},
        "base": {"kind": "ellipsoid", "semi_axes": [0.08, 0.1, 0.115], "phi": [0.0, 2.0],
                 "strand_count": 300, "seed": 3},
    }  # fmt: skip
    return Simulation(parse_scene(doc, name="gust"))


def _run(sim: Any, T: float, dt: float) -> tuple[np.ndarray, float]:
    """Advance to T in frame-sized chunks (the gust field updates once per frame)."""
    per_frame = max(1, round(FRAME / dt))
    frames = max(1, round(T / (per_frame * dt)))
    sim.warm_up()
    t0 = time.perf_counter()
    for _ in range(frames):
        sim.advance(per_frame)
    wall = time.perf_counter() - t0
    return sim.state.vertex_pos.astype(np.float64), wall / sim.state.time


def study(quick: bool) -> dict:
    out: dict[str, Any] = {"cases": {}}
    # released strand
    T = 0.2
    print("released: reference (explicit, dt = 1e-6 s) ...", file=sys.stderr, flush=True)
    ref, _ = _run(_released("explicit", 1e-6, strands=1), T, 1e-6)
    configs = [("explicit", dt) for dt in (3.5e-6, 2e-6)]
    configs += [
        (i, dt)
        for i in ("implicit", "bdf2", "pbd")
        for dt in (FRAME, FRAME / 4, FRAME / 16, FRAME / 64)
    ]
    if quick:
        configs = [c for c in configs if c[1] >= FRAME / 16]
    rows = []
    for integ, dt in configs:
        for dtype in ("float64",) if quick else ("float64", "float32"):
            print(f"released: {integ} dt={dt:.3g} {dtype}", file=sys.stderr, flush=True)
            sim = _released(integ, dt, dtype)
            x, cost = _run(sim, T, dt)
            err = float(np.max(np.linalg.norm(x[:33] - ref, axis=1)) / 0.2)
            rows.append({"integrator": integ, "dt": dt, "dtype": dtype, "error": err,
                         "wall_per_sim_s": cost, "strands": 100,
                         "max_stretch": sim.measure()["max_stretch"]})  # fmt: skip
    out["cases"]["released"] = rows
    # head in a gust
    T = 0.5
    print("gust: reference (bdf2, dt = 1/6000 s) ...", file=sys.stderr, flush=True)
    gref, _ = _run(_gust("bdf2", FRAME / 100), T, FRAME / 100)
    rows = []
    for integ in ("implicit", "bdf2", "pbd", "explicit"):
        dts = (FRAME, FRAME / 4, FRAME / 16) if integ != "explicit" else (FRAME / 512,)
        for dt in dts:
            if quick and dt < FRAME / 4:
                continue
            print(f"gust: {integ} dt={dt:.3g}", file=sys.stderr, flush=True)
            x, cost = _run(_gust(integ, dt), T, dt)
            gap = np.linalg.norm(x - gref, axis=1) / 0.3
            rows.append({"integrator": integ, "dt": dt, "dtype": "float64",
                         "error": float(gap.max()), "median_error": float(np.median(gap)),
                         "wall_per_sim_s": cost, "strands": 300})  # fmt: skip
    out["cases"]["gust"] = rows
    # spatial convergence of the cantilever
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from sim.scene import parse_scene
    from sim.simulation import Simulation
    from tests.reference.elastica import cantilever_tip

    rows = []
    for n in (8, 16, 32, 64) if quick else (8, 16, 32, 64, 128):
        print(f"cantilever: {n} segments", file=sys.stderr, flush=True)
        doc = {
            "simulation": {"integrator": "implicit", "dt": 2e-3, "dtype": "float64",
                           "length_tolerance": 0.0},
            "hair": {"preset": "human", "length": 0.2, "segments": n, "damping": 5.0,
                     "drag": 0.0, "stretch_stiffness": 1e4},
            "base": {"kind": "explicit", "roots": [[0, 0, 0]], "directions": [[1, 0, 0]]},
        }  # fmt: skip
        sim = Simulation(parse_scene(doc))
        sim.advance(8000)
        gamma = 5e-6 * 9.81 * 0.2**3 / 4e-9
        tip = np.array(cantilever_tip(gamma)) * 0.2
        rows.append(
            {
                "segments": n,
                "error": float(np.linalg.norm(sim.state.vertex_pos[-1, [0, 2]] - tip) / 0.2),
            }
        )
    out["cases"]["cantilever"] = rows
    return out


def plot(results: dict, path: Path, old_pbd: dict | None = None) -> None:
    """The chart; ``old_pbd``: pbd's rows before its direct solve (OLD_PBD), in grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    colors = {"explicit": "tab:red", "implicit": "tab:blue", "bdf2": "tab:orange",
              "pbd": "tab:green"}  # fmt: skip
    for ax, case in zip(axes[:2], ("released", "gust"), strict=True):
        for integ, col in colors.items():
            for dtype, marker in (("float64", "o"), ("float32", "s")):
                rows = [r for r in results["cases"][case]
                        if r["integrator"] == integ and r["dtype"] == dtype]  # fmt: skip
                if rows:
                    ax.loglog([r["wall_per_sim_s"] for r in rows], [max(r["error"], 1e-9) for r in rows],
                              marker=marker, color=col, label=f"{integ} {dtype}")  # fmt: skip
                if rows and "median_error" in rows[0]:
                    ax.loglog([r["wall_per_sim_s"] for r in rows],
                              [max(r["median_error"], 1e-9) for r in rows], marker=marker,
                              color=col, linestyle=":", label=f"{integ} median")  # fmt: skip
        rows = [r for r in (old_pbd or {}).get(case, []) if r["dtype"] == "float64"]
        if rows:
            ax.loglog([r["wall_per_sim_s"] for r in rows], [r["error"] for r in rows],
                      marker="x", color="tab:gray", linestyle="--",
                      label="pbd, Gauss-Seidel XPBD (until #20)")  # fmt: skip
        ax.set_xlabel("wall time per simulated second [s]")
        ax.set_ylabel("error / L")
        ax.set_title(f"{case} ({results['cases'][case][0]['strands']} strands)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    rows = results["cases"]["cantilever"]
    axes[2].loglog(
        [r["segments"] for r in rows], [r["error"] for r in rows], "o-", label="implicit"
    )
    n = np.array([r["segments"] for r in rows], dtype=float)
    axes[2].loglog(n, rows[0]["error"] * (n[0] / n) ** 2, "k--", label="second order")
    axes[2].set_xlabel("segments")
    axes[2].set_ylabel("tip error / L")
    axes[2].set_title("cantilever vs elastica (Gamma = 98)")
    axes[2].grid(True, which="both", alpha=0.3)
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(*, quick: bool = False, out_dir: str = "docs/img", as_json: bool = False) -> int:
    results = study(quick)
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    (d / "accuracy.json").write_text(json.dumps(results, indent=1))
    old_pbd = json.loads(OLD_PBD.read_text())["cases"] if OLD_PBD.is_file() else None
    plot(results, d / "work_precision.png", old_pbd)
    if as_json:
        print(json.dumps(results))
    else:
        for case in ("released", "gust"):
            print(
                f"\n{case}: {'integrator':>9} {'dt [s]':>10} {'dtype':>8} {'error/L':>10} "
                f"{'median':>9} {'wall/sim s':>11}"
            )
            for r in results["cases"][case]:
                med = f"{r['median_error']:.2e}" if "median_error" in r else "-"
                print(f"{'':>{len(case) + 1}} {r['integrator']:>9} {r['dt']:>10.3g} {r['dtype']:>8} "
                      f"{r['error']:>10.2e} {med:>9} {r['wall_per_sim_s']:>11.3g}")  # fmt: skip
        print("\ncantilever: segments, tip error / L")
        for r in results["cases"]["cantilever"]:
            print(f"  {r['segments']:>4} {r['error']:.3e}")
        print(f"\nwrote {d / 'accuracy.json'} and {d / 'work_precision.png'}")
    return 0
