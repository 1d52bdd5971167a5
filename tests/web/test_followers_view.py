"""Followers in the browser view (#23 item 3), in real headless chromium: the view
rebuilds the followers from the guides of each frame and draws them as the hair; the
page's "Per guide" control changes how many are drawn without touching the simulation;
the levels of detail leave followers out before guides."""

from __future__ import annotations

import time
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import numpy as np
import playwright.sync_api as playwright_sync
import pytest

from bench.bench_view import CHROMIUM_ARGS
from sim.followers import Followers
from tests.web.test_browser import (
    CHROMIUM,
    _wait,
    hair_pixels,
    open_page,
    press,
    scene_shot,
    slider,
    small_head_scene,
)
from web.draw import HairLevels

pytestmark = [pytest.mark.timeout(180)]

GUIDES, PER_GUIDE = 60, 3


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from server.loop import Loop
    from sim.scene import load_scene
    from sim.simulation import Simulation
    from web.app import View

    directory = tmp_path_factory.mktemp("followers")
    path = small_head_scene(directory, strands=GUIDES, followers=PER_GUIDE)
    sim = Simulation(load_scene(path))
    loop = Loop(sim, name="followers", warm_up=True)
    loop.start()
    view = View(loop, port=0, max_rate=5.0)
    try:
        yield SimpleNamespace(loop=loop, sim=sim, view=view)
    finally:
        view.close()
        loop.stop()


@pytest.fixture(scope="module")
def page(service: Any) -> Iterator[Any]:
    with playwright_sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            tab = open_page(b, service.view.url)
            yield tab
            tab.close()
        finally:
            b.close()


def _page_strands(view: Any) -> int:
    shown = [p for p in view.page_stats() if p["updates"] > 0]
    return shown[0]["strands"] if shown else 0


def test_followers_drawn_and_their_count_set_live(service: Any, page: Any) -> None:
    view, sim = service.view, service.sim
    drawn = GUIDES * (1 + PER_GUIDE)
    assert view.levels.strand_count == drawn
    assert view.followers.note is None
    _wait(lambda: _page_strands(view) == drawn, 40, "the page at full detail with followers")
    # the followers drawn are the simulation's: paused, the view's drawing of the newest
    # frame against the simulation's own binding and collider on the same guides
    assert service.loop.submit_command({"pause": True})["ok"]
    try:
        time.sleep(1.0)
        frame = view._slot.newest
        mine = view.followers
        _wait(lambda: mine._key is not None and mine._key[1] == frame.index, 10, "drawn")
        drawn_pos = mine._out.copy()
    finally:
        service.loop.submit_command({"pause": False})
    _wait(lambda: not sim.control.paused, 10, "the simulation running again")
    assert frame is not None and sim.followers is not None
    want = Followers(
        sim.followers.binding, sim.model.strand_offsets, sim.model.partition_strand_offsets,
        sim.base.collider, sim.model.dtype,
    ).compute(frame.positions, frame.base_pos, frame.base_quat)  # fmt: skip
    guides = sim.model.vertex_count
    assert drawn_pos[:guides].tobytes() == np.asarray(frame.positions).tobytes()
    assert drawn_pos[guides:].tobytes() == want.tobytes()
    with_followers = _wait(lambda: (n := hair_pixels(scene_shot(page))) > 500 and n, 40, "hair")
    accepted = service.loop.commands_accepted
    thumb, _ = slider(page, "Per guide")
    press(thumb, "Home")  # 0 followers per guide: the guides alone
    _wait(lambda: view.levels.strand_count == GUIDES, 10, "the guides alone")
    _wait(lambda: _page_strands(view) == GUIDES, 30, "the page drawing the guides alone")
    alone = _wait(
        lambda: (n := hair_pixels(scene_shot(page))) < 0.8 * with_followers and n + 1, 40,
        "fewer hair pixels",
    )  # fmt: skip
    # the simulation is untouched: no command, the same model and followers
    assert service.loop.commands_accepted == accepted
    assert sim.followers.binding.per_guide == PER_GUIDE and sim.spec.hair.followers == PER_GUIDE
    press(thumb, "End")
    _wait(lambda: view.levels.strand_count == drawn, 10, "the followers back")
    assert alone - 1 < 0.8 * with_followers


def test_levels_leave_followers_out_before_guides() -> None:
    offsets = np.arange(0, 17 * 400 + 1, 17)
    levels = HairLevels(offsets, np.ones((400, 3)), keep_first=100, min_strands=50)
    counts = [levels.strands_at(i) for i in range(levels.count)]
    assert counts[0] == 400 and counts[-1] < 100
    for i in range(levels.count):
        strands = levels.level(i).strands
        n = len(strands)
        if n <= 100:
            assert np.all(strands < 100), "a level of guides alone"
        else:
            assert np.all(np.isin(np.arange(100), strands)), "every guide before a follower"
