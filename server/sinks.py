"""Sinks: where frames go. One producer (the loop), many sinks; a slow sink drops, never blocks.

Every consumer of frames (the Zenoh bus, the MCAP recorder, the browser view, tests) is a
`Sink`: the loop calls ``offer(frame, payload)`` once per frame, on its own thread, with the
`Frame` and its wire bytes (`sim.frame.encode_frame`, encoded once for all sinks). ``offer``
must return at once: a sink with slow work hands it to a `LatestSlot` (a thread and a slot
of size one, newest wins), so a slow consumer skips frames instead of holding up the loop
or queueing without bound. `FanOut` is the loop's list of sinks.

    loop --offer--> FanOut --offer--> SinkNull
                              \\-----> SinkLatest(work) --slot(1)--> thread: work(frame, payload)
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, Protocol, TypeVar, runtime_checkable

from sim.frame import Frame

__all__ = ["FanOut", "LatestSlot", "Sink", "SinkLatest", "SinkNull"]

log = logging.getLogger("hairsim.sinks")

T = TypeVar("T")

SLOW_OFFER_S = 0.002
"""[s] A sink whose ``offer`` takes this long on average (over about 20 frames) breaks the
never-block rule: logged. Single slow offers happen (the loop thread waits for the GIL or
the CPU), so only the average counts, or one offer over `STALL_OFFER_S`."""
STALL_OFFER_S = 0.050
"""[s] One ``offer`` this slow is logged at once."""


@runtime_checkable
class Sink(Protocol):
    """A consumer of frames.

    ``offer`` is called on the loop's thread once per published frame and must never block:
    a sink that cannot take the frame now drops it (and counts the drop). ``close`` releases
    the sink's resources; it is called once, and further offers may be ignored.
    """

    def offer(self, frame: Frame, payload: bytes) -> None:
        """Take (or drop) one frame; `payload` is its wire encoding. Returns at once."""
        ...

    def close(self) -> None:
        """Stop and release resources; idempotent."""
        ...


class SinkNull:
    """A sink that counts frames and keeps nothing (for tests and benchmarks)."""

    def __init__(self) -> None:
        self.offered = 0
        self.bytes = 0
        self.closed = False

    def offer(self, frame: Frame, payload: bytes) -> None:
        self.offered += 1
        self.bytes += len(payload)

    def close(self) -> None:
        self.closed = True


class LatestSlot(Generic[T]):
    """A worker thread fed through a slot of size one: the newest item wins.

    ``offer(item)`` stores the item and wakes the thread, replacing an item that the thread
    has not started yet (that item is dropped and counted). The thread calls ``work(item)``
    for each item it takes; an exception in `work` is logged (at most once per
    `log_interval` seconds) and counted, and the thread carries on.

    Attributes:
        offered: items given to ``offer``.
        done: items whose ``work`` returned.
        dropped: items replaced before the thread took them.
        errors: items whose ``work`` raised.
        busy_s: [s] total wall time spent in ``work``.
    """

    def __init__(
        self, work: Callable[[T], Any], *, name: str = "latest-slot", log_interval: float = 10.0
    ) -> None:
        self._work = work
        self._name = name
        self._cond = threading.Condition()
        self._item: T | None = None
        self._has_item = False
        self._closed = False
        self._log_interval = log_interval
        self._last_log = -1e9
        self.offered = 0
        self.done = 0
        self.dropped = 0
        self.errors = 0
        self.busy_s = 0.0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def offer(self, item: T) -> bool:
        """Put `item` in the slot; returns True if it replaced an older, unprocessed item."""
        with self._cond:
            if self._closed:
                return False
            replaced = self._has_item
            self._item, self._has_item = item, True
            self.offered += 1
            if replaced:
                self.dropped += 1
            self._cond.notify()
        return replaced

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._has_item and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                item, self._item, self._has_item = self._item, None, False
            t0 = time.perf_counter()
            try:
                self._work(item)  # type: ignore[arg-type]
                self.done += 1
            except Exception:  # a sink's failure must not end its thread
                self.errors += 1
                now = time.monotonic()
                if now - self._last_log >= self._log_interval:
                    self._last_log = now
                    log.exception("%s: work failed (%d errors so far)", self._name, self.errors)
            finally:
                self.busy_s += time.perf_counter() - t0

    @property
    def pending(self) -> bool:
        """True while an item waits in the slot."""
        return self._has_item

    def close(self, timeout: float = 1.0) -> None:
        """Drop any waiting item and stop the thread (waits up to `timeout` [s] for `work`)."""
        with self._cond:
            self._closed = True
            if self._has_item:
                self._item, self._has_item = None, False
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)


class SinkLatest:
    """A sink that runs slow ``work(frame, payload)`` on its own thread, newest frame first.

    The loop never waits for `work`: while it runs, newer frames replace each other in a
    slot of one and the replaced ones are dropped (counted in ``dropped``).
    """

    def __init__(
        self,
        work: Callable[[Frame, bytes], Any],
        *,
        name: str = "sink",
        log_interval: float = 10.0,
    ) -> None:
        self.name = name
        self._slot: LatestSlot[tuple[Frame, bytes]] = LatestSlot(
            lambda item: work(*item), name=name, log_interval=log_interval
        )

    def offer(self, frame: Frame, payload: bytes) -> None:
        self._slot.offer((frame, payload))

    @property
    def offered(self) -> int:
        return self._slot.offered

    @property
    def done(self) -> int:
        return self._slot.done

    @property
    def dropped(self) -> int:
        return self._slot.dropped

    @property
    def errors(self) -> int:
        return self._slot.errors

    @property
    def busy_s(self) -> float:
        """[s] total wall time spent in `work`."""
        return self._slot.busy_s

    def close(self) -> None:
        self._slot.close()


class FanOut:
    """One producer, many sinks: ``offer`` passes each frame to every sink in turn.

    Sinks are added and removed from any thread (the list is replaced, never changed in
    place, so an offer in progress sees a consistent list). A sink that raises is logged
    (rate-limited) and counted, and the others still get the frame; a sink whose ``offer``
    takes longer than `SLOW_OFFER_S` on average breaks the never-block rule and is logged.
    """

    def __init__(self, *, log_interval: float = 10.0) -> None:
        self._sinks: tuple[Sink, ...] = ()
        self._lock = threading.Lock()
        self._log_interval = log_interval
        self._last_log: dict[str, float] = {}
        self._mean_s: dict[int, float] = {}  # id(sink) -> moving mean of offer time [s]
        self.offered = 0
        self.errors = 0
        self.slow_offers = 0

    def add(self, sink: Sink) -> Sink:
        """Add a sink (it gets frames from the next offer on); returns it."""
        if not callable(getattr(sink, "offer", None)) or not callable(getattr(sink, "close", None)):
            raise TypeError(f"a sink needs offer(frame, payload) and close(), got {sink!r}")
        with self._lock:
            self._sinks = (*self._sinks, sink)
        return sink

    def remove(self, sink: Sink) -> None:
        """Remove a sink (not closed: the caller owns it now); unknown sinks are ignored."""
        with self._lock:
            self._sinks = tuple(s for s in self._sinks if s is not sink)
        self._mean_s.pop(id(sink), None)

    @property
    def sinks(self) -> tuple[Sink, ...]:
        """The current sinks, in the order they get frames."""
        return self._sinks

    def __len__(self) -> int:
        return len(self._sinks)

    def offer(self, frame: Frame, payload: bytes) -> None:
        """Offer the frame to every sink; never raises, never waits for a sink."""
        self.offered += 1
        for sink in self._sinks:
            t0 = time.perf_counter()
            try:
                sink.offer(frame, payload)
            except Exception:
                self.errors += 1
                self._log(sink, "offer raised", exc=True)
            elapsed = time.perf_counter() - t0
            key = id(sink)
            mean = self._mean_s.get(key, 0.0) * 0.95 + elapsed * 0.05
            self._mean_s[key] = mean
            if elapsed > STALL_OFFER_S or mean > SLOW_OFFER_S:
                self.slow_offers += 1
                self._log(
                    sink,
                    f"offer took {elapsed * 1e3:.1f} ms (mean {mean * 1e3:.2f} ms; "
                    "sinks must not block)",
                )

    def _log(self, sink: Sink, message: str, *, exc: bool = False) -> None:
        key = f"{id(sink)}:{'raised' if exc else 'slow'}"
        now = time.monotonic()
        if now - self._last_log.get(key, -1e9) < self._log_interval:
            return
        self._last_log[key] = now
        name = getattr(sink, "name", type(sink).__name__)
        if exc:
            log.exception("sink %s: %s", name, message)
        else:
            log.warning("sink %s: %s", name, message)

    @property
    def dropped(self) -> int:
        """Frames dropped by all sinks together (those that count drops in ``dropped``)."""
        return sum(int(getattr(s, "dropped", 0)) for s in self._sinks)

    def describe(self) -> list[dict[str, Any]]:
        """Per sink: name and the counters it has (offered, done, dropped, errors)."""
        out = []
        for s in self._sinks:
            row: dict[str, Any] = {"name": getattr(s, "name", type(s).__name__)}
            for key in ("offered", "done", "dropped", "errors"):
                if hasattr(s, key):
                    row[key] = int(getattr(s, key))
            out.append(row)
        return out

    def close(self) -> None:
        """Close and remove every sink (errors are logged, the rest still close)."""
        with self._lock:
            sinks, self._sinks = self._sinks, ()
        for s in sinks:
            try:
                s.close()
            except Exception:
                log.exception("sink %s: close raised", getattr(s, "name", type(s).__name__))
