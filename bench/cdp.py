"""Headless Debian chromium for the benchmarks, driven over the DevTools protocol.

    with Browser(CHROMIUM_ARGS) as browser:
        page = browser.new_page(url, width=1000, height=700, init_script=js)
        page.wait_for("document.querySelector('canvas') !== null", timeout=60)
        counts = page.evaluate("window.__hairsim.hair")

Why not playwright here (the browser tests use it): playwright enables the Network
domain on every page, and chromium then copies every websocket frame the page receives
to the driver, base64 inside JSON, which playwright's node driver parses and hands on to
the Python client, which parses and decodes it again. For the view that is every hair
update (3 MB for bench_view's 2,000 strands, 5.8 MB per tab for the head) paid three
times over in CPU, on the cores the page and the service share, and in the benchmark's
own process (measured 2026-12-15: 63 % of the GIL samples of the load bench's loop
process were playwright decoding frames; a page not read by its driver piled the frames
up in memory). A browser a person opens spends none of that, so the benchmarks use
these few commands instead: Target (open and close tabs), Page (an init script,
navigate) and Runtime (evaluate). No event domain is enabled, so nothing is copied.
Each tab opens in a window of its own: the tabs of one window other than the front one
are hidden, and a hidden page draws nothing.

The DevTools endpoint binds 127.0.0.1 on a port chromium picks (the line it prints
names it); every wait is bounded.
"""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import tempfile
import threading
import time
from collections import deque
from typing import Any

from websockets.sync.client import ClientConnection, connect


class BrowserError(RuntimeError):
    """Chromium did not start, or a DevTools command failed or timed out."""


class Browser:
    """One headless chromium process (`prefix` runs before it, e.g. `chrt --idle 0`)."""

    def __init__(
        self,
        args: list[str],
        *,
        prefix: list[str] | None = None,
        executable: str | None = None,
        timeout: float = 60.0,
    ) -> None:
        exe = executable or shutil.which("chromium")
        if exe is None:
            raise BrowserError("Debian chromium not found (apt-get install chromium)")
        self._profile = tempfile.TemporaryDirectory(prefix="hairsim-chromium-")
        command = [
            *(prefix or []),
            exe,
            *args,
            "--remote-debugging-port=0",  # chromium picks a free port on 127.0.0.1
            f"--user-data-dir={self._profile.name}",
            "about:blank",
        ]
        self._proc = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self._log: deque[str] = deque(maxlen=40)
        self._endpoint: str | None = None
        self._ready = threading.Event()
        threading.Thread(target=self._drain, daemon=True).start()  # a full pipe blocks it
        if not self._ready.wait(timeout) or self._endpoint is None:
            try:  # its stderr closed: it exits (or, timed out, is still running)
                status: int | None = self._proc.wait(1.0)
            except subprocess.TimeoutExpired:
                status = None
            self._proc.kill()
            self._profile.cleanup()
            why = f"exited with status {status}" if status is not None else f"in {timeout:g} s"
            tail = "\n".join(self._log)
            raise BrowserError(f"{exe}: no DevTools endpoint printed ({why}):\n{tail}")
        self._ws: ClientConnection = connect(self._endpoint, max_size=2**24, open_timeout=timeout)
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self.timeout = timeout

    def _drain(self) -> None:
        assert self._proc.stderr is not None
        for line in self._proc.stderr:
            self._log.append(line.rstrip())
            if self._endpoint is None and "DevTools listening on " in line:
                self._endpoint = line.split("DevTools listening on ", 1)[1].strip()
                self._ready.set()
        self._ready.set()  # exited before printing it

    def call(
        self, method: str, params: dict[str, Any] | None = None, *,
        session: str | None = None, timeout: float | None = None,
    ) -> dict[str, Any]:  # fmt: skip
        """Send one DevTools command and return its result (events in between are dropped)."""
        limit = self.timeout if timeout is None else timeout
        message: dict[str, Any] = {"id": next(self._ids), "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        end = time.monotonic() + limit
        with self._lock:
            self._ws.send(json.dumps(message))
            while True:
                left = end - time.monotonic()
                if left <= 0:
                    raise BrowserError(f"{method}: no answer from chromium in {limit:g} s")
                try:
                    reply = json.loads(self._ws.recv(timeout=left))
                except TimeoutError:
                    continue
                if reply.get("id") != message["id"]:
                    continue  # an event, or an answer to an abandoned call
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error'].get('message', reply['error'])}")
                return dict(reply.get("result", {}))

    def new_page(
        self, url: str, *, width: int = 1000, height: int = 700, init_script: str | None = None
    ) -> Page:
        """A new tab of `width` x `height` CSS pixels showing `url`, with `init_script` run
        in every document before the page's own scripts."""
        target = self.call("Target.createTarget", {"url": "about:blank", "newWindow": True})[
            "targetId"
        ]
        session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})[
            "sessionId"
        ]
        page = Page(self, target, session)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
            session=session,
        )
        if init_script is not None:
            self.call("Page.enable", session=session)  # the script needs it; its events are few
            self.call(
                "Page.addScriptToEvaluateOnNewDocument", {"source": init_script}, session=session
            )
        self.call("Page.navigate", {"url": url}, session=session)
        return page

    def close(self) -> None:
        """Close chromium (killed if it does not exit within 10 s) and remove its profile."""
        try:
            self.call("Browser.close", timeout=5.0)
        except Exception:
            pass
        try:
            self._proc.wait(10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(10)
        try:
            self._ws.close()
        except Exception:
            pass
        self._profile.cleanup()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Page:
    """One tab of a `Browser`."""

    def __init__(self, browser: Browser, target: str, session: str) -> None:
        self.browser, self.target, self.session = browser, target, session

    def evaluate(self, expression: str, *, timeout: float | None = None) -> Any:
        """The JSON value of a JavaScript expression (a promise is awaited)."""
        result = self.browser.call(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True, "awaitPromise": True},
            session=self.session,
            timeout=timeout,
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            raise BrowserError(f"page: {text}")
        return result.get("result", {}).get("value")

    def wait_for(self, expression: str, *, timeout: float, interval: float = 0.2) -> bool:
        """Poll `expression` until it is truthy (True) or `timeout` seconds pass (False)."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return False
            try:
                if self.evaluate(expression, timeout=left):
                    return True
            except BrowserError:
                pass  # the page is still loading, or too starved to answer in time
            time.sleep(min(interval, max(0.0, end - time.monotonic())))

    def close(self) -> None:
        self.browser.call("Target.closeTarget", {"targetId": self.target})
