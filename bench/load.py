"""Load: eight browser tabs and eight Zenoh subscribers (one stalled) on the default scene.

    uv run python -m bench.load [--scene head] [--seconds 10] [--cycles 2] [--tabs 8]
                                [--subscribers 8] [--clients idle|normal] [--json]

SCENE runs as `hairsim serve` runs it: a `server.loop.Loop` published by a `server.bus.Bus`
on a loopback peer session, with the browser view (`web.app.start_view`) in the same
process. Phases of --seconds alternate, --cycles times: *solo* (no page, no subscriber)
and *loaded*: --tabs pages of one headless Chromium showing the view (driven over the
DevTools protocol by `bench.cdp`; playwright, in this process, would decode every hair
update of every tab here, see there), and --subscribers processes reading every frame
they get from a ring channel, the last one stopped with SIGSTOP once subscribed, so it
stalls with its socket full. The figure is the loop's median frame rate loaded against
solo (target, issue 8: at least 95 %).

On this 2-core machine the clients share the cores with the loop. --clients idle (the
default) runs the browser and the subscribers under SCHED_IDLE (`chrt --idle 0`, which
every chromium process inherits; chromium resets the niceness of its renderer and GPU
processes, so `nice` does not hold it back), standing for clients on other machines:
what is left is what the clients cost the server itself (view updates, websocket and
Zenoh sends, a stalled peer). --clients normal measures the clients competing for the
same cores at the loop's priority.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

from bench.bench_service import SUBSCRIBER, _free_port, _tell
from bench.bench_view import CHROMIUM_ARGS

ROOT = Path(__file__).resolve().parents[1]
TARGET = 0.95


def _rate(loop: Any, seconds: float) -> float:
    f0, t0 = loop.frames, time.perf_counter()
    time.sleep(seconds)
    return (loop.frames - f0) / (time.perf_counter() - t0)


def _client_prefix(idle: bool) -> list[str]:
    """The command prefix that runs a client process under SCHED_IDLE (or as it is)."""
    return ["chrt", "--idle", "0"] if idle else []


def _open_tabs(browser: Any, url: str, tabs: int, timeout: float) -> tuple[list[Any], int]:
    """`tabs` pages on the view; how many show the page (its canvas) within `timeout`."""
    pages = [browser.new_page(url, width=800, height=600) for _ in range(tabs)]
    deadline = time.monotonic() + timeout  # for all the tabs together
    shown = 0
    for page in pages:
        left = max(1.0, deadline - time.monotonic())
        if page.wait_for("document.querySelector('canvas') !== null", timeout=left):
            shown += 1  # a starved tab is counted out; its load still applies
    return pages, shown


def run(
    scene: str,
    seconds: float,
    cycles: int,
    tabs: int,
    subscribers: int,
    idle: bool,
    view_process: bool = False,
) -> dict[str, Any]:
    from bench.cdp import Browser, BrowserError
    from server.bus import Bus, open_session
    from server.loop import Loop
    from sim.scene import load_scene
    from sim.simulation import Simulation
    from web.app import start_view

    sim = Simulation(load_scene(scene))
    sim.warm_up()
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session(listen=[endpoint])
    loop = Loop(sim)
    bus = Bus(loop, session)
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    viewer: subprocess.Popen[str] | None = None
    if view_process:  # `hairsim serve --headless` + `hairsim view --connect` (its own process)
        view = None
        view_port = _free_port()
        viewer = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "view", "--connect", endpoint,
             "--name", loop.name, "--port", str(view_port)],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        assert viewer.stdout is not None
        viewer.stdout.readline()  # "hairsim view: URL ..."
        url = f"http://127.0.0.1:{view_port}"
    else:  # as `hairsim serve` runs it: the view in the loop's process
        view = start_view(loop, port=0)
        url = view.url
    command = [*_client_prefix(idle), sys.executable, "-c", textwrap.dedent(SUBSCRIBER)]
    children = [
        subprocess.Popen(
            [*command, endpoint, bus.keys.frame],
            cwd=ROOT,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(subscribers)
    ]
    for child in children:
        assert child.stdout is not None
        child.stdout.readline()  # "ready": started, not subscribed
    stalled = children[-1] if children else None
    solo: list[float] = []
    loaded: list[float] = []
    shown: list[int] = []
    received: list[list[float]] = []
    dropped0 = bus.sink.dropped
    try:
        loop.start()
        time.sleep(2.0)
        with Browser(CHROMIUM_ARGS, prefix=_client_prefix(idle)) as browser:
            for cycle in range(cycles):
                print(f"load: cycle {cycle + 1}/{cycles} solo", file=sys.stderr, flush=True)
                solo.append(_rate(loop, seconds))
                print(f"load: cycle {cycle + 1}/{cycles} loaded", file=sys.stderr, flush=True)
                pages, n = _open_tabs(browser, url, tabs, timeout=60.0)
                shown.append(n)
                print(f"load: {n}/{tabs} tabs show the page", file=sys.stderr, flush=True)
                _tell(children[:-1], "on")
                if stalled is not None:
                    _tell([stalled], "on")
                    stalled.send_signal(signal.SIGSTOP)
                time.sleep(1.0)  # subscriptions and pages settle
                loaded.append(_rate(loop, seconds))
                if stalled is not None:
                    stalled.send_signal(signal.SIGCONT)
                counts = [json.loads(a) for a in _tell(children, "off")]
                received.append([c["frames"] / (seconds + 1.0) for c in counts])
                print(
                    f"load: {loaded[-1]:.1f} fps loaded, {solo[-1]:.1f} solo",
                    file=sys.stderr,
                    flush=True,
                )
                # the starved tabs close only once the loop leaves them CPU: pause it
                loop.submit_command({"pause": True})
                for page in pages:
                    try:
                        page.close()
                    except BrowserError:
                        pass  # closed with the browser at the end
                loop.submit_command({"resume": True})
                time.sleep(1.0)
    finally:
        if view is not None:
            view.close()
        if viewer is not None:
            viewer.send_signal(signal.SIGINT)
            try:
                viewer.wait(10)
            except subprocess.TimeoutExpired:
                viewer.kill()
        loop.stop()
        bus.close()
        for child in children:
            try:
                child.send_signal(signal.SIGCONT)
                child.communicate("quit\n", timeout=5)
            except (subprocess.TimeoutExpired, ValueError, OSError):
                child.kill()
        session.close()
    fps_solo, fps_loaded = statistics.median(solo), statistics.median(loaded)
    return {
        "scene": sim.spec.name,
        "strands": sim.model.strand_count,
        "vertices": sim.model.vertex_count,
        "tabs": tabs,
        "tabs_showing_the_scene": shown,
        "subscribers": subscribers,
        "stalled_subscribers": 1 if subscribers else 0,
        "clients": "idle" if idle else "normal",
        "seconds": seconds,
        "cycles": cycles,
        "fps_solo": solo,
        "fps_loaded": loaded,
        "fps_solo_median": fps_solo,
        "fps_loaded_median": fps_loaded,
        "held_fraction": fps_loaded / fps_solo if fps_solo > 0 else 0.0,
        "target_fraction": TARGET,
        "subscriber_fps": [statistics.median(col) for col in zip(*received, strict=True)],
        "bus_frames_dropped": bus.sink.dropped
        - dropped0,  # replaced before the Zenoh put took them
        "view_process": view_process,
        "view_updates": view.updates if view is not None else None,
        "load_average": os.getloadavg(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="head")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--cycles", type=int, default=2)
    p.add_argument("--tabs", type=int, default=8)
    p.add_argument("--subscribers", type=int, default=8)
    p.add_argument(
        "--clients",
        choices=("idle", "normal"),
        default="idle",
        help="the clients' scheduling: SCHED_IDLE (standing for other machines) or as the loop",
    )
    p.add_argument(
        "--view-process",
        action="store_true",
        help="the view in a process of its own (hairsim view --connect), not the loop's",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    r = run(
        args.scene, args.seconds, args.cycles, args.tabs, args.subscribers,
        args.clients == "idle",
        view_process=args.view_process,
    )  # fmt: skip
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        for key, value in r.items():
            print(f"{key:24s} {value}")
    return 0 if r["held_fraction"] >= TARGET else 1


if __name__ == "__main__":
    sys.exit(main())
