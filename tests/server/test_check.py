"""`hairsim check`: pass, fail, unusable scene; JSON and JUnit reports."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET


def check(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", "check", *args],
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def test_passing_scene_writes_both_reports(tmp_path) -> None:
    rep, junit = tmp_path / "r.json", tmp_path / "r.xml"
    res = check("cantilever", "--seconds", "0.2", "--report", str(rep), "--junit", str(junit))
    assert res.returncode == 0, res.stderr
    report = json.loads(rep.read_text())
    assert report["passed"] and {c["name"] for c in report["checks"]} == {
        "known_keys", "finite", "bounded", "max_stretch", "max_penetration",
        "solver_converged"}  # fmt: skip
    assert report["max_stretch"] < 1e-3 and report["real_time_factor"] > 0
    assert report["solver_residual"] < 1e-6  # the implicit step's projection converges
    suite = ET.parse(junit).getroot()
    assert suite.get("tests") == "6" and suite.get("failures") == "0"


def test_failing_limit_exits_one(tmp_path) -> None:
    res = check("cantilever", "--seconds", "0.2", "--max-stretch", "1e-12")
    assert res.returncode == 1
    report = json.loads(res.stdout)
    assert not report["passed"]
    assert [c["name"] for c in report["checks"] if not c["passed"]] == ["max_stretch"]


def test_unstable_explicit_is_warned_and_fails(tmp_path) -> None:
    scene = tmp_path / "boom.toml"
    scene.write_text(
        "[simulation]\nintegrator='explicit'\ndt=0.001\nsubsteps=1\n"
        "[hair]\npreset='human'\nlength=0.2\nsegments=16\n"
        "[base]\nkind='explicit'\nroots=[[0,0,0]]\ndirections=[[1,0,0]]\n"
    )
    res = check(str(scene), "--seconds", "0.2")
    assert res.returncode == 1
    report = json.loads(res.stdout)
    assert any("stability limit" in w for w in report["warnings"])
    assert not next(c for c in report["checks"] if c["name"] == "stable_step")["passed"]


def test_pbd_that_does_not_converge_is_warned_and_fails(tmp_path) -> None:
    """A soft wisp released from horizontal at 1/60 s: one or two Newton iterations leave
    its vertices moving by more than a tenth of a segment (0.14, 0.16), four converge."""
    results = {}
    for iterations in (1, 4):
        scene = tmp_path / f"wisp{iterations}.toml"
        scene.write_text(
            f"[simulation]\nintegrator='pbd'\ndt={1 / 60}\niterations={iterations}\n"
            "[hair]\npreset='wisp'\nlength=0.3\nsegments=16\n"
            "[base]\nkind='explicit'\nroots=[[0,0,0]]\ndirections=[[1,0,0]]\n"
        )
        res = check(str(scene), "--seconds", "1")
        results[iterations] = (res.returncode, json.loads(res.stdout))
    code, report = results[1]
    assert code == 1
    warning = next(w for w in report["warnings"] if w.startswith("pbd: the solve does not"))
    assert "at 1 iterations" in warning and "raise [simulation] iterations" in warning
    failed = [c for c in report["checks"] if not c["passed"]]
    assert [c["name"] for c in failed] == ["solver_converged"]
    assert "raise [simulation] iterations" in failed[0]["message"]
    code, report = results[4]
    assert code == 0, report["checks"]
    assert not any("does not converge" in w for w in report["warnings"])
    assert report["solver_residual"] < 0.1


def test_broken_scene_still_writes_a_report(tmp_path) -> None:
    scene = tmp_path / "bad.toml"
    scene.write_text("[base]\nkind='explicit'\nroots=[[0,0,0]]\n[hair]\nsegments=0\n")
    rep = tmp_path / "r.json"
    res = check(str(scene), "--report", str(rep))
    assert res.returncode == 2
    report = json.loads(rep.read_text())
    assert not report["passed"] and "hair.segments" in report["error"]
    assert "Traceback" not in res.stderr


def test_unknown_key_or_table_fails_naming_it(tmp_path) -> None:
    scene = tmp_path / "typo.toml"
    scene.write_text(
        "[render]\nsamples=4\n"
        "[hair]\npreset='human'\nlength=0.1\nsegments=8\nwisps=8\n"
        "[base]\nkind='explicit'\nroots=[[0,0,0]]\ndirections=[[1,0,0]]\n"
    )
    rep, junit = tmp_path / "r.json", tmp_path / "r.xml"
    res = check(str(scene), "--seconds", "0.1", "--report", str(rep), "--junit", str(junit))
    assert res.returncode == 1, res.stderr
    report = json.loads(rep.read_text())
    failed = [c for c in report["checks"] if not c["passed"]]
    assert [c["name"] for c in failed] == ["known_keys"]  # the run itself is fine
    warnings = ["hair.wisps: unknown key, ignored", "render: unknown table, ignored"]
    assert failed[0]["message"] == "; ".join(warnings)
    assert all(w in report["warnings"] for w in warnings)
    assert all(f"warning: {w}" in res.stderr for w in warnings)
    suite = ET.parse(junit).getroot()
    assert suite.get("failures") == "1"
    case = next(c for c in suite.iter("testcase") if c.get("name") == "known_keys")
    assert case.find("failure").get("message") == "; ".join(warnings)


def test_interaction_on_sparse_hair_is_warned(tmp_path) -> None:
    scene = tmp_path / "sparse.toml"
    scene.write_text(
        "[hair]\npreset='wisp'\nlength=0.1\nsegments=8\n"
        "[base]\nkind='explicit'\nroots=[[0,0,0],[0.1,0,0],[0.2,0,0]]\ndirections=[[0,0,-1]]\n"
        "[interaction]\n"
    )
    res = check(str(scene), "--seconds", "0.1")
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert any("strands per cell" in w and "[interaction]" in w for w in report["warnings"])
