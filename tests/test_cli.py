"""The hairsim command line: run's JSON and npz formats, errors without tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

HAIRSIM = [sys.executable, "-m", "server.cli"]


def hairsim(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*HAIRSIM, *args], capture_output=True, text=True, timeout=timeout)


def test_run_json_and_npz(tmp_path) -> None:
    out = tmp_path / "r.npz"
    res = hairsim("run", "cantilever", "--seconds", "0.1", "--json", "--out", str(out), "--frames")
    assert res.returncode == 0, res.stderr
    stats = json.loads(res.stdout)
    for key in ("wall_s", "sim_s", "steps", "vertex_steps_per_s", "max_stretch",
                "max_penetration", "max_speed", "nonfinite_resets"):  # fmt: skip
        assert key in stats
    assert stats["sim_s"] == pytest.approx(0.096, abs=0.02)
    assert stats["steps"] == stats["frames"] * 8
    data = np.load(out)
    assert data["positions"].shape == (33, 3)
    assert list(data["strand_offsets"]) == [0, 33]
    assert data["frames"].shape == (stats["frames"] + 1, 33, 3)
    np.testing.assert_array_equal(data["frames"][-1], data["positions"])
    np.testing.assert_allclose(data["positions"][0], 0.0)  # the root first, clamped at 0
    assert data["positions"][-1, 2] < -0.001  # the tip sags


def test_run_overrides(tmp_path) -> None:
    res = hairsim("run", "cantilever", "--seconds", "0.05", "--json", "--integrator", "pbd",
                  "--dt", "0.001", "--substeps", "2")  # fmt: skip
    assert res.returncode == 0, res.stderr
    stats = json.loads(res.stdout)
    assert stats["integrator"] == "pbd" and stats["dt"] == 0.001 and stats["substeps"] == 2


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        (
            "[base]\nkind='explicit'\nroots=[[0,0,0]]\n[hair]\nbend_stiffness=-1\n",
            "hair.bend_stiffness",
        ),
        ("[base]\nkind='explicit'\nroots=[[0,0,0]]\n[hair]\nsegments=0\n", "hair.segments"),
        (
            "[base]\nkind='explicit'\nroots=[[0,0,0]]\n[simulation]\nintegrator='euler'\n",
            "simulation.integrator",
        ),
        ("[base]\nkind='explicit'\n[hair]\nlength=0.1\n", "base.roots"),
        ("[base]\nkind='explicit'\nroots=[[0,0,0]]\n[hair]\nsegmnets=3\n", "hair.segmnets"),
    ],
)
def test_bad_scene_exits_nonzero_with_the_key(tmp_path, body: str, needle: str) -> None:
    scene = tmp_path / "bad.toml"
    scene.write_text(body)
    res = hairsim("run", str(scene), "--seconds", "0.01")
    assert res.returncode == 2
    assert needle in res.stderr and "Traceback" not in res.stderr


def test_help_is_complete() -> None:
    res = hairsim("--help")
    assert res.returncode == 0
    for cmd in ("run", "bench"):
        assert cmd in res.stdout
        sub = hairsim(cmd, "--help")
        assert sub.returncode == 0 and "usage" in sub.stdout
