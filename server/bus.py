"""The Zenoh bus: sessions on loopback, key expressions, and a Loop published under them.

Key expressions, all under ``hairsim/<name>/`` (DESIGN §4):

    frame          every frame in the wire format (sim/frame.py, docs/WIRE.md)
    stats          loop figures, JSON, once a second (`server.loop.Loop.stats`)
    info           queryable: the info object, JSON (`server.loop.info_json`)
    control        queryable: a get whose payload is a JSON command -> the JSON reply;
                   a put of a JSON command is answered on control/reply
    control/reply  one JSON reply per command that arrived as a put
    tick           (workers) the coordinator's per-frame step order, JSON
    part/<k>       (workers) the partial frame of the worker whose first partition is k
    worker/<k>     (workers) queryable: a worker announces its partitions and scene

Sessions (DESIGN §5-§6): peer mode by default, multicast scouting and gossip off, only the
endpoints given (``tcp/127.0.0.1:<port>``), so no UDP socket is opened and nothing binds
beyond what the user asked for. A process that only connects (no listen endpoint) runs in
client mode by default ("auto"): a Zenoh router forwards between its clients but, with
gossip off, not between peers, and a peer also serves the clients connected to it.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from server.sinks import SinkLatest
from sim.frame import Frame

if TYPE_CHECKING:
    import zenoh

    from server.loop import Loop

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "Bus",
    "BusError",
    "Keys",
    "RingSubscriber",
    "check_endpoint",
    "check_name",
    "open_session",
    "process_udp_sockets",
    "query_json",
    "resolve_mode",
    "session_settings",
]

log = logging.getLogger("hairsim.bus")

KEY_ROOT = "hairsim"
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
Mode = Literal["peer", "client", "router"]

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
_ENDPOINT = re.compile(r"^(tcp|tls|quic|ws|unixsock-stream)/\S+$")


class BusError(RuntimeError):
    """A bus operation failed (no reply, bad configuration); the message says why."""


def check_name(name: str) -> str:
    """A service name usable as one key-expression chunk: 1-64 of A-Z a-z 0-9 _ . -"""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(
            f"name {name!r}: use 1-64 letters, digits, '_', '.' or '-' "
            "(no '/', '*', '$', '?', '#' or spaces)"
        )
    return name


def check_endpoint(endpoint: str) -> str:
    """A Zenoh endpoint such as ``tcp/127.0.0.1:7447`` (UDP is refused: no datagrams)."""
    if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint):
        raise ValueError(
            f"endpoint {endpoint!r}: expected PROTOCOL/ADDRESS such as tcp/127.0.0.1:7447 "
            "(protocols: tcp, tls, quic, ws, unixsock-stream)"
        )
    return endpoint


def resolve_mode(mode: str, listen: Sequence[str], connect: Sequence[str]) -> Mode:
    """'auto' -> 'client' when the session only connects, else 'peer'; others unchanged."""
    if mode == "auto":
        return "client" if connect and not listen else "peer"
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode {mode!r}: expected auto, peer, client or router")
    return mode  # type: ignore[return-value]


def session_settings(
    *,
    mode: str = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    gossip: bool = False,
) -> dict[str, Any]:
    """The Zenoh configuration keys this project sets, as {key: JSON value}.

    Multicast scouting is always off (no UDP socket, no datagrams to other hosts); gossip
    is off unless asked for; the endpoints are exactly those given (none by default, so a
    peer that is given no --listen does not listen at all).
    """
    listen = [check_endpoint(e) for e in listen]
    connect = [check_endpoint(e) for e in connect]
    return {
        "mode": resolve_mode(mode, listen, connect),
        "listen/endpoints": listen,
        "connect/endpoints": connect,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": bool(gossip),
    }


def open_session(
    *,
    mode: str = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    gossip: bool = False,
    retry_for: float = 0.0,
    on_retry: Callable[[str], None] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session with `session_settings` (see there).

    Args:
        retry_for: [s] keep trying this long while a --connect endpoint does not answer
            yet (a router or server that is still starting); 0 tries once.
        on_retry: called once with the error before the first retry.

    Raises:
        BusError: the session could not be opened (busy port, nobody at the endpoint, ...).
    """
    import zenoh

    settings = session_settings(mode=mode, listen=listen, connect=connect, gossip=gossip)
    deadline = time.monotonic() + retry_for
    retried = False
    while True:
        config = zenoh.Config()
        for key, value in settings.items():
            config.insert_json5(key, json.dumps(value))
        try:
            return zenoh.open(config)
        except Exception as exc:  # zenoh.ZError: a busy port, an unreachable endpoint, ...
            error = f"cannot open a Zenoh session ({settings}): {exc}"
            unreachable = settings["connect/endpoints"] and "connect" in str(exc).lower()
            if not unreachable or time.monotonic() >= deadline:
                raise BusError(error) from exc
            if not retried and on_retry is not None:
                on_retry(error)
            retried = True
            time.sleep(0.25)


def process_udp_sockets(pid: int | str = "self") -> list[int]:
    """Inodes of the UDP sockets (IPv4 and IPv6) that process `pid` holds open."""
    inodes: set[int] = set()
    fd_dir = f"/proc/{pid}/fd"
    for fd in os.listdir(fd_dir):
        try:
            target = os.readlink(f"{fd_dir}/{fd}")
        except OSError:
            continue  # closed meanwhile (the listdir's own fd, for one)
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    udp: set[int] = set()
    for table in ("udp", "udp6", "udplite", "udplite6"):
        try:
            with open(f"/proc/{pid}/net/{table}") as fh:
                next(fh, None)
                for line in fh:
                    fields = line.split()
                    if len(fields) > 9:
                        udp.add(int(fields[9]))
        except FileNotFoundError:
            continue
    return sorted(inodes & udp)


@dataclass(frozen=True)
class Keys:
    """The key expressions of service `name` (see the module docstring)."""

    name: str

    def __post_init__(self) -> None:
        check_name(self.name)

    @property
    def prefix(self) -> str:
        return f"{KEY_ROOT}/{self.name}"

    @property
    def frame(self) -> str:
        return f"{self.prefix}/frame"

    @property
    def stats(self) -> str:
        return f"{self.prefix}/stats"

    @property
    def info(self) -> str:
        return f"{self.prefix}/info"

    @property
    def control(self) -> str:
        return f"{self.prefix}/control"

    @property
    def control_reply(self) -> str:
        return f"{self.prefix}/control/reply"

    @property
    def tick(self) -> str:
        return f"{self.prefix}/tick"

    def part(self, first_partition: int) -> str:
        return f"{self.prefix}/part/{int(first_partition)}"

    @property
    def parts(self) -> str:
        return f"{self.prefix}/part/*"

    def worker(self, first_partition: int) -> str:
        return f"{self.prefix}/worker/{int(first_partition)}"

    @property
    def workers(self) -> str:
        return f"{self.prefix}/worker/*"


class RingSubscriber:
    """A subscriber that keeps only the newest `capacity` samples (Zenoh ring channel).

    A reader that falls behind gets the latest data, never a backlog: memory stays bounded
    however slow it is. ``recv(timeout)`` polls every `poll` seconds.
    """

    def __init__(
        self, session: zenoh.Session, key: str, *, capacity: int = 2, poll: float = 0.0005
    ) -> None:
        import zenoh

        if not 1 <= capacity <= 16:
            raise ValueError(f"capacity must be in [1, 16], got {capacity}")
        self.key = key
        self.poll = poll
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))

    def try_recv(self) -> zenoh.Sample | None:
        """The oldest kept sample, or None at once."""
        return self._sub.try_recv()

    def recv(self, timeout: float) -> zenoh.Sample | None:
        """The oldest kept sample, waiting up to `timeout` [s]; None if none came."""
        deadline = time.monotonic() + timeout
        while True:
            sample = self._sub.try_recv()
            if sample is not None:
                return sample
            if time.monotonic() >= deadline:
                return None
            time.sleep(self.poll)

    def latest(self, timeout: float) -> zenoh.Sample | None:
        """The newest kept sample (older ones discarded), waiting up to `timeout` [s]."""
        sample = self.recv(timeout)
        while sample is not None:
            newer = self._sub.try_recv()
            if newer is None:
                break
            sample = newer
        return sample

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # already undeclared, or the session closed first
            pass


def query_json(
    session: zenoh.Session,
    key: str,
    payload: bytes | str | None = None,
    *,
    timeout: float = 5.0,
) -> dict[str, Any]:
    """Get `key` (with an optional payload) and decode the first reply as JSON.

    Raises:
        BusError: no reply within `timeout` [s], an error reply, or a reply that is not JSON.
    """
    kwargs: dict[str, Any] = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload.encode() if isinstance(payload, str) else payload
    errors = []
    for reply in session.get(key, **kwargs):
        if reply.ok is not None:
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except (ValueError, UnicodeDecodeError) as exc:
                raise BusError(f"{key}: reply is not JSON: {exc}") from exc
        errors.append(reply.err.payload.to_string() if reply.err else "error")
    if errors:
        raise BusError(f"{key}: error reply: {'; '.join(errors)}")
    raise BusError(f"{key}: no reply within {timeout:g} s (is the service running?)")


class Bus:
    """Publishes a `Loop` on a Zenoh session under ``hairsim/<name>/`` and takes its controls.

    Frames go through a `SinkLatest` (the put runs on its own thread, newest frame wins), so
    the loop never waits for Zenoh; the publisher drops rather than blocks when the network
    is congested (``CongestionControl.DROP``). Stats are published every `stats_interval`
    seconds by a thread of the bus. Queryable and subscriber callbacks only validate and
    queue (`Loop.submit_command`), so a flood of bad commands costs the loop nothing.

    Args:
        loop: the loop to publish.
        session: an open Zenoh session (see `open_session`); the caller closes it.
        name: the key prefix's name (default ``loop.name``).
        stats_interval: [s] between stats publications.
    """

    def __init__(
        self,
        loop: Loop,
        session: zenoh.Session,
        *,
        name: str | None = None,
        stats_interval: float = 1.0,
    ) -> None:
        import zenoh

        self.loop = loop
        self.session = session
        self.keys = Keys(name or loop.name)
        self.stats_interval = float(stats_interval)
        self.frames_sent = 0
        self.bytes_sent = 0
        self.replies_sent = 0
        self._closed = False
        self._stop = threading.Event()
        self._frame_pub = session.declare_publisher(
            self.keys.frame,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA,
        )
        self._stats_pub = session.declare_publisher(self.keys.stats)
        self._reply_pub = session.declare_publisher(
            self.keys.control_reply, priority=zenoh.Priority.INTERACTIVE_HIGH
        )
        self._info_q = session.declare_queryable(self.keys.info, self._on_info)
        self._control_q = session.declare_queryable(self.keys.control, self._on_control_query)
        self._control_sub = session.declare_subscriber(self.keys.control, self._on_control_put)
        self.sink = SinkLatest(self._publish_frame, name=f"zenoh:{self.keys.frame}")
        loop.sinks.add(self.sink)
        self._stats_thread = threading.Thread(
            target=self._stats_run, name=f"stats-{self.keys.name}", daemon=True
        )
        self._stats_thread.start()

    # -- outgoing ----------------------------------------------------------------------
    def _publish_frame(self, frame: Frame, payload: bytes) -> None:
        self._frame_pub.put(payload)
        self.frames_sent += 1
        self.bytes_sent += len(payload)

    def publish_stats(self) -> dict[str, Any]:
        """Publish the loop's stats now; returns them."""
        stats = self.loop.stats()
        self._stats_pub.put(json.dumps(stats, separators=(",", ":")))
        return stats

    def _stats_run(self) -> None:
        while not self._stop.wait(self.stats_interval):
            try:
                self.publish_stats()
            except Exception:
                if self._closed:
                    return
                log.exception("stats: publish failed")

    # -- incoming ----------------------------------------------------------------------
    def _submit(self, zbytes: Any) -> dict[str, Any]:
        if zbytes is None:
            return self.loop.submit_command(b"")
        size = len(zbytes)
        if size > self.loop.max_payload:  # refuse before copying the payload out of Zenoh
            return self.loop.refuse(f"payload of {size} bytes exceeds {self.loop.max_payload}")
        return self.loop.submit_command(zbytes.to_bytes())

    def _on_control_query(self, query: zenoh.Query) -> None:
        try:
            reply = self._submit(query.payload)
        except Exception as exc:  # never let a client's command crash the callback
            log.exception("control query failed")
            reply = {"ok": False, "error": f"internal error: {exc}"}
        query.reply(self.keys.control, json.dumps(reply))
        self.replies_sent += 1

    def _on_control_put(self, sample: zenoh.Sample) -> None:
        try:
            reply = self._submit(sample.payload)
        except Exception as exc:
            log.exception("control put failed")
            reply = {"ok": False, "error": f"internal error: {exc}"}
        self._reply_pub.put(json.dumps(reply))
        self.replies_sent += 1

    def _on_info(self, query: zenoh.Query) -> None:
        try:
            payload = self.loop.info_bytes()
        except Exception as exc:
            log.exception("info failed")
            query.reply_err(json.dumps({"ok": False, "error": str(exc)}))
            return
        query.reply(self.keys.info, payload)

    def close(self) -> None:
        """Stop publishing and undeclare everything (the session stays open); idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self.loop.sinks.remove(self.sink)
        self.sink.close()
        for entity in (
            self._control_sub,
            self._control_q,
            self._info_q,
            self._reply_pub,
            self._stats_pub,
            self._frame_pub,
        ):
            try:
                entity.undeclare()
            except Exception:  # the session may be closing already
                pass
        if self._stats_thread is not threading.current_thread():
            self._stats_thread.join(1.0)
