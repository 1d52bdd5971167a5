"""The browser view: a viser page that draws the base and the hair and holds the controls.

`View` attaches to a *source* of frames and commands:

- in-process, the service's `server.loop.Loop` (`hairsim serve` calls
  `start_view`): the view is one more sink on the loop's fan-out, so a slow
  page drops frames and never slows the loop;
- over Zenoh, a `web.bus_source.BusSource` (`hairsim view --connect EP --name NAME`):
  frames from ``hairsim/<name>/frame`` through a ring channel of 2 (the newest wins),
  ``info`` by a query, commands as gets on ``hairsim/<name>/control``.

A source has ``info()``, ``stats()``, ``submit_command(obj)`` and ``sinks``
(``add``/``remove``); ``settings()`` (the applied controls) and ``replayer``
(a `server.replay.Replayer`, for the timeline) are optional.

Frames arrive on the producer's thread through `web.slot.ViewSink.offer`, which only
stores the newest one (never blocks); one draw thread turns the newest frame
into spline segments (`web.draw`) and sends them to each page (viser client) in
a few large line-segment nodes of that page's own, at that page's level of
detail (`web.pages`): a page is sent its next update once it has taken the last
one, and a page that takes long for an update is sent fewer strands and spline
samples, and more again once it keeps pace. The base and the controls are shared
by all pages. Colours are recomputed a few times per second.

Everything binds to 127.0.0.1 unless asked otherwise; port 0 picks a free port
(read the real one from `View.port`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from server.commands import parse_command
from sim.control import EditError
from sim.frame import Frame
from web.base_mesh import (
    add_base_meshes,
    as_array,
    frame_pose,
    gizmo_scale,
    scene_center,
    scene_radius,
)
from web.controls import Controls
from web.draw import HairLevels, Shading
from web.followers import DrawnFollowers
from web.pages import DetailPolicy, Page
from web.sender import REBUILD_KEYS, CommandSender
from web.settings import apply_edit_to_settings, read_settings
from web.slot import LatestFrame, ViewSink
from web.timeline import BusPlayer, ReplayerPlayer, Timeline

__all__ = ["View", "initial_camera", "start_view"]

log = logging.getLogger("hairsim.web")

# The first hair update a page gets has at most this many segments (the finest level of
# detail within it): a page on a software renderer shows hair in seconds, one with a GPU
# climbs to full detail within a few seconds (`web.pages.DetailPolicy`).
START_SEGMENTS = 4_000
# [s] the spacing of hair updates while the loop misses its deadlines: the view yields to
# the simulation from 30 updates a second (its first step) down to 4
YIELD_MIN_INTERVAL_S, YIELD_MAX_INTERVAL_S = 1.0 / 30.0, 0.25
DEFAULT_CAMERA_DIR = np.array([1.0, -0.45, 0.3])  # from the target towards the camera
CAMERA_FOV = math.radians(75.0)  # [rad] vertical field of view (viser's default)
DENSITY_LOW = np.array([40.0, 90.0, 255.0])  # RGB of a density point at half the target
DENSITY_HIGH = np.array([255.0, 40.0, 30.0])  # ... at 3x the target or more


def initial_camera(
    center: np.ndarray, radius: float, hair_length: float
) -> tuple[np.ndarray, np.ndarray]:
    """Where a page's camera starts, (position, look_at) [m]: towards `DEFAULT_CAMERA_DIR`
    from a point below the base's centre [m] (the hair hangs), at a distance that fits
    the base's `radius` [m] and the hair's length [m]; vertical field of view
    `CAMERA_FOV`."""
    eye = DEFAULT_CAMERA_DIR / np.linalg.norm(DEFAULT_CAMERA_DIR)
    target = np.asarray(center, dtype=np.float64).reshape(3) - np.array(
        [0.0, 0.0, 0.35 * hair_length]
    )
    return target + eye * 0.9 * (radius + hair_length), target


def _lock_share_tunnel(server: Any) -> None:
    """No share tunnel: hide the page's share button and refuse the tunnel request.

    viser opens a public tunnel to its share backend when any page sends a share
    request; hairsim never exposes the view beyond the address it binds."""
    server.gui.configure_theme(show_share_button=False)

    def refuse(verbose: bool = True) -> None:
        log.warning("refused a share-tunnel request: the view is served on its bind address only")

    server.request_share_url = refuse


class View:
    """A viser page showing one source's base and hair, with controls and stats.

    Args:
        source: a `server.loop.Loop`, a `web.bus_source.BusSource`, or anything with the
            same methods.
        host: address to bind (127.0.0.1 unless the user asks for more).
        port: TCP port; 0 picks a free one (read `port`).
        spline_factor: spline samples per simulated segment (>= 1).
        label: title of the GUI panel.
        shading: hair shading parameters.
        shade_interval: seconds between colour updates while the hair moves.
        thickness: hair line thickness [pixels] (screen units: a strand never thins below
            its colour's full strength, which thin world-unit lines do against the background).
        max_rate: hair updates per second to a page at most (the newest frame is drawn);
            fewer, down to 4 a second, while the loop misses its deadlines
            (`_yield_to_loop`), and never faster than the page takes them (`web.pages`).
        idle_when_unwatched: draw nothing while no page is connected (False: draw full
            detail at `max_rate` even then, for tests and benchmarks without a browser).
        start_segments: the first update a page gets has at most this many segments.
        detail_policy: makes each page's `web.pages.DetailPolicy` from (level count, start
            level); default: `DetailPolicy`'s own thresholds.

    Attributes:
        url: the page's address, ``http://host:port``.
        port: the real port.
        server: the viser server.
        controls: the GUI panel.
    """

    def __init__(
        self,
        source: Any,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        spline_factor: int = 2,
        label: str = "hairsim",
        shading: Shading | None = None,
        shade_interval: float = 0.5,
        thickness: float = 2.0,
        max_rate: float = 60.0,
        idle_when_unwatched: bool = True,
        start_segments: int = START_SEGMENTS,
        detail_policy: Callable[[int, int], DetailPolicy] = DetailPolicy,
    ) -> None:
        if spline_factor < 1:
            raise ValueError(f"spline_factor must be >= 1, got {spline_factor}")
        if not max_rate > 0:
            raise ValueError(f"max_rate must be > 0, got {max_rate}")
        self.source = source
        self.spline_factor = int(spline_factor)
        self.shading = shading or Shading()
        self.shade_interval = float(shade_interval)
        self.thickness = float(thickness)
        self.min_interval = 1.0 / float(max_rate)
        self.idle_when_unwatched = bool(idle_when_unwatched)
        self.start_segments = int(start_segments)
        self.detail_policy = detail_policy
        self._init_draw_state()

        self.info = source.info()
        self._open_server(host, port, label)
        self._settings = read_settings(source, self.info)
        self._center = scene_center(self.info, self._settings)
        self._light_scene(self.info)
        self._base_frame = self.server.scene.add_frame("/base", show_axes=False)
        self._base_nodes: list[Any] = []
        self._add_base(self.info)
        self.levels: HairLevels | None = None
        self._slot = LatestFrame()
        self._build_hair(self.info)
        self._add_panel(self.info)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

        self._sink = ViewSink(self._slot)
        self._draw_thread = threading.Thread(
            target=self._draw_loop, name="hairsim-view-draw", daemon=True
        )
        self._stats_thread = threading.Thread(
            target=self._stats_loop, name="hairsim-view-stats", daemon=True
        )
        self._draw_thread.start()
        self._stats_thread.start()
        source.sinks.add(self._sink)

    # -- set-up ------------------------------------------------------------------------
    def _init_draw_state(self) -> None:
        """The counters, caches and events of drawing (before anything is drawn)."""
        self.yield_interval = 0.0  # [s] extra spacing while the loop is late (_yield_to_loop)
        self._late_seen: int | None = None
        self._updates_seen = 0
        self._closed = threading.Event()
        self._info_stale = threading.Event()
        self._eye = DEFAULT_CAMERA_DIR / np.linalg.norm(DEFAULT_CAMERA_DIR)
        self._eye_moved = False
        self.updates = 0  # hair updates drawn (sent to a page, or drawn unwatched)
        self.update_seconds = 0.0  # server-side wall time spent in them
        self._ups_window: list[float] = []
        self._pages: dict[int, Page] = {}  # client id -> page
        self._pages_lock = threading.Lock()
        self._hair_visible = True
        self._layout_id = 0  # counts rebuilds of the strand layout
        # per level: (layout id, frame index, samples, segments) of the newest frame drawn
        self._drawn: dict[int, tuple[int, int, np.ndarray, np.ndarray]] = {}
        # per level: (layout id, shading epoch, colours)
        self._shaded: dict[int, tuple[int, int, np.ndarray]] = {}
        self._shade_epoch = 0
        self._last_shade = -1e9
        self._draw_errors = 0
        self._frames_carry_pose = False  # wire version 2 frames carry the base pose
        self.followers = DrawnFollowers({})  # drawn from info and each frame's guides
        self._layout_stale = threading.Event()  # the follower count changed
        self._follower_slider: Any = None
        self._guide_vertices = 0

    def _add_panel(self, info: dict[str, Any]) -> None:
        """The controls (a replay: the timeline instead), the status line, and the hair
        volume's toggle (in-process only: a bus carries no grid)."""
        source = self.source
        self.replay = bool(info.get("replay")) or getattr(source, "replayer", None) is not None
        self.sender = CommandSender(self._submit, self._on_result)
        base = self._settings.get("base", {})
        self.controls = Controls(
            self.server,
            self.sender,
            self._settings,
            base_position=tuple(float(v) for v in base.get("position", self._center)),
            gizmo_scale=gizmo_scale(info),
            density_supported=_command_accepted({"hair": {"density": 1.0}})
            and self._settings.get("base_kind") != "explicit",
            record_supported=_can_record(source),
            live=not self.replay,
        )
        self.timeline: Timeline | None = None
        if self.replay:
            replayer = getattr(source, "replayer", None)
            player: Any = (
                ReplayerPlayer(replayer)
                if replayer is not None
                else BusPlayer(source.submit_command, info)
            )
            self.timeline = Timeline(self.server, player)
        self._info_seq = info.get("info_seq")
        scene = info.get("scene_name") or info.get("scene") or "scene"
        kind = "replay of " if self.replay else ""
        note = "" if self.followers.note is None else f" ({self.followers.note})"
        self.controls.set_status(
            f"{kind}{scene if isinstance(scene, str) else 'scene'}: "
            f"{self.levels.strand_count if self.levels else 0} strands{note}"
        )
        if self.followers.followers is not None:
            n = self.followers.per_guide
            with self.server.gui.add_folder("Followers", order=8):
                slider = self._follower_slider = self.server.gui.add_slider(
                    "Per guide", min=0, max=n, step=1, initial_value=n,
                    hint="drawn follower strands per simulated guide, on every page (the "
                    "view rebuilds them from the guides: the simulation is not touched)",
                )  # fmt: skip
            slider.on_update(lambda _: self.set_follower_count(int(slider.value)))
        self._density_toggle: Any = None
        self._density_cloud: Any = None
        if _interaction(source) is not None:  # in-process only: a bus carries no grid
            with self.server.gui.add_folder("Hair volume", order=9):
                self._density_toggle = self.server.gui.add_checkbox(
                    "Show density", initial_value=False,
                    hint="the hair-hair grid's nodes with hair, coloured by density over the "
                    "target: blue at half of it or less, red at 3x or more",
                )  # fmt: skip

    def _open_server(self, host: str, port: int, label: str) -> None:
        """The viser server, bound to `host`:`port` (0: a free port), no share tunnel."""
        # viser prints a banner (and "Server stopped") itself: the CLI prints the URL.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        self.port = int(self.server.get_port())
        self.host = host
        _lock_share_tunnel(self.server)
        self.url = f"http://{host}:{self.port}"
        self.server.scene.set_up_direction("+z")
        self.server.scene.world_axes.visible = False

    def _light_scene(self, info: dict[str, Any]) -> None:
        """The camera every page starts from, and cheap lights."""
        hair_length = float(self._settings.get("hair", {}).get("length", 0.0) or 0.0)
        cam, target = initial_camera(self._center, scene_radius(info), hair_length)
        self.server.initial_camera.position = tuple(float(v) for v in cam)
        self.server.initial_camera.look_at = tuple(float(v) for v in target)
        self.server.initial_camera.fov = CAMERA_FOV
        # Cheap lighting: software WebGL (headless chromium, SwiftShader) pays dearly for
        # shadow maps and image-based lighting, and the hair is lit by its own colours.
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        # No environment map: viser's page keeps its canvas at 5 % opacity until the map is
        # decoded and pre-filtered (PMREM), which software WebGL takes many seconds for:
        # the first page showed a faint, "bald" scene (docs/VIEW.md, first page).
        self.server.scene.configure_environment_map(hdri=None)
        # what the map lit instead: a soft fill, so the base's far side is not black
        self.server.scene.add_light_ambient("/lights/fill", intensity=0.6)

    def _add_base(self, info: dict[str, Any]) -> None:
        """The base surface (base frame), one mesh per distinct face colour, at its pose."""
        nodes = add_base_meshes(self.server.scene, info)
        if not nodes:
            return
        self._base_nodes.extend(nodes)
        base = self._settings.get("base", {})
        if "position" in base:
            self._base_frame.position = tuple(float(v) for v in base["position"])
        if "orientation" in base:
            self._base_frame.wxyz = tuple(float(v) for v in base["orientation"])

    def _build_hair(self, info: dict[str, Any]) -> None:
        """(Re)build the drawn strand layout of `info`: its guides and the followers its
        binding rebuilds (`web.followers`; data missing or damaged: the guides alone, and
        the status line says so)."""
        self.followers = DrawnFollowers(info, self.followers.count)
        if self.followers.note is not None:
            log.warning("view: %s", self.followers.note)
        self._guide_offsets = np.asarray(info["strand_offsets"], dtype=np.int64)
        strand_count = self._guide_offsets.shape[0] - 1
        colors = as_array(info.get("colors"), np.float32, 3)
        if colors is None or colors.shape[0] not in (1, strand_count):
            colors = np.tile(np.float32([0.35, 0.22, 0.12]), (strand_count, 1))
        elif colors.shape[0] == 1:
            colors = np.repeat(colors, strand_count, axis=0)
        self._guide_colors = colors
        self._guide_vertices = int(self._guide_offsets[-1])
        self._rest = self._rest_positions(info, self._guide_vertices)
        if self._follower_slider is not None and self.followers.followers is not None:
            self._follower_slider.max = self.followers.per_guide
        self._build_layout()

    def _build_layout(self) -> None:
        """The levels of detail of the guides and the followers drawn (followers left out
        first); each page's next update at the finest level within its level's segments."""
        S = self._guide_offsets.shape[0] - 1
        offsets, colors = self.followers.layout(self._guide_offsets, self._guide_colors)
        old = self.levels
        levels = HairLevels(offsets, colors, spline_factor=self.spline_factor, keep_first=S)
        self.levels = levels
        self._layout_id += 1
        self._drawn.clear()
        self._shaded.clear()
        self._shade_epoch += 1
        self._last_shade = time.monotonic()
        for page in self._page_list():
            with page.lock:
                budget = old.segment_count(page.policy.level) if old else self.start_segments
                page.policy = self._policy(levels.finest_within(budget))
            page.level_changed()

    def set_follower_count(self, per_guide: int | None) -> None:
        """Draw the first `per_guide` followers of each guide (None: all); no command."""
        if per_guide is not None and per_guide < 0:
            raise ValueError(f"followers per guide must be >= 0, got {per_guide}")
        self.followers.count = per_guide
        self._layout_stale.set()
        self._slot.wake()

    @staticmethod
    def _rest_positions(info: dict[str, Any], vertex_count: int) -> np.ndarray:
        """The positions in `info` (drawn before the first frame)."""
        pos = as_array(info.get("positions"), np.float32, 3)
        if pos is not None and pos.shape[0] == vertex_count:
            return pos
        # No positions yet: every vertex at the centre until the first frame.
        return np.zeros((vertex_count, 3), dtype=np.float32)

    def _policy(self, start: int) -> DetailPolicy:
        assert self.levels is not None
        return self.detail_policy(self.levels.count, start)

    def _page_list(self) -> list[Page]:
        with self._pages_lock:
            return list(self._pages.values())

    def _on_connect(self, client: viser.ClientHandle) -> None:
        def moved(camera: Any) -> None:
            d = np.asarray(camera.position, dtype=np.float64) - np.asarray(camera.look_at)
            n = float(np.linalg.norm(d))
            if n > 1e-9 and np.all(np.isfinite(d)):
                self._eye = d / n
                self._eye_moved = True

        try:
            client.camera.on_update(moved)
        except Exception as exc:
            log.debug("camera callback not attached: %s", exc)
        levels = self.levels
        assert levels is not None
        page = Page(
            client, self._policy(levels.finest_within(self.start_segments)), self._slot.wake
        )
        try:
            with self.controls.stats_folder:
                page.info = client.gui.add_markdown(self._page_line(page), order=100)
        except Exception as exc:
            log.debug("page line not added: %s", exc)
        with self._pages_lock:
            self._pages[client.client_id] = page
        self._slot.wake()  # the newest frame, drawn for the new page

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._pages_lock:
            page = self._pages.pop(client.client_id, None)
        if page is not None:
            page.close()

    def set_hair_visible(self, visible: bool) -> None:
        """Show or hide the hair on every page (and on pages that connect later)."""
        self._hair_visible = bool(visible)
        for page in self._page_list():
            for node in list(page.nodes):
                node.visible = self._hair_visible

    def page_stats(self) -> list[dict[str, Any]]:
        """Per connected page: its level of detail, what that level draws, the updates per
        second it takes, and per level the updates counted and their mean time [s]."""
        now = time.monotonic()
        levels = self.levels
        out = []
        for page in self._page_list():
            with page.lock:
                level = page.policy.level
                per_level = {
                    lv: {"updates": int(n), "mean_s": t / n if n else None}
                    for lv, (n, t) in sorted(page.level_stats.items())
                }
                changes = page.policy.changes
            out.append(
                {
                    "client_id": page.client.client_id,
                    "level": level,
                    "levels": levels.count if levels else 0,
                    "strands": levels.strands_at(level) if levels else 0,
                    "segments": levels.segment_count(level) if levels else 0,
                    "updates": page.updates,
                    "updates_per_s": page.updates_per_second(now),
                    "level_changes": changes,
                    "per_level": per_level,
                }
            )
        return out

    def _page_line(self, page: Page) -> str:
        """The page's own line in the stats folder: its level of detail."""
        levels = self.levels
        if levels is None:
            return ""
        level = page.policy.level
        lvl = levels.level(level)
        return (
            f"**This page:** {lvl.strand_count:,} of {levels.strand_count:,} strands, "
            f"spline x{lvl.spline_factor} (detail level {level}; 0 is full), "
            f"{page.updates_per_second(time.monotonic()):.1f} updates/s"
        )

    # -- commands ----------------------------------------------------------------------
    def _submit(self, command: dict[str, Any]) -> dict[str, Any]:
        return self.source.submit_command(command)

    def _on_result(
        self, command: dict[str, Any], reply: dict[str, Any], client: viser.ClientHandle | None
    ) -> None:
        if reply.get("ok"):
            apply_edit_to_settings(self._settings, command)
            hair = command.get("hair")
            if isinstance(hair, dict) and any(k in hair for k in ("color", *REBUILD_KEYS)):
                self._info_stale.set()
        self.controls.on_result(command, reply, client)

    # -- drawing -----------------------------------------------------------------------
    def _draw_loop(self) -> None:
        """Send the newest frame to each page that has taken its last update.

        The loop wakes on a new frame, on a page's answer, on a connect, and at least
        every 0.25 s (a page's stalled update steps it down: `Page.check_stall`). A page
        is ready when it has answered its last update and `max(min_interval,
        yield_interval)` has passed since it was sent; the frame is drawn once per level
        and sent to every ready page at that level. With no page and
        `idle_when_unwatched` off it draws full detail at that spacing, unsent.
        """
        last_unwatched = -1e9
        while not self._closed.is_set():
            self._slot.event.wait(0.25)
            self._slot.event.clear()
            if self._closed.is_set():
                return
            now = time.monotonic()
            spacing = max(self.min_interval, self.yield_interval)
            frame = self._slot.newest
            index = frame.index if frame is not None else -1
            pages = [p for p in self._page_list() if not p.closed]
            for page in pages:
                if page.check_stall(now):
                    log.debug("page %d stalled: level %d", page.client.client_id, page.policy.level)
            wanting = [p for p in pages if self._wants(p, index)]
            due = [p for p in wanting if p.ready(now, spacing)]
            unwatched = (
                not pages
                and not self.idle_when_unwatched
                and frame is not None
                and (0, index) != self._unwatched_key()
                and now - last_unwatched >= spacing
            )
            if due or unwatched:
                if unwatched:
                    last_unwatched = now
                try:
                    self._draw(frame, due, now)
                except Exception as exc:
                    self._draw_errors += 1
                    if self._draw_errors <= 3 or self._draw_errors % 100 == 0:
                        log.warning(
                            "view: frame %d not drawn (%d so far): %s",
                            index,
                            self._draw_errors,
                            exc,
                        )
            # sleep until the first page that waits only on the clock is ready
            waits = [p.wait_s(now, spacing) for p in wanting if p not in due]
            if not pages and not self.idle_when_unwatched and frame is not None:
                waits.append(max(0.0, last_unwatched + spacing - now))
            if waits and min(waits) < 0.25:
                self._slot.event.wait(max(0.002, min(waits)))
                self._slot.event.set()  # go round at once, as if woken

    def _unwatched_key(self) -> tuple[int, int]:
        drawn = self._drawn.get(0)
        return (0, drawn[1]) if drawn is not None and drawn[0] == self._layout_id else (0, -2)

    def _wants(self, page: Page, index: int) -> bool:
        """The page lacks the newest frame, its nodes are for another level or layout, or
        the follower count changed (a paused frame is drawn again with it)."""
        return (
            page.frame_index != index
            or page.nodes_for != (self._layout_id, page.policy.level)
            or self._layout_stale.is_set()
        )

    def _yield_to_loop(self, stats: dict[str, Any]) -> None:
        """Space the hair updates out while the loop misses its frame deadlines, and close
        them up again while it keeps them (called every half second with the source's
        stats). On shared cores the view (splines, viser's serialisation, a websocket
        send per page) and the pages' own rendering take CPU from the loop, and the
        simulation comes first: two or more late frames in a half second in which the
        view drew double the spacing (up to YIELD_MAX_INTERVAL_S), a half second with none
        shrinks it by a fifth (back to max_rate). Sources without ``late_frames`` (a
        replay) never make it yield."""
        late = int(stats.get("late_frames", 0)) + int(stats.get("skipped_periods", 0))
        previous, self._late_seen = self._late_seen, late
        drew = self.updates > self._updates_seen
        self._updates_seen = self.updates
        if previous is None or stats.get("paused"):
            return
        missed = late - previous
        if missed >= 2 and drew:
            widened = max(2.0 * self.yield_interval, self.min_interval, YIELD_MIN_INTERVAL_S)
            self.yield_interval = min(widened, YIELD_MAX_INTERVAL_S)
        elif missed == 0:
            self.yield_interval *= 0.8
            if self.yield_interval < self.min_interval:
                self.yield_interval = 0.0

    def _draw(self, frame: Frame | None, pages: list[Page], now: float) -> None:
        """Draw `frame` (None: the rest positions) at each page's level and send it."""
        t0 = time.perf_counter()
        levels = self.levels
        if (
            self._info_stale.is_set()
            or levels is None
            or (frame is not None and frame.vertex_count != self._guide_vertices)
        ):
            self._info_stale.clear()
            self.info = self.source.info()
            self._build_hair(self.info)
            levels = self.levels
            assert levels is not None
            if frame is not None and frame.vertex_count != self._guide_vertices:
                return  # a frame from before a rebuild
        elif self._layout_stale.is_set():
            self._layout_stale.clear()
            self._build_layout()
        if now - self._last_shade >= self.shade_interval or self._eye_moved:
            self._eye_moved = False
            self._shade_epoch += 1
            self._last_shade = now
        index = frame.index if frame is not None else -1
        guides = frame.positions if frame is not None else self._rest
        positions = self.followers.positions(guides, frame, (self._layout_id, index))
        if not pages:  # unwatched: full detail, sent nowhere
            samples, _ = self._level_drawing(0, index, positions)
            self._level_colors(0, samples)
        for page in pages:
            level = page.policy.level
            samples, segments = self._level_drawing(level, index, positions)
            rebuild = page.nodes_for != (self._layout_id, level)
            colors = None
            if rebuild or page.shade_epoch != self._shade_epoch:
                colors = self._level_colors(level, samples)
            self._send(page, level, segments, colors, index, now)
        if frame is not None:
            self._slot.drawn += 1
            pose = frame_pose(frame)
            if self.timeline is not None:
                self.timeline.on_frame(frame)
            if pose is not None:
                self._frames_carry_pose = True
                with self.server.atomic():
                    self._base_frame.position, self._base_frame.wxyz = pose
        self.updates += max(1, len(pages))
        self.update_seconds += time.perf_counter() - t0
        self._ups_window.extend([now] * max(1, len(pages)))

    def _level_drawing(
        self, level: int, index: int, positions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(samples, segments) of one level for frame `index`, drawn once per frame."""
        drawn = self._drawn.get(level)
        if drawn is not None and drawn[0] == self._layout_id and drawn[1] == index:
            return drawn[2], drawn[3]
        assert self.levels is not None
        lvl = self.levels.level(level)
        samples = lvl.sample(positions)
        segments = lvl.geometry.segments(samples)
        self._drawn[level] = (self._layout_id, index, samples, segments)
        return samples, segments

    def _level_colors(self, level: int, samples: np.ndarray) -> np.ndarray:
        """Colours of one level for the current shading epoch, computed once per epoch."""
        shaded = self._shaded.get(level)
        if shaded is not None and shaded[0] == self._layout_id and shaded[1] == self._shade_epoch:
            return shaded[2]
        assert self.levels is not None
        geometry = self.levels.level(level).geometry
        colors = geometry.shade(samples, shading=self.shading, eye_dir=self._eye)
        self._shaded[level] = (self._layout_id, self._shade_epoch, colors)
        return colors

    def _send(
        self,
        page: Page,
        level: int,
        segments: np.ndarray,
        colors: np.ndarray | None,
        index: int,
        now: float,
    ) -> None:
        """One hair update to one page, followed by the request it answers once taken."""
        assert self.levels is not None
        lvl = self.levels.level(level)
        key = (self._layout_id, level)
        client = page.client
        seq = page.sent(now)  # before queueing: the answer must find it in flight
        with client.atomic():
            if page.nodes_for != key:
                assert colors is not None
                for node in page.nodes:
                    node.remove()
                page.nodes = [
                    client.scene.add_line_segments(
                        f"/hair/part_{i}",
                        segments[sl],
                        colors[sl],
                        thickness=self.thickness * lvl.thickness_scale,
                        thickness_units="screen",
                        visible=self._hair_visible,
                    )
                    for i, sl in enumerate(lvl.geometry.node_slices)
                ]
                page.nodes_for = key
            else:
                for node, sl in zip(page.nodes, lvl.geometry.node_slices, strict=True):
                    node.points = segments[sl]
                    if colors is not None:
                        node.colors = colors[sl]
            client._websock_connection.queue_message(page.ack_message(seq))
        client.flush()
        page.frame_index = index
        if colors is not None:
            page.shade_epoch = self._shade_epoch

    def updates_per_second(self) -> float:
        """Hair updates drawn per second over the last 2 s (all pages together)."""
        now = time.monotonic()
        self._ups_window = [t for t in self._ups_window if now - t < 2.0]
        return len(self._ups_window) / 2.0

    def _stats_loop(self) -> None:
        last_sync = 0.0
        while not self._closed.wait(0.5):
            try:
                stats = dict(self.source.stats())
                seq = stats.get("info_seq")
                if seq is not None and seq != self._info_seq:
                    self._info_seq = seq
                    self._info_stale.set()  # colours or layout changed (any client)
                self._yield_to_loop(stats)
                stats["view_ups"] = self.updates_per_second()
                self.controls.set_stats(stats)
                self._draw_density()
                for page in self._page_list():
                    if page.info is not None and not page.closed:
                        line = self._page_line(page)
                        if page.info.content != line:
                            page.info.content = line
                if time.monotonic() - last_sync > 0.5:
                    last_sync = time.monotonic()
                    fresh = read_settings(self.source, self.info)
                    if fresh:
                        self._settings.update(fresh)
                    self.controls.sync(self._settings)
                    base = self._settings.get("base", {})
                    if not self._frames_carry_pose and "position" in base:
                        self._base_frame.position = tuple(float(v) for v in base["position"])
                        if "orientation" in base:
                            self._base_frame.wxyz = tuple(float(v) for v in base["orientation"])
                if self.timeline is not None:
                    self.timeline.refresh()
            except Exception as exc:
                log.debug("view stats: %s", exc)

    def _draw_density(self) -> None:
        """With "Show density" on: the grid's nodes with hair as a point cloud (every
        stats tick, 0.5 s); off: hidden."""
        toggle = self._density_toggle
        ia = _interaction(self.source)
        if toggle is None or ia is None or not toggle.value:
            if self._density_cloud is not None:
                self._density_cloud.visible = False
            return
        points, density = ia.snapshot()
        ratio = np.clip((density / ia.target_density - 0.5) / 2.5, 0.0, 1.0)[:, None]
        colors = ((1 - ratio) * DENSITY_LOW + ratio * DENSITY_HIGH).astype(np.uint8)
        self._density_cloud = self.server.scene.add_point_cloud(
            "/hair_density", points.astype(np.float32), colors, point_size=0.4 * ia.cell,
            point_shape="circle", precision="float32",
        )  # fmt: skip

    def close(self) -> None:
        """Detach from the source, stop the threads and the viser server (idempotent)."""
        if self._closed.is_set():
            return
        self._closed.set()
        try:
            self.source.sinks.remove(self._sink)
        except Exception as exc:
            log.debug("view sink not removed: %s", exc)
        self._sink.close()
        self.sender.close()
        if self.timeline is not None:
            self.timeline.close()
        self._draw_thread.join(timeout=5.0)
        self._stats_thread.join(timeout=5.0)
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()

    def __enter__(self) -> View:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _interaction(source: Any) -> Any:
    """The hair-hair stage of an in-process source's simulation (sim.interaction), or
    None (a bus or replay source, or a scene without [interaction])."""
    return getattr(getattr(source, "sim", None), "interaction", None)


def _can_record(source: Any) -> bool:
    """Whether `record` commands can work: a loop with a recorder, or a remote service."""
    if hasattr(source, "can_record"):
        return bool(source.can_record)
    if hasattr(source, "recorder"):
        return source.recorder is not None
    return True


def _command_accepted(command: dict[str, Any]) -> bool:
    """Whether the server's command vocabulary accepts a command (probe for optional keys)."""
    try:
        parse_command(command)
    except EditError:
        return False
    return True


def start_view(
    loop: Any, *, host: str = "127.0.0.1", port: int = 8080, spline_factor: int = 2
) -> View:
    """Open the browser view on a running `server.loop.Loop` (called by `hairsim serve`)."""
    return View(loop, host=host, port=port, spline_factor=spline_factor)
