"""A headless smoke run for users' CI, with a pass/fail report (`hairsim check SCENE`).

Passes when the scene has no unknown key or table (a misspelt name that the parser
ignores would silently change what is simulated), the run stays finite (no strand reset),
the largest stretch |l/L - 1| is at most --max-stretch, the largest penetration (against
the mesh itself) at most --max-penetration, a signed-distance collider's grid misplaces the
mesh surface by less than the margin (the warning given before the run), an iterating
solver converged at every step (its last iteration moved no vertex by more than
RESIDUAL_LIMIT of a segment: the warning pbd gives before the run), and an explicit step
is within its estimated stability limit (a run past it is not trusted, even when the
length projection keeps it bounded). Warns when the
scene models more than it needs. Writes a JSON report (and JUnit XML with --junit) even
when the scene cannot be loaded; exit status 0 (pass), 1 (fail), 2 (unusable input).
"""

from __future__ import annotations

import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from sim.scene import SceneError, SceneSpec, load_scene
from sim.simulation import RESIDUAL_LIMIT, Simulation, stable_dt

__all__ = ["junit_report", "run_check"]

VIEW_SCALE = 0.002  # [m] segments shorter than this are below what a viewer resolves


def run_check(
    scene: str, *, seconds: float, max_stretch: float, max_penetration: float
) -> dict[str, Any]:
    """Run the check; returns the report (``passed``, ``checks``, ``warnings``, stats)."""
    report: dict[str, Any] = {"scene": scene, "passed": False, "checks": [], "warnings": []}
    try:
        spec = load_scene(scene)
        sim = Simulation(spec)
    except (SceneError, OSError) as exc:
        report["error"] = str(exc)
        report["checks"].append({"name": "load", "passed": False, "message": str(exc)})
        return report
    sim.warm_up()  # pbd's probe adds its warning
    report["warnings"].extend(sim.stats.warnings)
    frames = max(1, round(seconds / sim.frame_dt))
    t0 = time.perf_counter()
    for _ in range(frames):
        sim.step_frame()
    wall = time.perf_counter() - t0
    m = sim.measure()
    report.update(
        {
            "sim_s": sim.state.time,
            "wall_s": wall,
            "real_time_factor": sim.state.time / wall if wall > 0 else float("inf"),
            "strands": sim.model.strand_count,
            "vertices": sim.model.vertex_count,
            "nonfinite_resets": sim.stats.nonfinite_resets,
            "runaway_resets": sim.stats.runaway_resets,
            **m,
        }
    )
    checks = _checks(spec, sim, m, max_stretch=max_stretch, max_penetration=max_penetration)
    report["checks"] = [{"name": n, "passed": bool(p), "message": msg} for n, p, msg in checks]
    report["passed"] = all(c["passed"] for c in report["checks"])
    report["warnings"].extend(_modelling_more_than_needed(spec, sim, frames))
    return report


def _checks(
    spec: SceneSpec,
    sim: Simulation,
    m: dict[str, float],
    *,
    max_stretch: float,
    max_penetration: float,
) -> list[tuple[str, bool, str]]:
    """(name, passed, message) of each check on a finished run."""
    finite = bool(np.all(np.isfinite(sim.state.vertex_pos)))
    # the parser's own warnings for them ("hair.folowers: unknown key, ignored")
    unknown = [
        w for w in spec.warnings if any(w.startswith(f"{k}: unknown ") for k in spec.unknown_keys)
    ]
    checks = [
        ("known_keys", not spec.unknown_keys,
         "; ".join(unknown) if unknown else "every key and table is known"),
        ("finite", finite and sim.stats.nonfinite_resets == 0,
         f"{sim.stats.nonfinite_resets} strand reset(s) for non-finite values"),
        ("bounded", sim.stats.runaway_resets == 0,
         f"{sim.stats.runaway_resets} strand reset(s) for a finite blow-up"),
        ("max_stretch", m["max_stretch"] <= max_stretch,
         f"max stretch {m['max_stretch']:.3g} (limit {max_stretch:g})"),
        ("max_penetration", m["max_penetration"] <= max_penetration,
         f"max penetration {m['max_penetration']:.3g} m (limit {max_penetration:g} m)"),
    ]  # fmt: skip
    if "sdf_error_max" in m:  # the SDF grid's error against the mesh, measured at build
        error, margin = m["sdf_error_max"], spec.base.margin
        checks.append(("sdf_error", error < margin,
                       f"signed-distance grid off the mesh by up to {error * 1e3:.3g} mm "
                       f"(median {m['sdf_error_median'] * 1e3:.3g} mm, "
                       f"{m['sdf_resolution']} nodes along the longest axis); must be below "
                       f"the margin {margin * 1e3:.3g} mm"))  # fmt: skip
    residual = sim.stats.max_solver_residual
    if residual is not None:  # an iterating solver: did its iterations converge?
        warning = sim.probe_warning(residual, sim.state.time)
        checks.append(("solver_converged", warning is None, warning or (
            f"{spec.simulation.integrator}: its last iteration moved vertices by up to "
            f"{residual:.2g} of a segment (limit {RESIDUAL_LIMIT:g})")))  # fmt: skip
    if spec.simulation.integrator == "explicit":
        limit = stable_dt(sim.model)
        checks.append(("stable_step", spec.simulation.dt <= limit,
                       f"explicit dt {spec.simulation.dt:.3g} s, stability limit {limit:.3g} s"))  # fmt: skip
    return checks


def _modelling_more_than_needed(spec: SceneSpec, sim: Simulation, frames: int) -> list[str]:
    """Warnings where the scene models more than it needs: substeps far below the stability
    limit, segments finer than the viewing scale, float64 where float32 would do, hair-hair
    interaction for hair too sparse to touch."""
    warnings = []
    sparse = sim.interaction.sparse_warning() if sim.interaction is not None else None
    if sparse:
        warnings.append(sparse)
    sim_spec = spec.simulation
    if sim_spec.integrator == "explicit":
        limit = stable_dt(sim.model)
        if sim_spec.dt < 0.1 * limit:
            warnings.append(
                f"explicit dt = {sim_spec.dt:.3g} s is under a tenth of its stability limit "
                f"{limit:.3g} s: fewer substeps would do"
            )
    seg = sim.model.segment_rest_length[sim.model.segment_rest_length > 0]
    if len(seg) and float(np.median(seg)) < VIEW_SCALE:
        warnings.append(
            f"median segment {float(np.median(seg)) * 1e3:.2f} mm is finer than the spline "
            f"needs at viewing scale ({VIEW_SCALE * 1e3:g} mm): fewer segments would do"
        )
    if sim_spec.dtype == "float64":
        twin = Simulation(spec.with_simulation(dtype="float32"))
        wide = Simulation(spec)
        for _ in range(min(frames, 30)):
            twin.step_frame()
            wide.step_frame()
        diff = float(np.max(np.abs(twin.state.vertex_pos - wide.state.vertex_pos)))
        if diff < 1e-4:
            warnings.append(
                f"float64 is not needed: float32 stays within {diff:.2g} m over "
                f"{min(frames, 30)} frames"
            )
    return warnings


def junit_report(report: dict[str, Any]) -> bytes:
    """The report as JUnit XML: one test case a check, the warnings as system-err."""
    suite = ET.Element(
        "testsuite",
        name=f"hairsim check {report['scene']}",
        tests=str(len(report["checks"])),
        failures=str(sum(not c["passed"] for c in report["checks"])),
    )
    for c in report["checks"]:
        case = ET.SubElement(suite, "testcase", classname="hairsim.check", name=c["name"])
        if not c["passed"]:
            ET.SubElement(case, "failure", message=c["message"])
        else:
            ET.SubElement(case, "system-out").text = c["message"]
    for w in report["warnings"]:
        ET.SubElement(suite, "system-err").text = f"warning: {w}"
    return ET.tostring(suite, encoding="utf-8", xml_declaration=True)
