"""Service benchmark: what publishing costs the loop, and control-to-frame latency.

    uv run python -m bench.bench_service [--scene head] [--seconds 4] [--subscribers 3]
                                         [--cycles 3] [--json]

SCENE runs in a `server.loop.Loop` published by a `server.bus.Bus` on a loopback peer
session. --subscribers processes are started first (idle); then --cycles times: a phase
of --seconds with no subscriber, and one with all of them subscribed (ring channel of 2,
every frame decoded). Alternating phases expose both to the same drifts of a shared
machine; the slowdown compares the median loop frame rate of the two kinds (the loop runs
flat out when the scene cannot keep real time, so its frame rate is the measure of its
cost; at real time it is the rate it holds). Publish cost is the Zenoh put's wall time
per frame on the bus's sink thread (off the loop's thread). Last, `hairsim probe` (with
every subscriber on) times control-to-frame latency with a ping every 0.25 s.

Targets (issue 5): at most 5 % slowdown with three subscribers; latency at most two frames.
The machine's cores are shared by the loop, the sink thread and the subscribers: on two
cores the subscribers' own decoding competes with the loop for CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

SUBSCRIBER = """
import json, sys, threading, time
from server.bus import RingSubscriber, open_session
from sim.frame import decode_frame
session = open_session(connect=[sys.argv[1]])
key = sys.argv[2]
state = {"sub": None, "frames": 0, "bytes": 0}
lock = threading.Lock()

def read():
    while True:
        with lock:
            sub = state["sub"]
        if sub is None:
            time.sleep(0.05)
            continue
        sample = sub.recv(0.1)  # sleeps until a frame comes
        if sample is None:
            continue
        data = sample.payload.to_bytes()
        decode_frame(data)
        state["frames"] += 1
        state["bytes"] += len(data)

threading.Thread(target=read, daemon=True).start()
print("ready", flush=True)
for line in sys.stdin:  # "on": subscribe, "off": unsubscribe and report, "quit"
    word = line.strip()
    if word == "on":
        with lock:
            state["frames"] = state["bytes"] = 0
            state["sub"] = RingSubscriber(session, key, capacity=2)
        print("on", flush=True)
    elif word == "off":
        with lock:
            state["sub"].close()
            state["sub"] = None
        print(json.dumps({"frames": state["frames"], "bytes": state["bytes"]}), flush=True)
    elif word == "quit":
        break
session.close()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _phase(loop: Any, bus: Any, seconds: float) -> dict[str, float]:
    """Loop figures over `seconds` of wall time."""
    frames0, time0, wall0 = loop.frames, loop.last_frame.time, time.perf_counter()
    busy0, sent0 = bus.sink.busy_s, bus.frames_sent
    time.sleep(seconds)
    frames1, time1, wall1 = loop.frames, loop.last_frame.time, time.perf_counter()
    busy1, sent1 = bus.sink.busy_s, bus.frames_sent
    wall = wall1 - wall0
    sent = max(sent1 - sent0, 1)
    return {
        "fps": (frames1 - frames0) / wall,
        "rtf": (time1 - time0) / wall,
        "ms_per_frame": 1e3 * wall / max(frames1 - frames0, 1),
        "publish_ms": 1e3 * (busy1 - busy0) / sent,
    }


def _tell(children: list[subprocess.Popen[str]], word: str) -> list[str]:
    """Send a word to every subscriber process; their one-line answers."""
    for child in children:
        assert child.stdin is not None
        child.stdin.write(word + "\n")
        child.stdin.flush()
    answers = []
    for child in children:
        assert child.stdout is not None
        answers.append(child.stdout.readline().strip())
    return answers


def run(scene: str, seconds: float, subscribers: int, cycles: int) -> dict[str, Any]:
    from server.bus import Bus, open_session
    from server.loop import Loop
    from sim.scene import load_scene
    from sim.simulation import Simulation

    t0 = time.perf_counter()
    sim = Simulation(load_scene(scene))
    sim.warm_up()
    build_s = time.perf_counter() - t0
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session(listen=[endpoint])
    loop = Loop(sim)
    bus = Bus(loop, session)
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    result: dict[str, Any] = {
        "scene": sim.spec.name,
        "strands": sim.model.strand_count,
        "vertices": sim.model.vertex_count,
        "target_fps": 1.0 / sim.frame_dt,
        "build_s": build_s,
        "subscribers": subscribers,
        "cycles": cycles,
        "load_average": os.getloadavg(),
    }
    children: list[subprocess.Popen[str]] = []
    try:
        for _ in range(subscribers):
            children.append(
                subprocess.Popen(
                    [sys.executable, "-c", textwrap.dedent(SUBSCRIBER), endpoint, bus.keys.frame],
                    cwd=ROOT,
                    env=env,
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    text=True,
                )
            )
        for child in children:
            assert child.stdout is not None
            child.stdout.readline()  # "ready": started, not subscribed
        loop.start()
        time.sleep(2.0)  # settle
        off, on, received = [], [], []
        for _ in range(cycles):  # alternate, so that drifts of the machine hit both alike
            off.append(_phase(loop, bus, seconds))
            _tell(children, "on")
            time.sleep(0.3)  # subscriptions reach the publisher
            on.append(_phase(loop, bus, seconds))
            counts = [json.loads(a) for a in _tell(children, "off")]
            received.append([c["frames"] / (seconds + 0.3) for c in counts])
        # latency, with every subscriber on
        _tell(children, "on")
        probe = subprocess.run(
            [sys.executable, "-m", "server.cli", "probe", "--connect", endpoint,
             "--name", loop.name, "--seconds", str(max(seconds, 4.0)), "--compact"],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=seconds + 60,
        )  # fmt: skip
        probe_result = json.loads(probe.stdout) if probe.stdout.strip() else {"error": probe.stderr}
        _tell(children, "off")
    finally:
        loop.stop()
        bus.close()
        for child in children:
            try:
                child.communicate("quit\n", timeout=5)
            except (subprocess.TimeoutExpired, ValueError, OSError):
                child.kill()
        session.close()

    def median(rows: list[dict[str, float]], key: str) -> float:
        return statistics.median(r[key] for r in rows)

    fps_off, fps_on = median(off, "fps"), median(on, "fps")
    result.update(
        {
            "off": off,
            "on": on,
            "fps_off": fps_off,
            "fps_on": fps_on,
            "ms_per_frame_off": median(off, "ms_per_frame"),
            "ms_per_frame_on": median(on, "ms_per_frame"),
            "publish_ms_off": median(off, "publish_ms"),
            "publish_ms_on": median(on, "publish_ms"),
            "slowdown_pct": 100.0 * (fps_off - fps_on) / fps_off,
            "subscriber_fps": [statistics.median(col) for col in zip(*received, strict=True)],
            "bytes_per_frame": probe_result.get("bytes_per_frame"),
            "probe": probe_result,
        }
    )
    return result


def table(r: dict[str, Any]) -> str:
    """The figures as a Markdown table."""
    p = r["probe"] or {}
    rows = [
        "| subscribers | loop fps | ms/frame | real-time factor | publish ms/frame (sink thread) |",
        "|---:|---:|---:|---:|---:|",
    ]
    for i, (off, on) in enumerate(zip(r["off"], r["on"], strict=True), start=1):
        for n, ph in ((0, off), (r["subscribers"], on)):
            rows.append(
                f"| {n} (cycle {i}) | {ph['fps']:.2f} | {ph['ms_per_frame']:.1f} | "
                f"{ph['rtf']:.3f} | {ph['publish_ms']:.2f} |"
            )
    lines = [
        f"{r['scene']}: {r['strands']} strands, {r['vertices']} vertices, target "
        f"{r['target_fps']:g} Hz, {r['bytes_per_frame']:.0f} bytes/frame; load average "
        f"{r['load_average'][0]:.1f} at the start",
        "",
        *rows,
        "",
        f"median loop fps: {r['fps_off']:.2f} without, {r['fps_on']:.2f} with "
        f"{r['subscribers']} subscribers: slowdown {r['slowdown_pct']:.1f} % (target <= 5 %)",
        "subscribers received (median per process): "
        + ", ".join(f"{fps:.1f}" for fps in r["subscriber_fps"])
        + " frames/s",
    ]
    if p.get("latency_ms_median") is not None:
        lines.append(
            f"control-to-frame latency (probe, all subscribers on): median "
            f"{p['latency_ms_median']:.1f} ms, max {p['latency_ms_max']:.1f} ms over "
            f"{p['latency_samples']} pings = {p['latency_frames_median']:.2f} frames at the "
            f"rate the probe saw ({p['fps']:.1f} fps; target <= 2 frames)"
        )
    elif p:
        lines.append(f"probe failed: {p.get('error', p)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="head", help="scene (default head)")
    parser.add_argument("--seconds", type=float, default=4.0, help="[s] per phase (default 4)")
    parser.add_argument("--subscribers", type=int, default=3, help="subscriber processes")
    parser.add_argument("--cycles", type=int, default=3, help="off/on phase pairs (default 3)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    result = run(args.scene, args.seconds, args.subscribers, args.cycles)
    print(json.dumps(result, indent=2) if args.json else table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
