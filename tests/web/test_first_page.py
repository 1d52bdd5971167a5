"""The first page a new user sees: the default scene served by the CLI, in headless Debian
chromium with software WebGL (SwiftShader), shows hair on the head and the whole control
panel within 20 s of the URL being printed (issue 18).

`hairsim serve head` runs as a child process, exactly as `bash scripts/start` runs it
(2,000 guides drawn as 20,000 strands, the real loop, bus and view); the test reads only what a person would:
the URL it prints, then the page, through playwright. The picture is checked where the
head is: the head's box is projected with the camera the view starts every page with
(`web.app.initial_camera`), and the pixels of the scene's brown hair in it are counted.
"""

from __future__ import annotations

import io
import math
import re
import time
from typing import Any

import numpy as np
import playwright.sync_api as playwright_sync
import pytest

from tests.processes import Proc
from tests.web.test_browser import CHROMIUM, CHROMIUM_ARGS

pytestmark = [pytest.mark.timeout(400)]

FIRST_PAGE_S = 20.0  # [s] from the URL printed to hair and the panel on the page
WIDTH, HEIGHT = 1000, 700
# The labels of every folder of the panel (the Record folder starts closed: its title),
# and the page's own line in Stats (its level of detail).
PANEL_LABELS = (
    "Wind speed", "Wind direction", "Turbulence", "Gravity", "Zero gravity", "Stiffness",
    "Damping", "Drag", "Colour", "Length", "Segments", "Density", "Integrator", "Substeps",
    "Pause", "Reset", "Record", "Stats", "This page:",
)  # fmt: skip
# Hair covering the head: at least this share of the head's projected box is hair.
MIN_HAIR_SHARE = 0.25


def head_box(width: int, height: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) pixels of the default head's bounding box as the page's first
    camera sees it (pinhole projection of the box's corners, up +z)."""
    from sim.scene import load_scene
    from web.app import CAMERA_FOV, initial_camera

    spec = load_scene("head")
    center = np.asarray(spec.base.center, dtype=np.float64)
    axes = np.asarray(spec.base.semi_axes, dtype=np.float64)
    # the view frames the base's extent (its largest diameter) and the hair's length
    radius = max(0.2, 2.0 * float(2.0 * axes.max()))
    position, look_at = initial_camera(center, radius, float(spec.hair.length))
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    focal = 0.5 * height / math.tan(0.5 * CAMERA_FOV)
    xs, ys = [], []
    for corner in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T:
        d = center + corner * axes - position
        depth = float(d @ forward)
        xs.append(0.5 * width + focal * float(d @ right) / depth)
        ys.append(0.5 * height - focal * float(d @ up) / depth)
    return int(min(xs)), int(min(ys)), math.ceil(max(xs)), math.ceil(max(ys))


def hair_mask(rgb: np.ndarray) -> np.ndarray:
    """Pixels of the head scene's brown hair, told apart from its skin in linear RGB (the
    page encodes linear colours to sRGB): the hair is linear (0.30, 0.18, 0.09), shaded
    darker at the roots, so blue / red is about 0.2 and green / red about 0.6 at any
    brightness; the lit skin has blue / red above 0.35 and green / red about 0.8 (both
    measured in the page), the background is white, the gizmo pure colours."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    return (r > 0.02) & (r < 0.6) & (b < 0.28 * r) & (g < 0.75 * r) & (g > 0.35 * r)


def hair_share(png: bytes, box: tuple[int, int, int, int]) -> float:
    """The share of the box's pixels that are hair."""
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    x0, y0, x1, y1 = box
    region = rgb[max(0, y0) : y1, max(0, x0) : x1]
    return float(hair_mask(region).mean()) if region.size else 0.0


def missing_labels(page: Any) -> list[str]:
    text = page.evaluate("document.body ? document.body.innerText : ''")
    return [label for label in PANEL_LABELS if label not in text]


def test_first_page_shows_hair_and_the_panel_within_20_s(tmp_path: Any) -> None:
    box = head_box(WIDTH, HEIGHT)
    assert 0 <= box[0] < box[2] <= WIDTH and 0 <= box[1] < box[3] <= HEIGHT, box
    serve = Proc("serve", "head", "--port", "0", "--name", "firstpage")
    try:
        line = serve.wait_line("view: ", timeout=300)  # a cold Numba cache compiles first
        url = line.split()[1]
        printed = time.monotonic()
        deadline = printed + FIRST_PAGE_S
        with playwright_sync.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
                page.goto(url, timeout=1e3 * FIRST_PAGE_S)
                log = [f"page loaded at {time.monotonic() - printed:.1f} s"]
                try:  # the panel first (cheap to ask), then pictures until hair shows
                    page.wait_for_function(
                        f"(() => {{ const t = document.body ? document.body.innerText : '';"
                        f" return {list(PANEL_LABELS)!r}.every((w) => t.includes(w)); }})()",
                        timeout=max(1.0, 1e3 * (deadline - time.monotonic())),
                        polling=200,
                    )
                    log.append(f"panel at {time.monotonic() - printed:.1f} s")
                except playwright_sync.TimeoutError:
                    pass
                share, missing, shots = 0.0, missing_labels(page), 0
                while not missing and time.monotonic() < deadline and shots < 40:
                    left = deadline - time.monotonic()
                    try:
                        png = page.screenshot(timeout=max(1.0, 1e3 * left))
                    except playwright_sync.TimeoutError:
                        break
                    shots += 1
                    (tmp_path / f"first_page_{shots}.png").write_bytes(png)
                    share = hair_share(png, box)
                    log.append(
                        f"shot {shots} at {time.monotonic() - printed:.1f} s: {100 * share:.0f} % hair"
                    )
                    if share >= MIN_HAIR_SHARE:
                        break
                    time.sleep(0.3)
                seen = time.monotonic() - printed
                assert not missing, f"after {seen:.1f} s no {missing} ({'; '.join(log)})"
                assert share >= MIN_HAIR_SHARE, (
                    f"{100 * share:.1f} % of the head's box is hair after {seen:.1f} s "
                    f"(box {box}; {'; '.join(log)}; pictures in {tmp_path})"
                )
                assert seen <= FIRST_PAGE_S + 1.0, f"hair and panel took {seen:.1f} s"
                print(f"first page: {'; '.join(log)}")  # shown with pytest -s
                # The page says what it is sent: software WebGL cannot take every strand
                # (960,000 segments) at full spline detail a few times a second.
                text = page.evaluate("document.body.innerText")
                m = re.search(r"This page: ([\d,]+) of ([\d,]+) strands.*detail level (\d+)", text)
                assert m, text
                line = m.group(0)
                shown, total = (int(m.group(i).replace(",", "")) for i in (1, 2))
                assert total == 20_000 and 100 <= shown < total, line
            finally:
                browser.close()
    finally:
        serve.stop()
    assert serve.popen.returncode is not None
