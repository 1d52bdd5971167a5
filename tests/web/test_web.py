"""The browser view without a browser: drawing, controls, command flow, attach over Zenoh.

The view runs on the real `server.loop.Loop` (and the real `server.bus.Bus` for the
attach tests); GUI callbacks are driven with events that carry a stand-in client, as
viser's thread pool would call them.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from sim.kernels.spline import sample_strands, strand_segments
from tests.processes import free_port as _free_port
from web.controls import ControlRange, srgb_to_linear, wind_from_polar, wind_to_polar
from web.draw import HairGeometry, HairLevels, Shading, _power, linear_to_bytes
from web.pages import DetailPolicy
from web.sender import CommandSender
from web.settings import apply_edit_to_settings

pytestmark = pytest.mark.timeout(120)


def _wait(predicate: Callable[[], Any], timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


# -- drawing ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "offsets", [np.array([0, 5, 5, 6, 16, 20]), np.arange(7) * 9], ids=["ragged", "uniform"]
)
@pytest.mark.parametrize("k", [1, 2, 3])
def test_segments_match_the_spline_module(offsets: np.ndarray, k: int) -> None:
    rng = np.random.default_rng(3)
    pos = rng.normal(size=(int(offsets[-1]), 3)).astype(np.float32)
    g = HairGeometry(offsets, np.full((len(offsets) - 1, 3), 0.4), spline_factor=k)
    samples, so = sample_strands(pos, offsets, k)
    np.testing.assert_array_equal(g.sample(pos), samples)
    np.testing.assert_array_equal(g.segments(samples), strand_segments(samples, so))
    assert g.segments(samples).dtype == np.float32
    colors = g.shade(samples)
    assert colors.shape == (g.segment_count, 2, 3) and colors.dtype == np.uint8
    assert g.flat_colors().shape == colors.shape


def test_nodes_are_few_whole_strands() -> None:
    offsets = np.arange(2001) * 32  # 2,000 strands x 32 masses
    g = HairGeometry(offsets, np.full((2000, 3), 0.3), spline_factor=2)
    assert g.segment_count == 2000 * 62
    assert 2 <= len(g.node_slices) <= 8
    assert g.node_slices[0].start == 0 and g.node_slices[-1].stop == g.segment_count
    for a, b in itertools.pairwise(g.node_slices):
        assert a.stop == b.start
    for sl in g.node_slices:
        assert (sl.stop - sl.start) % 62 == 0  # strands are never split
        assert sl.stop - sl.start <= 40_000


def test_kajiya_kay_shading() -> None:
    # Two straight strands: one along the light, one across it; tips brighter than roots.
    light = (0.0, 0.0, 1.0)
    offsets = np.array([0, 8, 16])
    along = np.c_[np.zeros(8), np.zeros(8), np.linspace(0, 0.1, 8)]
    across = np.c_[np.linspace(0, 0.1, 8), np.zeros(8), np.zeros(8)]
    pos = np.vstack([along, across]).astype(np.float32)
    g = HairGeometry(offsets, np.full((2, 3), 0.5), spline_factor=1)
    sh = Shading(light_dir=light, specular=0.0, root_occlusion=1.0)
    c = g.shade(g.sample(pos), shading=sh, eye_dir=(0.0, 1.0, 0.0)).astype(int)
    first, second = c[:7], c[7:]
    # diffuse = sin(T, L): 0 along the light (ambient only), 1 across it
    assert np.all(first == round(0.5 * sh.ambient * 255))
    assert np.all(second == round(0.5 * (sh.ambient + sh.diffuse) * 255))
    occluded = g.shade(g.sample(pos), shading=Shading(light_dir=light, specular=0.0))
    assert occluded[7, 0].sum() < occluded[13, 1].sum()  # root darker than tip
    with pytest.raises(ValueError, match="direction"):
        g.shade(g.sample(pos), eye_dir=(0.0, 0.0, 0.0))


def test_geometry_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="spline_factor"):
        HairGeometry(np.array([0, 4]), np.zeros((1, 3)), spline_factor=0)
    with pytest.raises(ValueError, match="strand_color"):
        HairGeometry(np.array([0, 4, 8]), np.zeros((3, 3)))
    g = HairGeometry(np.array([0, 4]), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        g.sample(np.zeros((5, 3)))


def test_power_and_bytes() -> None:
    x = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(_power(x, 24.0), x**24, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(_power(x, 2.5), x**2.5, rtol=1e-6)
    assert linear_to_bytes(np.array([-1.0, 0.5, 2.0])).tolist() == [0, 128, 255]


# -- controls helpers -------------------------------------------------------------------
@pytest.mark.parametrize("az, el", [(0, 0), (90, 0), (270, 0), (45, 30), (200, -60)])
def test_wind_polar_round_trip(az: float, el: float) -> None:
    v = wind_from_polar(7.0, az, el)
    speed, az2, el2 = wind_to_polar(v)
    assert math.isclose(speed, 7.0, rel_tol=1e-9)
    assert math.isclose(az2 % 360, az % 360, abs_tol=1e-6)
    assert math.isclose(el2, el, abs_tol=1e-6)
    assert wind_to_polar([0, 0, 0]) == (0.0, 0.0, 0.0)


def test_clamp_and_colour() -> None:
    r = ControlRange("Damping", 0.0, 50.0)
    assert r.clamp(1e6) == (50.0, True) and r.clamp(3.0) == (3.0, False)
    assert r.clamp(float("nan"))[1] and r.clamp(float("-inf")) == (0.0, True)
    assert srgb_to_linear((255, 0, 0)) == [1.0, 0.0, 0.0]
    settings: dict[str, Any] = {"hair": {"damping": 1.0}}
    apply_edit_to_settings(settings, {"hair": {"drag": 2.0}, "pause": True})
    assert settings == {"hair": {"damping": 1.0, "drag": 2.0}, "paused": True}


def test_command_sender_coalesces_newest_wins() -> None:
    gate = threading.Event()
    sent: list[dict[str, Any]] = []
    results: list[dict[str, Any]] = []

    def submit(cmd: dict[str, Any]) -> dict[str, Any]:
        gate.wait(5)
        sent.append(cmd)
        if "boom" in cmd:
            raise RuntimeError("bus down")
        return {"ok": True}

    sender = CommandSender(submit, lambda c, r, cl: results.append(r))
    try:
        sender.put({"first": 1}, key="a")
        time.sleep(0.05)  # the sender takes it and blocks in submit
        for v in range(50):  # a slider dragged faster than the loop
            sender.put({"wind": v}, key="wind")
        sender.put({"step": 1})
        sender.put({"step": 1})  # unkeyed: each press counts
        sender.put({"boom": 1}, key="boom")
        gate.set()
        assert sender.flush(5)
        _wait(lambda: len(results) == 5, 5, "all replies")
    finally:
        sender.close()
    assert sent == [{"first": 1}, {"wind": 49}, {"step": 1}, {"step": 1}, {"boom": 1}]
    assert sender.coalesced == 49
    assert results[-1]["ok"] is False and "bus down" in results[-1]["error"]


def test_command_sender_paces_rebuilds() -> None:
    times: list[float] = []
    sender = CommandSender(
        lambda c: times.append(time.monotonic()) or {"ok": True}, lambda *a: None
    )
    try:
        for n in range(3):
            sender.put({"hair": {"segments": 10 + n}}, key="hair.segments")
            time.sleep(0.12)
        assert sender.flush(5)
    finally:
        sender.close()
    assert len(times) >= 2
    assert all(b - a >= 0.25 for a, b in itertools.pairwise(times))


# -- the view on the real loop ------------------------------------------------------------
class FakeClient:
    """Stands in for a viser ClientHandle: records notifications."""

    def __init__(self) -> None:
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **kwargs: Any) -> None:
        self.notes.append((title, body))


def event(target: Any, client: Any) -> Any:
    return SimpleNamespace(client=client, client_id=1, target=target)


def fire(handle: Any, client: Any) -> None:
    """Run a GUI input's update callbacks as viser does after a browser changed it."""
    for cb in handle._impl.update_cb:
        cb(event(handle, client))


# -- levels of detail and the per-page policy -------------------------------------------
def test_levels_halve_the_segments_and_nest() -> None:
    """Level 0 is the full drawing; each next level has about half the segments (first
    one sample per mass, then half the strands), every level's strands are drawn at
    each finer level, and a level draws exactly what the full layout draws for them."""
    rng = np.random.default_rng(5)
    counts = rng.integers(6, 14, size=1000)  # ragged strands of 6..13 masses
    offsets = np.concatenate([[0], np.cumsum(counts)])
    colors = rng.uniform(size=(1000, 3)).astype(np.float32)
    pos = rng.normal(size=(int(offsets[-1]), 3)).astype(np.float32)
    levels = HairLevels(offsets, colors, spline_factor=2, min_strands=100)
    full = HairGeometry(offsets, colors, spline_factor=2)
    # 1000 strands x2, 1000 x1, 500, 250, 125: the next (63) is below min_strands
    assert [levels.strands_at(i) for i in range(levels.count)] == [1000, 1000, 500, 250, 125]
    np.testing.assert_array_equal(
        levels.level(0).geometry.segments(levels.level(0).sample(pos)),
        full.segments(full.sample(pos)),
    )
    assert levels.segment_count(0) == full.segment_count
    for i in range(1, levels.count):
        ratio = levels.segment_count(i) / levels.segment_count(i - 1)
        assert 0.4 < ratio < 0.6, (i, ratio)
        finer, coarser = levels.level(i - 1), levels.level(i)
        assert set(coarser.strands) <= set(finer.strands)
        assert coarser.geometry.segment_count == levels.segment_count(i)
        assert coarser.thickness_scale >= finer.thickness_scale
    assert levels.strands_at(levels.count - 1) >= 100
    # a coarse level's strands are the full layout's strands, sampled at its factor
    lvl = levels.level(3)
    picked = lvl.strands
    sub = np.concatenate([[0], np.cumsum(counts[picked])])
    sub_pos = np.concatenate([pos[offsets[s] : offsets[s + 1]] for s in picked])
    own = HairGeometry(sub, colors[picked], spline_factor=1)
    np.testing.assert_array_equal(
        lvl.geometry.segments(lvl.sample(pos)), own.segments(own.sample(sub_pos))
    )
    # the strands are spread over the layout, not its first block
    assert picked.min() < 50 and picked.max() > 950
    assert levels.finest_within(levels.segment_count(2)) == 2
    assert levels.finest_within(1) == levels.count - 1
    with pytest.raises(ValueError, match="level"):
        levels.level(levels.count)


def test_detail_policy_steps_down_when_slow_and_back_up_when_it_keeps_pace() -> None:
    """Times per update [s] in, levels out: the median of three above slow_s steps down,
    one update above stall_s steps down at once, `settle` updates below fast_s step up
    (not within hold_s of a step down), and times between the two thresholds hold."""
    p = DetailPolicy(7, 3, slow_s=0.25, fast_s=0.1, settle=5, stall_s=1.0, hold_s=4.0)
    t = 0.0
    for seconds in (0.3, 0.3):
        t += seconds
        assert not p.on_update(seconds, t)
    t += 0.3
    assert p.on_update(0.3, t) and p.level == 4  # median of three above 0.25 s
    for _ in range(20):  # between the thresholds: 5 updates/s stays where it is
        t += 0.2
        assert not p.on_update(0.2, t)
    assert p.level == 4
    t += 1.5
    assert p.on_update(1.5, t) and p.level == 5  # one stalled update
    for _ in range(4):
        t += 0.05
        assert not p.on_update(0.05, t)
    t += 0.05
    assert not p.on_update(0.05, t), "within hold_s of the step down"
    t += 4.0
    assert p.on_update(0.05, t) and p.level == 4  # hold over, the last five were fast
    # too slow at level 4 again: back to 5, and the next try waits twice as long
    for _ in range(3):
        t += 0.3
        p.on_update(0.3, t)
    assert p.level == 5
    down = t
    while p.level == 5 and t < down + 20.0:
        t += 0.05
        p.on_update(0.05, t)
    assert p.level == 4 and 8.0 <= t - down < 8.2, t - down
    for _ in range(40):  # a fast page climbs to full detail, one level per 5 updates
        t += 0.05
        p.on_update(0.05, t)
    assert p.level == 0 and p.changes == 9
    for _ in range(200):  # the coarsest level is a floor
        t += 2.0
        p.on_update(2.0, t)
    assert p.level == 6
    assert not p.step_down(t) and p.level == 6
    with pytest.raises(ValueError, match="fast_s"):
        DetailPolicy(3, 0, slow_s=0.1, fast_s=0.2)


def small_scene(directory: Path, strands: int = 60, segments: int = 8) -> Path:
    from sim.scene import SCENES_DIR

    text = (SCENES_DIR / "head.toml").read_text()
    text = text.replace("strand_count = 2000", f"strand_count = {strands}")
    text = text.replace("segments = 24", f"segments = {segments}")
    text = text.replace("followers = 9", "followers = 0")
    path = directory / "tiny_head.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from server.bus import Bus, open_session
    from server.loop import Loop
    from sim.scene import load_scene
    from sim.simulation import Simulation
    from web.app import start_view

    sim = Simulation(load_scene(small_scene(tmp_path_factory.mktemp("webunit"))))
    loop = Loop(sim, name="webunit", warm_up=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session(listen=[endpoint])
    bus = Bus(loop, session, name="webunit", stats_interval=0.3)
    loop.start()
    view = start_view(loop, port=0, spline_factor=2)
    view.idle_when_unwatched = False  # no browser here: draw anyway
    try:
        yield SimpleNamespace(loop=loop, sim=sim, view=view, endpoint=endpoint, session=session)
    finally:
        view.close()
        view.close()  # idempotent
        bus.close()
        loop.stop()
        session.close()


class LoopSource:
    """A view source that hands everything to a running loop (a second view on it)."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop
        self.sinks = loop.sinks

    def info(self) -> dict[str, Any]:
        return self.loop.info()

    def stats(self) -> dict[str, Any]:
        return self.loop.stats()

    def submit_command(self, obj: dict[str, Any]) -> dict[str, Any]:
        return self.loop.submit_command(obj)


def test_unwatched_view_draws_nothing(served: Any) -> None:
    from web.app import View

    view = View(LoopSource(served.loop), port=0)
    try:
        _wait(lambda: view._sink.offered > 10, 10, "frames offered")
        assert view.updates == 0 and view._slot.newest is not None  # kept for a page
    finally:
        view.close()


def test_view_yields_to_a_late_loop(served: Any) -> None:
    """While the loop reports missed deadlines the view spaces its hair updates out to 4 a
    second; once the loop keeps time again the updates come back to max_rate. The loop,
    the view and its threads are real; only the count of late frames is made up (two
    cores cannot be made reliably late from a test)."""
    from web.app import YIELD_MAX_INTERVAL_S, View

    class LateSource(LoopSource):
        behind = True
        late = 0

        def stats(self) -> dict[str, Any]:
            out = dict(super().stats())
            self.late += 5 if self.behind else 0  # five frames missed per half second
            out["late_frames"], out["skipped_periods"] = self.late, 0
            return out

    def rate(seconds: float) -> float:
        n0, t0 = view.updates, time.monotonic()
        time.sleep(seconds)
        return (view.updates - n0) / (time.monotonic() - t0)

    source = LateSource(served.loop)
    view = View(source, port=0, idle_when_unwatched=False)
    try:
        _wait(lambda: view.updates > 10, 10, "hair updates")
        assert rate(1.0) > 8  # the tiny scene draws far faster than 4 a second
        _wait(lambda: view.yield_interval == YIELD_MAX_INTERVAL_S, 10, "yielding")
        assert rate(2.0) <= 1.0 / YIELD_MAX_INTERVAL_S + 0.6
        source.behind = False
        _wait(lambda: view.yield_interval == 0.0, 20, "back to max_rate")
        assert rate(1.0) > 8
    finally:
        view.close()


def test_view_binds_loopback_on_a_free_port_and_draws(served: Any) -> None:
    view = served.view
    assert view.url == f"http://127.0.0.1:{view.port}" and view.port > 0
    assert view.server.get_host() == "127.0.0.1"
    _wait(lambda: view.updates > 5, 10, "hair updates")
    g = view.levels.level(0).geometry
    assert g.vertex_count == served.sim.model.vertex_count
    assert 1 <= len(g.node_slices) <= 8
    points = view._drawn[0][3]  # unwatched: level 0 drawn, sent nowhere
    assert points.shape == (g.segment_count, 2, 3)
    # the hair hangs off a head centred at z = 1.6 m
    assert 1.0 < float(np.median(points[..., 2])) < 1.8
    _wait(lambda: "Frame rate" in view.controls.stats_md.content, 5, "stats panel")


def test_density_toggle_shows_the_hair_volume_grid(served: Any) -> None:
    """The head's [interaction]: a "Show density" toggle draws the grid's nodes with hair
    (off: hidden); the stats panel shows the largest density against the target."""
    view = served.view
    assert view._density_toggle is not None and not view._density_toggle.value
    _wait(lambda: "Max density" in view.controls.stats_md.content, 5, "density in the stats")
    view._density_toggle.value = True
    try:
        cloud = _wait(lambda: view._density_cloud, 5, "density point cloud")
        ia = served.sim.interaction
        assert cloud.visible and len(cloud.points) > 0
        # the nodes lie on the grid's lattice, round the hair on a head at z = 1.6 m
        assert 1.0 < float(np.median(cloud.points[:, 2])) < 1.8
        assert (
            float(np.max(np.abs(cloud.points / ia.cell - np.round(cloud.points / ia.cell)))) < 1e-2
        )
    finally:
        view._density_toggle.value = False
    _wait(lambda: not view._density_cloud.visible, 5, "density hidden")


def test_controls_send_commands_and_clamp_visibly(served: Any) -> None:
    view, sim = served.view, served.sim
    c = view.controls
    client = FakeClient()
    c.damping.value = 1.0e6  # as typed into the number box (viser passes it on)
    fire(c.damping, client)
    _wait(lambda: sim.spec.hair.damping == 50.0, 10, "damping clamped to 50")
    assert c.damping.value == 50.0
    assert any("clamped" in t for t, _ in client.notes)
    assert "clamped" in c.status.content
    # A server-side write (sync) has no client: it sends nothing.
    before = view.sender.sent
    c.damping.value = 3.0
    for cb in c.damping._impl.update_cb:
        cb(event(c.damping, None))
    time.sleep(0.2)
    assert view.sender.sent == before
    # Wind: speed and azimuth -> a velocity.
    c.wind_speed.value = 4.0
    c.wind_azimuth.value = 90.0
    fire(c.wind_speed, client)
    _wait(lambda: np.allclose(sim.control.wind_velocity, [0, 4, 0], atol=1e-6), 10, "wind")
    c.stiffness.value = -7.0
    fire(c.stiffness, client)
    _wait(lambda: math.isclose(sim.spec.hair.bend_stiffness, 1e-7, rel_tol=1e-3), 10, "EI")


def test_refused_command_shows_the_reason(served: Any) -> None:
    c = served.view.controls
    client = FakeClient()
    # This loop has no recorder: the server refuses and the page says why.
    c._send_record_start(event(c.record_start, client))
    _wait(lambda: client.notes, 10, "a notification")
    title, body = client.notes[-1]
    assert title == "Refused" and "recorder" in body
    assert "recorder" in c.status.content


def test_rebuild_and_colour_reach_the_drawing(served: Any) -> None:
    view, sim = served.view, served.sim
    c = view.controls
    client = FakeClient()
    c.segments.value = 12
    fire(c.segments, client)
    _wait(lambda: sim.model.vertex_count == 60 * 13, 10, "segments rebuilt")
    _wait(lambda: view.levels.vertex_count == 60 * 13, 10, "view rebuilt")
    c.density.value = 0.5
    fire(c.density, client)
    _wait(lambda: sim.model.strand_count == 30, 10, "half the strands regrown")
    _wait(lambda: view.levels.strand_count == 30, 10, "view rebuilt for the density")
    c.color.value = (255, 0, 0)
    fire(c.color, client)
    _wait(lambda: np.allclose(sim.model.strand_color[0], [1, 0, 0]), 10, "colour applied")
    _wait(
        lambda: 0 in view._shaded and _reddish(view._shaded[0][2]),
        10,
        "red hair drawn",
    )


def _reddish(colors: np.ndarray) -> bool:
    c = colors.reshape(-1, 3).astype(float).mean(axis=0)
    return bool(c[0] > 4 * c[1] and c[0] > 4 * c[2])


def test_pause_step_reset_and_sync(served: Any) -> None:
    view, sim, loop = served.view, served.sim, served.loop
    c = view.controls
    client = FakeClient()
    c._toggle_pause(event(c.pause, client))
    _wait(lambda: sim.control.paused, 10, "paused")
    _wait(lambda: c.pause.label == "Resume", 5, "button says Resume")
    f0 = sim.frame_index
    c._send(event(c.step, client), {"step": 1})
    _wait(lambda: sim.frame_index == f0 + 1, 10, "one step")
    c._send(event(c.reset, client), {"reset": True})
    c._toggle_pause(event(c.pause, client))
    _wait(lambda: not sim.control.paused, 10, "resumed")
    # A change from elsewhere (the bus, another viewer) shows in the controls.
    loop.submit_command({"wind": {"turbulence": 0.77}})
    _wait(lambda: abs(c.turbulence.value - 0.77) < 1e-6, 10, "turbulence synced")


def test_sync_keeps_an_edit_whose_callback_has_not_run(served: Any) -> None:
    """viser sets a tab's new value on its event loop and runs the callbacks later on its
    thread pool; a sync (twice a second) in between must not write the applied value over
    the edit, or the callback, which reads the handle, queues the old value and the edit
    is lost (the likely cause of "the last value wins" timing out once in the browser
    test in CI)."""
    view, sim, loop = served.view, served.sim, served.loop
    c = view.controls
    loop.submit_command({"wind": {"turbulence": 0.2}})
    _wait(lambda: abs(c.turbulence.value - 0.2) < 1e-9, 10, "turbulence synced to 0.2")
    time.sleep(1.1)  # past any hold
    c.turbulence._impl.value = 0.9  # as viser applies a tab's edit, before its callbacks
    c.sync({"wind": {"turbulence": 0.2}})  # the applied value, not yet the edit
    assert c.turbulence.value == 0.9
    fire(c.turbulence, FakeClient())  # the callbacks run: the edit reaches the simulation
    _wait(lambda: abs(sim.control.turbulence - 0.9) < 1e-9, 10, "the edit applied")
    _wait(lambda: c.turbulence.value == 0.9, 5, "the control still shows the edit")


def test_base_gizmo_moves_the_base(served: Any) -> None:
    view, sim = served.view, served.sim
    c = view.controls
    client = FakeClient()
    c.gizmo.position = (0.05, 0.0, 1.6)
    c.gizmo.wxyz = (math.cos(0.2), 0.0, 0.0, math.sin(0.2))
    for cb in c.gizmo._impl_aux.update_cb:
        cb(SimpleNamespace(client=client, client_id=1, target=c.gizmo, phase="update"))
    _wait(lambda: np.allclose(sim.state.base_pos, [0.05, 0.0, 1.6]), 10, "base moved")
    _wait(lambda: np.allclose(view._base_frame.position, [0.05, 0.0, 1.6]), 10, "mesh moved")
    c._send_home(event(c.base_home, client))
    _wait(lambda: np.allclose(sim.state.base_pos, [0.0, 0.0, 1.6]), 10, "home again")


def test_attach_over_zenoh(served: Any) -> None:
    from server.bus import open_session
    from web.app import View
    from web.bus_source import BusSource

    client_session = open_session(mode="auto", connect=[served.endpoint])
    source = BusSource(client_session, "webunit", timeout=5.0)
    view = View(source, port=0, max_rate=10, idle_when_unwatched=False)
    try:
        assert source.info()["strand_count"] == served.sim.model.strand_count
        _wait(lambda: view.updates > 3, 15, "frames over the bus drawn")
        _wait(lambda: source.stats().get("fps", 0) > 0, 10, "stats over the bus")
        assert view.controls.integrator.value == served.sim.spec.simulation.integrator
        reply = source.submit_command({"gravity": [0.0, 0.0, -5.0]})
        assert reply["ok"], reply
        _wait(lambda: served.sim.control.gravity[2] == -5.0, 10, "gravity over the bus")
        bad = source.submit_command({"gravity": [0.0, 0.0]})
        assert bad["ok"] is False and "gravity" in bad["error"]
        # a change made by another client (here: in the server's process) shows here too
        assert served.loop.submit_command({"wind": {"turbulence": 0.35}})["ok"]
        _wait(lambda: view.controls.turbulence.value == 0.35, 10, "another client's change")
        assert source.settings()["wind"]["turbulence"] == 0.35
    finally:
        served.loop.submit_command({"gravity": [0.0, 0.0, -9.81], "wind": {"turbulence": 0.0}})
        view.close()
        source.close()
        client_session.close()


def test_cli_view_errors(served: Any, capsys: pytest.CaptureFixture[str]) -> None:
    from server.cli import main

    assert main(["view"]) == 2
    assert "--connect" in capsys.readouterr().err
    assert main(["view", "--connect", "udp/127.0.0.1:1"]) == 2
    assert "endpoint" in capsys.readouterr().err
    port = _free_port()
    assert main(["view", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.5"]) == 2
    assert "hairsim view: error" in capsys.readouterr().err
    assert main(["view", "--connect", served.endpoint, "--name", "nobody", "--timeout", "0.5"]) == 2
    assert "no hairsim service" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["view", "--help"])
    assert "--connect" in capsys.readouterr().out


def test_share_tunnel_is_off(
    served: Any, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """A page's share request (viser would open a public tunnel) is refused, no tunnel is
    made, and every page is told to hide the share button."""
    import viser._viser
    from viser import _messages

    opened: list[tuple] = []

    def tunnel(*args: Any, **kwargs: Any) -> None:
        opened.append(args)
        raise AssertionError("a share tunnel was opened")

    monkeypatch.setattr(viser._viser, "ViserTunnel", tunnel)
    ws = served.view.server._websock_server
    handlers = ws._incoming_handlers[_messages.ShareUrlRequest]
    assert handlers, "viser dispatches share requests"
    with caplog.at_level("WARNING", logger="hairsim.web"):
        for cb in handlers:  # as a page's request arrives
            cb(0, _messages.ShareUrlRequest())
        _wait(lambda: "refused a share-tunnel request" in caplog.text, 5, "the refusal")
    assert opened == [] and served.view.server._share_tunnel is None
    themes = [
        m
        for m in ws.get_message_buffer().message_from_id.values()
        if isinstance(m, _messages.ThemeConfigurationMessage)
    ]
    assert themes and all(not m.show_share_button for m in themes)
