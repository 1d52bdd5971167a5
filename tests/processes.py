"""Shared helpers for tests that start hairsim processes: free loopback ports and a
`python -m server.cli ...` child whose output lines are collected by a thread."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"}


# Four still strands hanging from fixed roots, pbd: a cheap scene for loop and service tests.
CALM = """
[simulation]
integrator = "pbd"
frame_rate = 60
substeps = 2
iterations = 4
[wind]
velocity = [0.0, 0.0, 0.0]
[hair]
preset = "wisp"
length = 0.3
segments = 20
[base]
kind = "explicit"
roots = [[0.0, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, 0.10, 0.0], [0.0, 0.15, 0.0]]
directions = [[0.0, 0.0, -1.0]]
"""

# A nodding ellipsoid head (scripted base, collisions in a moving frame), float64, 40
# strands: the scene of the worker and fault tests.
NODDING = """
[simulation]
integrator = "implicit"
order = 2
frame_rate = 60
substeps = 2
dtype = "float64"
[wind]
velocity = [0.0, -1.0, 0.0]
turbulence = 0.3
[hair]
preset = "wisp"
length = 0.2
segments = 10
[base]
kind = "ellipsoid"
center = [0.0, 0.0, 1.6]
semi_axes = [0.08, 0.10, 0.115]
phi = [0.0, 2.0]
theta = [0.0, 6.283185307179586]
strand_count = 40
seed = 3
[base.motion]
kind = "nod"
amplitude = 0.4
frequency = 1.5
"""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listening_sockets(pid: int) -> list[tuple[str, int]]:
    """(IPv4 address as dotted quad or IPv6 hex, port) of each TCP socket `pid` listens on."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    listening = []
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and int(f[9]) in inodes:  # state LISTEN, our socket
                address, port = f[1].split(":")
                if table == "tcp":
                    address = socket.inet_ntoa(bytes.fromhex(address)[::-1])
                listening.append((address, int(port, 16)))
    return listening


class Proc:
    """A `python -m server.cli ...` child; output lines collected by a thread."""

    stop_signal = signal.SIGINT

    def __init__(self, *args: str) -> None:
        self.args = args
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "server.cli", *args],
            cwd=ROOT,
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line)
        self._q.put(None)

    def wait_line(self, prefix: str, timeout: float = 40.0) -> str:
        """The first output line starting with prefix, waiting up to timeout seconds."""
        deadline = time.monotonic() + timeout
        for line in self.lines:
            if line.startswith(prefix):
                return line
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                break
            if line is None:
                break
            if line.startswith(prefix):
                return line
        raise AssertionError(f"{self.args}: no line {prefix!r}; output:\n" + "\n".join(self.lines))

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(self.stop_signal)
            try:
                self.popen.wait(5)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
