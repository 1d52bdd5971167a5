"""The browser view in a real browser: Debian chromium, headless, driven by playwright.

One service for the module: the real `server.loop.Loop` on a small head (200 strands x
17 masses, orange hair so the hair's pixels can be counted), published on Zenoh by the
real `server.bus.Bus` (peer session listening on a free loopback port), with the real
`web.app.View` on port 0. Tests read the simulation's state and the frames on the bus.

WebGL runs in software (SwiftShader) with the flags of DESIGN §6; every wait is bounded.
"""

from __future__ import annotations

import io
import logging
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import playwright.sync_api as playwright_sync
import pytest

from bench.bench_view import CHROMIUM_ARGS
from tests.processes import free_port as _free_port

CHROMIUM = shutil.which("chromium")  # Debian chromium, installed by scripts/test
assert CHROMIUM is not None, "Debian chromium is not installed: run bash scripts/test"
pytestmark = [pytest.mark.timeout(120)]

HAIR_RGB = (0.9, 0.25, 0.0)  # linear; drawn orange, a colour nothing else on the page has
NAME = "webtest"


def _wait(predicate: Callable[[], Any], timeout: float, what: str, poll: float = 0.05) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


class _Errors(logging.Handler):
    """Collects ERROR records and uncaught thread exceptions."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []
        self.thread_errors: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def problems(self) -> list[str]:
        return [r.getMessage() for r in self.records] + self.thread_errors


@pytest.fixture(scope="module")
def errors() -> Iterator[_Errors]:
    handler = _Errors()
    root = logging.getLogger()
    root.addHandler(handler)
    previous = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        handler.thread_errors.append(f"{args.thread}: {args.exc_type.__name__}: {args.exc_value}")
        previous(args)

    threading.excepthook = hook
    yield handler
    threading.excepthook = previous
    root.removeHandler(handler)


def small_head_scene(
    directory: Path, *, strands: int = 200, segments: int = 16, followers: int = 0
) -> Path:
    """The shipped head scene with fewer, shorter-chained strands and orange hair, and
    `followers` per guide (software WebGL draws a few hundred strands a few times a second)."""
    from sim.scene import SCENES_DIR

    text = (SCENES_DIR / "head.toml").read_text()
    text = text.replace("strand_count = 2000", f"strand_count = {strands}")
    text = text.replace("segments = 24", f"segments = {segments}")
    text = text.replace("color = [0.30, 0.18, 0.09]", f"color = {list(HAIR_RGB)}")
    text = text.replace("followers = 9", f"followers = {followers}")
    assert f"strand_count = {strands}" in text and "0.9, 0.25" in text
    assert f"followers = {followers}" in text
    path = directory / "small_head.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory, errors: _Errors) -> Iterator[Any]:
    from server.bus import Bus, open_session
    from server.loop import Loop
    from server.record_control import RecordControl
    from sim.scene import load_scene
    from sim.simulation import Simulation
    from web.app import View

    directory = tmp_path_factory.mktemp("web")
    sim = Simulation(load_scene(small_head_scene(directory)))
    loop = Loop(sim, name=NAME, warm_up=True)
    loop.recorder = RecordControl(loop, directory=directory / "recordings").on_record
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session(listen=[endpoint])
    bus = Bus(loop, session, name=NAME, stats_interval=0.5)
    loop.start()
    view = View(loop, port=0, max_rate=5.0)  # software WebGL renders ~5 frames/s here
    try:
        yield SimpleNamespace(
            loop=loop, sim=sim, view=view, bus=bus, session=session, endpoint=endpoint,
            directory=directory,
        )  # fmt: skip
    finally:
        view.close()
        bus.close()
        loop.stop()
        session.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with playwright_sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def page(service: Any, browser: Any) -> Iterator[Any]:
    """One tab on the service's view, shared by the tests (a page load is slow here)."""
    p = open_page(browser, service.view.url)
    try:
        yield p
    finally:
        p.close()


@pytest.fixture()
def quiet(service: Any) -> Iterator[None]:
    """Hair updates at 1 Hz while a test works the GUI: each update costs software WebGL
    about 0.2 s here (viser rebuilds line geometry per update), which slows every click."""
    view = service.view
    saved, view.min_interval = view.min_interval, 1.0
    try:
        yield
    finally:
        view.min_interval = saved


def open_page(browser: Any, url: str, *, width: int = 800, height: int = 600) -> Any:
    page = browser.new_page(viewport={"width": width, "height": height})
    page.goto(url, timeout=30_000)
    page.get_by_role("slider").first.wait_for(timeout=30_000)
    return page


def slider(page: Any, label: str) -> tuple[Any, Any]:
    """(thumb, number input) of the viser slider whose label contains `label`."""
    uid = page.locator("label", has_text=label).first.get_attribute("for", timeout=10_000)
    root = page.locator(f'[id="{uid}"]')
    return root.get_by_role("slider"), root.locator("xpath=..").locator(
        "input.mantine-NumberInput-input"
    )


def hair_pixels(png: bytes) -> int:
    """Pixels of the orange hair (red high, green well below, blue low)."""
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int32)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return int(np.sum((r > 90) & (r > g + 45) & (b < 0.45 * r) & (g > 0.08 * r)))


def scene_shot(page: Any) -> bytes:
    """A screenshot of the 3D view left of the GUI panel (smaller: faster to encode)."""
    return page.screenshot(clip={"x": 0, "y": 0, "width": 440, "height": 600})


def press(locator: Any, key: str, times: int = 1) -> None:
    """Focus an element and press a key, without playwright's actionability checks (they
    wait for stable animation frames, which software WebGL makes slow here)."""
    locator.focus(timeout=10_000)
    for _ in range(times):
        locator.page.keyboard.press(key)


def tips(frame: Any, offsets: np.ndarray) -> np.ndarray:
    return np.asarray(frame.positions)[offsets[1:] - 1]


# -- tests -----------------------------------------------------------------------------
def test_page_loads_and_shows_hair(service: Any, page: Any) -> None:
    assert page.get_by_text("Wind", exact=True).first.is_visible()
    for word in ("Stiffness", "Damping"):
        assert page.get_by_text(word).first.is_visible(), word
    assert page.get_by_role("button", name="Reset").is_visible()
    _wait(lambda: service.view.updates > 5, 20, "hair updates")
    with_hair = _wait(lambda: (n := hair_pixels(scene_shot(page))) > 1500 and n, 40, "hair")
    (shown,) = [p for p in service.view.page_stats() if p["updates"] > 0]
    assert 100 <= shown["strands"] <= 200, shown
    (mine,) = [p for p in service.view._page_list() if p.updates > 0]
    assert 1 <= len(mine.nodes) <= 8, "a few large nodes, not one per strand"
    service.view.set_hair_visible(False)
    try:
        without_hair = (
            _wait(
                lambda: (n := hair_pixels(scene_shot(page))) < 0.05 * with_hair and n + 1,
                40,
                "the hair hidden",
            )
            - 1
        )
    finally:
        service.view.set_hair_visible(True)
    assert without_hair < 0.05 * with_hair, (with_hair, without_hair)


def test_wind_slider_moves_tips_downwind_on_the_bus(service: Any, page: Any) -> None:
    from server.bus import RingSubscriber, open_session
    from sim.frame import decode_frame

    offsets = np.asarray(service.sim.model.strand_offsets)
    client = open_session(mode="auto", connect=[service.endpoint])
    frames = RingSubscriber(client, f"hairsim/{NAME}/frame", capacity=2)
    try:
        sample = _wait(lambda: frames.latest(0.5), 15, "a frame on the bus")
        before = tips(decode_frame(sample.payload.to_bytes()), offsets)
        thumb, _ = slider(page, "Wind speed")
        press(thumb, "End")  # 30 m/s towards azimuth 270 deg: -y
        _wait(lambda: thumb.get_attribute("aria-valuenow") == "30", 5, "slider at 30")
        wind = _wait(
            lambda: (v := service.sim.control.wind_velocity)[1] < -29 and tuple(v),
            10,
            "wind applied",
        )
        assert abs(wind[0]) < 1e-6 and abs(wind[2]) < 1e-6
        time.sleep(2.0)
        after_frame = decode_frame(frames.latest(2.0).payload.to_bytes())
        after = tips(after_frame, offsets)
        shift = float(np.mean(after[:, 1] - before[:, 1]))
        assert shift < -0.02, f"tips moved {shift:+.3f} m along y, expected downwind (-y)"
    finally:
        service.loop.submit_command({"wind": {"velocity": [0.0, -1.5, 0.0], "turbulence": 0.3}})
        frames.close()
        client.close()


def test_typed_out_of_range_is_clamped_visibly(service: Any, page: Any, quiet: None) -> None:
    _, number = slider(page, "Damping")
    number.fill("1000000")
    press(number, "Enter")
    _wait(lambda: service.sim.spec.hair.damping == 50.0, 10, "damping clamped to 50")
    page.get_by_text("Damping clamped").first.wait_for(timeout=5_000)
    _wait(lambda: number.input_value() == "50", 5, "the input shows 50")
    _, gx = slider(page, "Drag")
    gx.fill("-3")
    press(gx, "Enter")
    page.get_by_text("Drag clamped").first.wait_for(timeout=5_000)
    _wait(lambda: service.sim.spec.hair.drag == 0.0, 10, "drag clamped to 0")
    assert service.loop.running


def test_record_start_stop_and_a_refused_name(service: Any, page: Any, quiet: None) -> None:
    recordings = service.directory / "recordings"
    field = service.view.controls.record_name
    page.get_by_text("Record", exact=True).first.dispatch_event("click")  # the folder starts closed
    name = (
        page.locator("label", has_text="File")
        .first.locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
        .locator("input")
    )
    name.fill("from-the-page.mcap")
    press(name, "Enter")
    _wait(lambda: field.value == "from-the-page.mcap", 10, "the name reaches the server")
    page.get_by_role("button", name="Start recording").dispatch_event("click", timeout=10_000)
    page.get_by_text("Recording to").first.wait_for(timeout=10_000)
    time.sleep(0.5)
    page.get_by_role("button", name="Stop recording").dispatch_event("click", timeout=10_000)
    page.get_by_text("Not recording").first.wait_for(timeout=10_000)
    assert (recordings / "from-the-page.mcap").stat().st_size > 0
    # A name the server refuses: the reason shows on the page.
    name.fill("../escape.mcap")
    press(name, "Enter")
    _wait(lambda: field.value == "../escape.mcap", 10, "the name reaches the server")
    page.get_by_role("button", name="Start recording").dispatch_event("click", timeout=10_000)
    page.get_by_text("plain file name").first.wait_for(timeout=10_000)
    assert not (service.directory / "escape.mcap").exists()


def test_two_tabs_share_one_simulation_then_one_browser_disconnects(
    service: Any, browser: Any, page: Any, errors: _Errors, quiet: None
) -> None:
    view, loop = service.view, service.loop
    clients = len(view.server.get_clients())
    # Tab B lives in a browser of its own, which is killed mid-update at the end.
    other = browser.browser_type.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
    try:
        a, b = page, open_page(other, view.url, width=700, height=560)
        ta, _ = slider(a, "Turbulence")
        tb, _ = slider(b, "Turbulence")
        press(ta, "End")
        _wait(lambda: service.sim.control.turbulence == 1.0, 10, "turbulence 1 applied")
        _wait(lambda: tb.get_attribute("aria-valuenow") == "1", 10, "tab B shows tab A's change")
        # Both tabs on the same control, interleaved faster than the loop.
        frames_before = loop.frames
        for i in range(4):
            press(ta if i % 2 else tb, "ArrowLeft", times=3)

        def agreed() -> bool:
            # The two browsers' messages reach the server in either order: whichever it
            # applies last, the simulation and both tabs end up on that one value.
            shown = {ta.get_attribute("aria-valuenow"), tb.get_attribute("aria-valuenow")}
            return (
                len(shown) == 1 and abs(float(shown.pop()) - service.sim.control.turbulence) < 1e-9
            )

        try:
            _wait(agreed, 10, "both tabs and the simulation agree")
        except AssertionError:
            raise AssertionError(
                f"A {ta.get_attribute('aria-valuenow')} B {tb.get_attribute('aria-valuenow')} "
                f"sim {service.sim.control.turbulence} handle {view.controls.turbulence.value}"
            ) from None
        assert service.sim.control.turbulence < 1.0
        press(tb, "Home")
        _wait(lambda: service.sim.control.turbulence == 0.0, 10, "the last value wins")
        _wait(lambda: ta.get_attribute("aria-valuenow") == "0", 10, "tab A shows the last value")
        _wait(lambda: loop.frames > frames_before + 30, 10, "the loop keeps running")
        view.min_interval = 0.1  # stream hair again: the browser dies mid-update
        u0 = view.updates
        _wait(lambda: view.updates > u0 + 3, 10, "hair streaming to both")
    finally:
        other.close()  # the whole browser goes away mid-update
    _wait(lambda: len(view.server.get_clients()) == clients, 10, "its client gone")
    u1, f1 = view.updates, loop.frames
    _wait(lambda: view.updates > u1 + 5 and loop.frames > f1 + 10, 10, "view and loop run on")
    press(slider(page, "Turbulence")[0], "ArrowRight")  # the remaining tab still works
    _wait(lambda: service.sim.control.turbulence > 0.0, 10, "a change from tab A")
    assert loop.errors == 0
    assert errors.problems() == []


def test_replay_timeline_scrubs(service: Any, page: Any) -> None:
    from server.bus import open_session
    from server.record_control import start_recording, stop_recording
    from server.recording import read_recording
    from server.replay import BusReplay, Replayer
    from web.app import View
    from web.bus_source import BusSource

    path = service.directory / "short.mcap"
    sink = start_recording(service.loop, path)
    assert sink.error is None, sink.error
    time.sleep(1.5)
    stop_recording(service.loop, sink)
    rec = read_recording(path)
    assert rec.duration > 0.5
    replay = BusReplay(service.session, "webreplay", rec)
    replayer = Replayer(rec, publish=replay.publish, loop=True)
    replay.replayer = replayer
    replayer.start()
    client = open_session(mode="auto", connect=[service.endpoint])
    source = BusSource(client, "webreplay")
    view = View(source, port=0, max_rate=2.0)
    page.goto(view.url, timeout=30_000)  # the last test: the shared tab moves to the replay
    try:
        assert view.timeline is not None
        page.get_by_text("Replay", exact=True).first.wait_for(timeout=10_000)
        page.get_by_role("button", name="Pause").first.dispatch_event("click")
        _wait(lambda: replayer.paused, 10, "paused from the page")
        thumb, _ = slider(page, "Time [s]")
        press(thumb, "End")
        _wait(lambda: replayer.position > rec.duration - 0.05, 10, "seek to the end")
        press(thumb, "Home")
        _wait(lambda: replayer.position < 0.05, 10, "seek to the start")
        press(thumb, "ArrowRight", times=20)
        _wait(lambda: 0.01 < replayer.position < rec.duration - 0.05, 10, "seek forward")
        assert replayer.paused
        _wait(lambda: source.frames_received > 3, 10, "frames over the bus")
    finally:
        view.close()
        source.close()
        client.close()
        replayer.stop()
        replay.close()
        rec.close()
