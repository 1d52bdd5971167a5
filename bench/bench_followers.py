"""Follower strands (#23): their cost a frame beside the frame's, the loop's pace, the
bytes of a frame and of `info`, and the README pictures of the head with and without.

    uv run python -m bench.bench_followers [--frames 240] [--json]
    uv run python -m bench.bench_followers --pictures DIR   (docs/img/followers_{0,8}.png)

Part 1, in one run on the shipped head scene (2,000 guides x 25 masses, followers = 9):
after 1 s of gusts to settle, each of FRAMES frames is stepped and timed
(`Simulation.step_frame`: the guides), then its followers (`Simulation.follower_pos`,
the follower stage, timed by the simulation), and the stage again in its two halves (the
interpolation kernel, then the collider's push-out, wall time and the process's CPU
time), at 1 and 2 Numba threads; medians. The same scene with followers = 0 is timed alike, and
both frames are encoded (float32 wire) to compare their sizes; `info` is measured as
JSON bytes.

Part 2, the real `server.loop.Loop` on the shipped head for SECONDS (no view: it
publishes guides and computes no followers): frames per second against its 60 Hz
target, late frames, ms a frame.

--pictures: the head after 2 s of gusts with 0 and 8 followers per guide, drawn by the
real `web.app.View` at full detail (its level pinned at 0) in headless chromium
(software WebGL, DESIGN §6), 1000 x 700.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from typing import Any

import numba
import numpy as np

from sim.control import quat_to_matrix
from sim.frame import encode_frame
from sim.scene import load_scene
from sim.simulation import Simulation


def _head(followers: int | None = None) -> Simulation:
    spec = load_scene("head")
    if followers is not None:
        spec = spec.with_hair(followers=followers)
    sim = Simulation(spec)
    sim.warm_up()
    for _ in range(60):  # 1 s of gusts
        sim.step_frame()
    return sim


def _halves(sim: Simulation) -> tuple[float, float]:
    """[s] the follower stage's interpolation and push-out, timed apart, once."""
    f, st = sim.followers, sim.state
    assert f is not None
    R = quat_to_matrix(st.base_quat)
    t0 = time.perf_counter()
    f.interpolate(st.vertex_pos, R)
    t1 = time.perf_counter()
    f.push_out(R, np.asarray(st.base_pos, dtype=np.float64))
    return t1 - t0, time.perf_counter() - t1


def measure_engine(frames: int) -> dict[str, Any]:
    """Part 1 (module docstring)."""
    from server.loop import info_json

    out: dict[str, Any] = {"frames": frames}
    with_f, without = _head(), _head(0)
    assert with_f.followers is not None
    b = with_f.followers.binding
    out["guides"] = with_f.model.strand_count
    out["drawn_strands"] = with_f.model.strand_count + b.follower_count
    out["follower_vertices"] = b.vertex_count
    previous = numba.get_num_threads()
    try:
        for threads in (1, 2):
            numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
            frame_s, follow_s, interp_s, push_s, plain_s, cpu_s = [], [], [], [], [], []
            for _ in range(frames):
                t0 = time.perf_counter()
                with_f.step_frame()
                frame_s.append(time.perf_counter() - t0)
                assert with_f.follower_pos is not None  # stage 5, timed by the simulation
                follow_s.append(with_f.stats.follower_seconds)
                c0 = time.process_time()
                a, p = _halves(with_f)
                cpu_s.append(time.process_time() - c0)
                interp_s.append(a)
                push_s.append(p)
                t0 = time.perf_counter()
                without.step_frame()
                plain_s.append(time.perf_counter() - t0)
            out[f"threads_{threads}"] = {
                "ms_frame": 1e3 * float(np.median(frame_s)),
                "ms_followers": 1e3 * float(np.median(follow_s)),
                "ms_interpolate": 1e3 * float(np.median(interp_s)),
                "ms_push_out": 1e3 * float(np.median(push_s)),
                # the process's CPU time over both halves (all threads): wall time above it
                # is time the other jobs on the machine took
                "cpu_ms_followers": 1e3 * float(np.median(cpu_s)),
                # the stage over the frame and the stage together (a drawn frame's cost)
                "followers_share": float(np.median(np.divide(follow_s, np.add(frame_s, follow_s)))),
                "ms_frame_without_followers": 1e3 * float(np.median(plain_s)),
            }
    finally:
        numba.set_num_threads(previous)
    out["frame_bytes"] = len(encode_frame(with_f.frame(), dtype="float32"))
    out["frame_bytes_without_followers"] = len(encode_frame(without.frame(), dtype="float32"))
    out["info_bytes"] = len(json.dumps(info_json(with_f, name="b"), separators=(",", ":")))
    out["info_bytes_without_followers"] = len(
        json.dumps(info_json(without, name="b"), separators=(",", ":"))
    )
    m = with_f.measure()
    out["follower_max_penetration_m"] = m["follower_max_penetration"]
    return out


def measure_loop(seconds: float) -> dict[str, Any]:
    """Part 2 (module docstring)."""
    from server.loop import Loop

    loop = Loop(Simulation(load_scene("head")), name="bench", warm_up=True)
    loop.start()
    try:
        time.sleep(2.0)
        f0, l0, t0 = loop.frames, loop.late_frames, time.perf_counter()
        ms = []
        end = t0 + seconds
        while time.perf_counter() < end:
            time.sleep(0.5)
            ms.append(loop.stats()["ms_per_frame"])
        f1, l1, t1 = loop.frames, loop.late_frames, time.perf_counter()
    finally:
        loop.stop()
    return {
        "seconds": t1 - t0,
        "fps": (f1 - f0) / (t1 - t0),
        "target_fps": 1.0 / loop.period,
        "late_frames": l1 - l0,
        "ms_per_frame_median": float(np.median(ms)),
    }


def pictures(directory: str, seconds: float = 20.0) -> list[str]:
    """--pictures (module docstring): followers_0.png and followers_8.png in `directory`."""
    from pathlib import Path

    from playwright.sync_api import sync_playwright

    from bench.bench_view import CHROMIUM_ARGS, FrameFeeder
    from web.app import View
    from web.pages import DetailPolicy

    def full(count: int, start: int) -> DetailPolicy:  # level 0, never steps
        return DetailPolicy(count, 0, slow_s=1e6, fast_s=1e-9, stall_s=1e7)

    out = []
    Path(directory).mkdir(parents=True, exist_ok=True)
    for followers in (0, 8):
        spec = load_scene("head").with_hair(followers=followers)
        sim = Simulation(replace(spec, wind=replace(spec.wind, turbulence=0.0)))
        sim.warm_up()
        for _ in range(120):
            sim.step_frame()
        feeder = FrameFeeder(sim, [sim.frame()], rate=2.0)
        view = View(feeder, port=0, detail_policy=full, start_segments=10**9)
        feeder.start()
        path = str(Path(directory) / f"followers_{followers}.png")
        try:
            with sync_playwright() as p:
                import shutil

                exe = shutil.which("chromium")
                browser = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1000, "height": 700})
                page.goto(view.url, timeout=60_000)
                page.get_by_text("This page:").first.wait_for(timeout=60_000)
                deadline = time.monotonic() + 120.0
                while time.monotonic() < deadline and not any(
                    s["updates"] >= 2 for s in view.page_stats()
                ):
                    time.sleep(0.5)
                time.sleep(seconds)
                page.screenshot(path=path, timeout=120_000)
                browser.close()
        finally:
            view.close()
            feeder.stop()
        out.append(path)
        print(f"{path}: {sim.model.strand_count} guides, {followers} followers each",
              file=sys.stderr)  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_followers", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--seconds", type=float, default=10.0, help="part 2: the loop's run")
    ap.add_argument("--pictures", metavar="DIR", help="take the README pictures into DIR")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.pictures:
        pictures(args.pictures)
        return 0
    results = {"engine": measure_engine(args.frames), "loop": measure_loop(args.seconds)}
    print(json.dumps(results) if args.json else json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
