"""Browser-view benchmark: hair updates per second arriving in a real page, and their cost.

    uv run python -m bench.bench_view [--strands 2000] [--vertices 32] [--followers 0]
        [--seconds 10] [--json]
    uv run python -m bench.bench_view --first-page [SCENE] [--runs 3] [--json]
    uv run python -m bench.bench_view --levels [--seconds 10] [--json]
    uv run python -m bench.bench_view --screenshot SCENE OUT.png   (README pictures)

Part 1, the view path alone at full detail (the page's level pinned at 0): frames of an
ellipsoid head with STRANDS x VERTICES (recorded from a short run, then offered in a
cycle at 60 Hz by a feeder thread, so
the figure does not depend on how fast the engine is on this machine) go to a `View`;
headless Debian chromium (software WebGL, flags of DESIGN §6), driven over the DevTools
protocol by `bench.cdp` (not playwright, which copies every websocket frame the page
gets to its driver), opens the page. An init script counts, inside the page, the
websocket messages and bytes that arrive (in viser's websocket worker, against the
worker's clock) and the animation frames drawn (requestAnimationFrame). Reported: hair
updates per second arriving in the page (messages at least half the size of one
update), bytes per update, the rendered frame rate, and the server-side cost of one
update: the wall time of `View.draw` (spline sampling, segments, colours when due,
viser's copies) and the Python process's CPU time per update (that plus viser's
serialisation and socket writes on its event-loop thread).

Part 2, loop slowdown: the real `server.loop.Loop` on the same scene, measured alone,
with a view attached (no page), and with the view and one page, for SECONDS each;
reported as frames per second and ms per frame.

--first-page, what a new user sees: `hairsim serve SCENE --port 0` as a child process
(as `bash scripts/start` runs it), then headless chromium (software WebGL) opens the
URL it prints. Reported against the moment the URL was printed: the page's panel
complete (every label of `tests.web.test_first_page.PANEL_LABELS` in the page), the first
screenshot with hair over the head (`tests.web.test_first_page.hair_share`, the head's box
projected with the page's first camera), and then, once a second for 30 s, the page's
own line of the stats folder (its level of detail and the hair updates it takes per
second).

--levels, the cost of each level of detail: recorded frames of the default head (no
engine in the way) offered at 60 Hz to a `View` whose pages keep one level (their
`DetailPolicy` never steps); for each level in turn a fresh page (CDP, 1000 x 700) is
measured for SECONDS: the hair updates it takes per second and their mean time
(send to the page's answer), as the view counts them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import threading
import time
from typing import Any

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]

# Counts websocket messages (and their sizes) and rendered frames inside the page.
COUNTER_JS = """
(() => {
  const stats = { hair: 0, points: 0, pointsBytes: 0, raf: 0, types: {},
                  ws: { messages: 0, bytes: 0, big: 0, t: 0 } };
  window.__hairsim = stats;
  // Runs first inside viser's websocket worker: counts what arrives on the socket.
  const prelude = `
    const __c = { messages: 0, bytes: 0, big: 0 };
    const __WS = self.WebSocket;
    self.WebSocket = function (...a) {
      const ws = new __WS(...a);
      ws.addEventListener("message", (e) => {
        const n = e.data.byteLength || e.data.size || 0;
        __c.messages += 1; __c.bytes += n; if (n >= ${BIG_BYTES}) __c.big += 1;
      });
      return ws;
    };
    self.WebSocket.prototype = __WS.prototype;
    Object.assign(self.WebSocket, __WS);
    setInterval(() => {  // t: the worker's clock when it counted (the page may read it late)
      __c.t = performance.now();
      self.postMessage({ type: "__hairsim_counts", counts: __c });
    }, 200);
  `;
  const Native = window.Worker;
  window.Worker = function (url, options) {
    const module = options && options.type === "module";
    const body = prelude + (module ? `import(${JSON.stringify(String(url))});`
                                   : `importScripts(${JSON.stringify(String(url))});`);
    const wrapped = URL.createObjectURL(new Blob([body], { type: "text/javascript" }));
    const w = new Native(wrapped, options);
    w.addEventListener("message", (ev) => {
      const d = ev.data;
      if (!d) return;
      if (d.type === "__hairsim_counts") { stats.ws = d.counts; return; }
      if (d.type !== "message_batch") return;
      for (const m of d.messages) {
        const t = m.type || "?";
        stats.types[t] = (stats.types[t] || 0) + 1;
        const p = m.updates && m.updates.points;
        if (p && p.byteLength !== undefined) {
          stats.points += 1;
          stats.pointsBytes += p.byteLength;
          if (m.name === "/hair/part_0") stats.hair += 1;
        }
      }
    });
    return w;
  };
  window.Worker.prototype = Native.prototype;
  const tick = () => { stats.raf += 1; requestAnimationFrame(tick); };
  requestAnimationFrame(tick);
})();
"""


def counter_js(big_bytes: int) -> str:
    """The page's counter script; socket messages of at least `big_bytes` count as hair."""
    return COUNTER_JS.replace("${BIG_BYTES}", str(int(big_bytes)))


def bench_scene_text(strands: int, vertices: int, followers: int = 0) -> str:
    """The head scene with `strands` simulated strands of `vertices` masses, each drawn
    with `followers` follower strands."""
    from sim.scene import SCENES_DIR

    text = (SCENES_DIR / "head.toml").read_text()
    text = text.replace("strand_count = 2000", f"strand_count = {strands}")
    text = text.replace("followers = 9", f"followers = {followers}")
    return text.replace("segments = 24", f"segments = {vertices - 1}")


def make_simulation(strands: int, vertices: int, followers: int = 0) -> Any:
    import tomllib

    from sim.scene import SCENES_DIR, parse_scene
    from sim.simulation import Simulation

    text = bench_scene_text(strands, vertices, followers)
    spec = parse_scene(
        tomllib.loads(text), name="bench", source=SCENES_DIR / "head.toml", text=text
    )
    sim = Simulation(spec)
    sim.warm_up()
    return sim


class FrameFeeder:
    """A view source that offers pre-recorded frames at a fixed rate (no engine in the way)."""

    def __init__(self, sim: Any, frames: list[Any], rate: float) -> None:
        from server.loop import info_json
        from server.sinks import FanOut

        self.sim = sim
        self.frames = frames
        self.rate = rate
        self.sinks = FanOut()
        self.offered = 0
        self._info = info_json(sim, name="bench")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / self.rate
        nxt = time.perf_counter()
        i = 0
        while not self._stop.is_set():
            self.sinks.offer(self.frames[i % len(self.frames)], b"")
            self.offered += 1
            i += 1
            nxt += period
            delay = nxt - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                nxt = time.perf_counter()

    def info(self) -> dict[str, Any]:
        return self._info

    def stats(self) -> dict[str, Any]:
        return {"fps": self.rate, "strands": int(self.sim.model.strand_count)}

    def submit_command(self, obj: dict[str, Any]) -> dict[str, Any]:
        return {"ok": False, "error": "benchmark source takes no commands"}

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


def _launch() -> Any:
    """Headless Debian chromium over the DevTools protocol (`bench.cdp`: playwright would
    copy every hair update the page receives to its driver and to this process)."""
    from bench.cdp import Browser, BrowserError

    try:
        return Browser(CHROMIUM_ARGS)
    except BrowserError as exc:
        raise SystemExit(f"bench_view: {exc}") from None


COUNTS_JS = (
    "(() => { const s = window.__hairsim; return {hair: s.hair, points: s.points, "
    "bytes: s.pointsBytes, raf: s.raf, t: performance.now(), "
    "types: s.types, ws: {...s.ws}}; })()"
)
HAIR_ARRIVED_JS = "window.__hairsim !== undefined && window.__hairsim.hair > 2"


def _counted_page(browser: Any, url: str, size: tuple[int, int], big_bytes: int) -> Any:
    """A page on the view with the counter script, once hair updates arrive (60 s)."""
    page = browser.new_page(url, width=size[0], height=size[1], init_script=counter_js(big_bytes))
    if not page.wait_for(HAIR_ARRIVED_JS, timeout=60.0):
        raise SystemExit("bench_view: the page got no hair updates within 60 s")
    return page


def _page_counts(page: Any) -> dict[str, Any]:
    return dict(page.evaluate(COUNTS_JS))


def measure_view(
    strands: int,
    vertices: int,
    seconds: float,
    spline_factor: int,
    viewport: tuple[int, int] = (1000, 700),
    followers: int = 0,
) -> dict[str, Any]:
    """Part 1: updates/s arriving in the page, bytes per update, rendered fps, server cost
    (with `followers` per guide: the view rebuilds and draws them too)."""
    from web.app import View

    sim = make_simulation(strands, vertices, followers)
    frames = [sim.step_frame() for _ in range(30)]
    feeder = FrameFeeder(sim, frames, rate=60.0)
    from web.pages import DetailPolicy

    def full(count: int, start: int) -> DetailPolicy:  # the full path: level 0, never steps
        return DetailPolicy(count, 0, slow_s=1e6, fast_s=1e-9, stall_s=1e7)

    view = View(feeder, port=0, spline_factor=spline_factor, detail_policy=full)
    assert view.levels is not None
    geometry = view.levels.level(0).geometry
    update_bytes = geometry.segment_count * 2 * 3 * 4
    feeder.start()
    try:
        with _launch() as browser:
            page = _counted_page(browser, view.url, viewport, update_bytes // 2)
            time.sleep(2.0)  # past the initial scene
            a = _page_counts(page)
            u0, s0, w0 = view.updates, view.update_seconds, time.perf_counter()
            c0 = time.process_time()
            time.sleep(seconds)
            c1 = time.process_time()
            u1, s1, w1 = view.updates, view.update_seconds, time.perf_counter()
            b = _page_counts(page)
    finally:
        view.close()
        feeder.stop()
    # the socket counts against the worker's own clock: the page's main thread renders for
    # seconds at a time in software WebGL, and reads them (and takes its batches) late
    span = (b["t"] - a["t"]) / 1000.0
    ws_span = (b["ws"]["t"] - a["ws"]["t"]) / 1000.0
    hair = b["hair"] - a["hair"]
    return {
        "strands": strands,
        "followers_per_guide": followers,
        "drawn_strands": view.levels.strand_count,
        "vertices": vertices,
        "spline_factor": spline_factor,
        "viewport": list(viewport),
        "segments": int(geometry.segment_count),
        "nodes": len(geometry.node_slices),
        "offered_per_s": 60.0,
        "sent_per_s": (u1 - u0) / (w1 - w0),
        "server_ms_per_update": 1e3 * (s1 - s0) / max(u1 - u0, 1),
        "process_cpu_ms_per_update": 1e3 * (c1 - c0) / max(u1 - u0, 1),
        "process_cpu_cores": (c1 - c0) / (w1 - w0),
        "points_bytes_per_update": update_bytes,
        # arriving in the page: hair messages on the socket, counted in viser's worker
        "page_hair_updates_per_s": (b["ws"]["big"] - a["ws"]["big"]) / ws_span,
        "socket_messages_per_s": (b["ws"]["messages"] - a["ws"]["messages"]) / ws_span,
        "socket_bytes_per_s": (b["ws"]["bytes"] - a["ws"]["bytes"]) / ws_span,
        "page_points_bytes_per_update": (b["bytes"] - a["bytes"]) / max(hair, 1),
        "rendered_fps": (b["raf"] - a["raf"]) / span,
        "message_types": b["types"],
        "seconds": span,
    }


def _loop_rate(loop: Any, seconds: float) -> dict[str, float]:
    f0, t0 = loop.frames, time.perf_counter()
    s0, c0 = loop.sim.stats.wall_seconds, time.process_time()
    time.sleep(seconds)
    f1, t1 = loop.frames, time.perf_counter()
    s1, c1 = loop.sim.stats.wall_seconds, time.process_time()
    return {
        "fps": (f1 - f0) / (t1 - t0),
        "process_cpu_cores": (c1 - c0) / (t1 - t0),
        "ms_per_frame": 1e3 * (s1 - s0) / max(f1 - f0, 1),
        "slow_offers": int(loop.sinks.slow_offers),
    }


def measure_loop(
    strands: int, vertices: int, seconds: float, spline_factor: int, followers: int = 0
) -> dict[str, Any]:
    """Part 2: the loop's frame rate alone, with a view, and with a view and one page."""
    from server.loop import Loop
    from web.app import View

    sim = make_simulation(strands, vertices, followers)
    loop = Loop(sim, name="bench")
    loop.start()
    out: dict[str, Any] = {"strands": strands, "vertices": vertices, "target_fps": 1 / loop.period}
    try:
        time.sleep(1.0)
        out["alone"] = _loop_rate(loop, seconds)
        view = View(loop, port=0, spline_factor=spline_factor)
        try:
            time.sleep(1.0)
            out["with_view"] = _loop_rate(loop, seconds)
            with _launch() as browser:
                page = _counted_page(browser, view.url, (1000, 700), 1_000_000)
                time.sleep(1.0)
                a = _page_counts(page)
                out["with_page"] = _loop_rate(loop, seconds)
                b = _page_counts(page)
                span = (b["t"] - a["t"]) / 1000.0
                out["with_page"]["page_rendered_fps"] = (b["raf"] - a["raf"]) / span
                out["with_page"]["view_updates_per_s"] = view.updates_per_second()
        finally:
            view.close()
    finally:
        loop.stop()
    alone = out["alone"]["fps"]
    for key in ("with_view", "with_page"):
        out[key]["slowdown_pct"] = 100.0 * (1.0 - out[key]["fps"] / alone) if alone else 0.0
    return out


def _serve(scene: str) -> tuple[Any, str, float]:
    """`hairsim serve SCENE --port 0` as a child process; (process, URL, monotonic time the
    URL was printed). The process is the test suite's (`tests.processes.Proc`)."""
    from tests.processes import Proc

    proc = Proc("serve", scene, "--port", "0", "--name", f"bench-{scene}")
    try:
        line = proc.wait_line("view: ", timeout=300)
    except AssertionError as exc:
        proc.stop()
        raise SystemExit(f"bench_view: {exc}") from None
    return proc, line.split()[1], time.monotonic()


PAGE_LINE_JS = (
    "(() => { const t = document.body ? document.body.innerText : ''; "
    "const m = t.match(/This page:[^\\n]*/); return m ? m[0] : null; })()"
)


def first_page(
    scene: str, *, follow: float = 30.0, size: tuple[int, int] = (1000, 700)
) -> dict[str, Any]:
    """One first page: seconds from the URL to the panel and to hair over the head, then
    the page's level and updates/s once a second for `follow` seconds."""
    import base64
    import re

    from tests.web.test_first_page import PANEL_LABELS, hair_share, head_box

    box = head_box(*size) if scene == "head" else None
    proc, url, printed = _serve(scene)
    out: dict[str, Any] = {"scene": scene, "viewport": list(size), "box": box}
    try:
        with _launch() as browser:
            page = browser.new_page(url, width=size[0], height=size[1])
            end = printed + 60.0
            panel = hair = None
            while (panel is None or (hair is None and box is not None)) and time.monotonic() < end:
                try:
                    text = page.evaluate("document.body ? document.body.innerText : ''", timeout=10)
                except Exception:
                    continue
                if panel is None and all(label in text for label in PANEL_LABELS):
                    panel = time.monotonic() - printed
                if hair is None and box is not None and panel is not None:
                    try:
                        shot = browser.call(
                            "Page.captureScreenshot", {"format": "png"}, session=page.session,
                            timeout=30,
                        )  # fmt: skip
                    except Exception:
                        continue
                    png = base64.b64decode(shot["data"])
                    share = hair_share(png, box)
                    out["shots"] = out.get("shots", 0) + 1
                    if os.environ.get("BENCH_VIEW_SHOTS"):  # keep the pictures, to look at
                        folder = os.environ["BENCH_VIEW_SHOTS"]
                        with open(os.path.join(folder, f"shot_{out['shots']}.png"), "wb") as f:
                            f.write(png)
                    if share >= 0.25:
                        hair = time.monotonic() - printed
                        out["hair_share"] = share
                time.sleep(0.2)
            out["panel_s"], out["hair_s"] = panel, hair
            timeline = []
            for _ in range(int(follow)):
                time.sleep(1.0)
                try:
                    line = page.evaluate(PAGE_LINE_JS, timeout=10)
                except Exception:
                    line = None
                m = re.search(
                    r"([\d,]+) of ([\d,]+) strands, spline x(\d+) \(detail level (\d+);"
                    r".*?([\d.]+) updates/s",
                    line or "",
                )
                if m:
                    timeline.append({
                        "t": round(time.monotonic() - printed, 1),
                        "strands": int(m.group(1).replace(",", "")),
                        "spline_factor": int(m.group(3)),
                        "level": int(m.group(4)),
                        "updates_per_s": float(m.group(5)),
                    })  # fmt: skip
            out["timeline"] = timeline
    finally:
        proc.stop()
    return out


def measure_levels(seconds: float, size: tuple[int, int] = (1000, 700)) -> list[dict[str, Any]]:
    """Per level of the default head: hair updates/s a page takes and their mean time."""
    from sim.scene import SCENES_DIR, load_scene
    from sim.simulation import Simulation
    from web.app import View
    from web.pages import DetailPolicy

    sim = Simulation(load_scene(SCENES_DIR / "head.toml"))
    sim.warm_up()
    frames = [sim.step_frame() for _ in range(30)]
    feeder = FrameFeeder(sim, frames, rate=60.0)
    pinned = {"level": 0}

    def policy(count: int, start: int) -> DetailPolicy:  # never steps
        return DetailPolicy(count, pinned["level"], slow_s=1e6, fast_s=1e-9, stall_s=1e7)

    view = View(feeder, port=0, detail_policy=policy)
    levels = view.levels
    assert levels is not None
    feeder.start()
    rows = []
    try:
        with _launch() as browser:
            for level in range(levels.count - 1, -1, -1):  # cheapest first
                pinned["level"] = level
                page = browser.new_page(view.url, width=size[0], height=size[1])
                end = time.monotonic() + 60.0
                while time.monotonic() < end and not any(
                    p["updates"] >= 3 for p in view.page_stats()
                ):
                    time.sleep(0.2)
                (before,) = view.page_stats() or [None]
                time.sleep(seconds)
                (after,) = view.page_stats() or [None]
                page.close()
                time.sleep(1.0)
                if before is None or after is None:
                    rows.append({"level": level, "error": "no page"})
                    continue
                n0 = before["per_level"].get(level, {"updates": 0, "mean_s": None})
                n1 = after["per_level"].get(level, {"updates": 0, "mean_s": None})
                rows.append({
                    "level": level,
                    "strands": levels.strands_at(level),
                    "spline_factor": levels.level(level).spline_factor,
                    "segments": levels.segment_count(level),
                    "bytes_per_update": levels.segment_count(level) * 24,
                    "updates_per_s": (after["updates"] - before["updates"]) / seconds,
                    "mean_s": n1["mean_s"],
                    "counted": n1["updates"] - n0["updates"],
                })  # fmt: skip
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    finally:
        view.close()
        feeder.stop()
    return rows


def screenshot(
    scene: str, path: str, *, seconds: float = 20.0, width: int = 1200, height: int = 800
) -> None:
    """A README picture taken as a new user's first page is: `hairsim serve SCENE` (a
    child process), headless chromium with software WebGL (playwright, whose screenshot
    waits for the page to draw), the picture taken `seconds` after the URL was printed
    (the software-WebGL notice closed first). The simulation runs on; nothing is
    paused."""
    from playwright.sync_api import sync_playwright

    exe = shutil.which("chromium")
    if exe is None:
        raise SystemExit("bench_view: Debian chromium not found (apt-get install chromium)")
    proc, url, printed = _serve(scene)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url, timeout=60_000)
            page.get_by_text("This page:").first.wait_for(timeout=60_000)
            page.evaluate(
                """() => { for (const b of document.querySelectorAll('button')) { let p = b;
                for (let i = 0; i < 4 && p; i++) { p = p.parentElement;
                if (p && p.textContent.includes('Software WebGL') && p.textContent.length < 400)
                { b.click(); return; } } } }"""
            )
            time.sleep(max(0.0, printed + seconds - time.monotonic()))
            page.screenshot(path=path, timeout=120_000)
            line = page.evaluate(PAGE_LINE_JS)
            print(f"{path}: {time.monotonic() - printed:.1f} s after the URL; {line}")
            browser.close()
    finally:
        proc.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_view", description=__doc__.split("\n\n")[0])
    ap.add_argument("--strands", type=int, default=2000)
    ap.add_argument("--vertices", type=int, default=32)
    ap.add_argument("--followers", type=int, default=0, help="drawn followers per guide")
    ap.add_argument("--spline-factor", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--skip-loop", action="store_true", help="part 1 only")
    ap.add_argument(
        "--viewport",
        type=int,
        nargs=2,
        default=(1000, 700),
        metavar=("W", "H"),
        help="page size in pixels (software WebGL cost grows with it)",
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--screenshot", nargs=2, metavar=("SCENE", "OUT"), help="take a README picture")
    ap.add_argument(
        "--first-page", nargs="?", const="head", metavar="SCENE",
        help="time to the panel and to hair on a new page of `hairsim serve SCENE`",
    )  # fmt: skip
    ap.add_argument("--runs", type=int, default=1, help="--first-page: runs in a row")
    ap.add_argument("--levels", action="store_true", help="updates/s per level of detail")
    args = ap.parse_args(argv)
    if args.screenshot:
        screenshot(*args.screenshot)
        return 0
    if args.first_page or args.levels:
        found: dict[str, Any] = {}
        if args.first_page:
            found["first_page"] = []
            for _ in range(max(1, args.runs)):
                found["first_page"].append(first_page(args.first_page))
                print(json.dumps(found["first_page"][-1]), file=sys.stderr, flush=True)
        if args.levels:
            found["levels"] = measure_levels(args.seconds)
        print(json.dumps(found) if args.json else json.dumps(found, indent=2))
        return 0
    results: dict[str, Any] = {
        "view": measure_view(
            args.strands,
            args.vertices,
            args.seconds,
            args.spline_factor,
            tuple(args.viewport),
            args.followers,
        )
    }
    print(json.dumps(results["view"]), file=sys.stderr, flush=True)
    if not args.skip_loop:
        results["loop"] = measure_loop(
            args.strands, args.vertices, args.seconds, args.spline_factor, args.followers
        )
    if args.json:
        print(json.dumps(results))
    else:
        print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
