"""Workers: partitions stepped in other processes, assembled bit for bit.

A router and two worker processes (partitions 0-3 and 4-7) serve two coordinators in turn:
one in this process driven frame by frame with commands (every frame must equal a single
process run with the same commands, bit for bit), then `hairsim serve --workers 2`, whose
published frames must equal a single-process run's. Plus: the partial simulation alone,
the part message, discovery problems, a checkpoint restored into a fresh simulation that
re-steps to the same bits after every kind of command, and a stalled worker reported
missing (frames go on, its vertices held) that catches up by itself when thawed.
tests/server/test_faults.py kills workers and the router."""

from __future__ import annotations

import logging
import re
import signal
import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.bus import BusError, RingSubscriber, open_session
from server.coordinator import EditLog, SimulationDistributed, edits_json
from server.loop import Loop
from server.worker import SimulationPartial, Worker, parse_partitions
from server.worker_format import decode_part, encode_part, pack_blob, unpack_blob
from sim.control import Edit
from sim.frame import Frame, decode_frame, encode_frame
from sim.scene import load_scene
from sim.simulation import Simulation
from tests import processes
from tests.processes import NODDING
from tests.processes import free_port as _free_port
from tests.server.test_loop import Collect

# Commands before frame k (1-based): each kind of edit, including rebuilds.
COMMANDS: dict[int, dict[str, Any]] = {
    3: {"wind": {"velocity": [4.0, 0.0, 0.0], "turbulence": 0.6}},
    5: {"hair": {"damping": 2.0, "color": [0.9, 0.1, 0.1]}},
    7: {"gravity": [0.0, 1.0, -9.81]},
    9: {"base": {"position": [0.02, 0.0, 1.6], "orientation": [0.98, 0.2, 0.0, 0.0]}},
    11: {"pause": True},
    13: {"step": 1},
    14: {"resume": True},
    16: {"base": {"scripted": True}},
    18: {"reset": True},
    20: {"integrator": "pbd", "substeps": 3},
    23: {"hair": {"segments": 7}},
    25: {"hair": {"bend_stiffness": 2e-6}},
}
FRAMES = 28


class Proc(processes.Proc):
    stop_signal = signal.SIGTERM


def _drive(loop: Loop, frames: int = FRAMES) -> Collect:
    """Run `frames` frames with COMMANDS; every frame is kept (even a paused repeat)."""
    loop.paused_republish = 0.0
    sink = loop.sinks.add(Collect())
    for k in range(1, frames + 1):
        if k in COMMANDS:
            assert loop.submit_command(COMMANDS[k])["ok"]
        loop.run_frames(1)
    return sink  # type: ignore[return-value]


def _assert_same(reference: Collect, other: Collect) -> None:
    assert len(reference.frames) == len(other.frames) > 0
    for a, b in zip(reference.frames, other.frames, strict=True):
        assert (a.index, a.time, a.control_seq) == (b.index, b.time, b.control_seq)
        assert a.positions.dtype == b.positions.dtype
        assert a.positions.tobytes() == b.positions.tobytes(), f"frame {a.index} differs"
        assert a.base_pos.tobytes() == b.base_pos.tobytes()  # type: ignore[union-attr]
        assert a.base_quat.tobytes() == b.base_quat.tobytes()  # type: ignore[union-attr]
    assert reference.payloads == other.payloads  # the wire bytes too


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scenes") / "nodding.toml"
    path.write_text(NODDING)
    return path


@pytest.fixture(scope="module")
def reference(scene: Path) -> Collect:
    sim = Simulation(load_scene(scene))
    sim.warm_up()
    return _drive(Loop(sim, name="ref"))


@pytest.fixture(scope="module")
def cluster_procs(scene: Path) -> Iterator[tuple[str, list[Proc]]]:
    """A router and two workers (partitions 0-3, 4-7) for the service 'nodding'."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    procs = [Proc("router", "--listen", endpoint)]
    try:
        procs[0].wait_line("ready")
        for parts in ("0-3", "4-7"):
            procs.append(Proc("worker", str(scene), "--partitions", parts, "--connect", endpoint))
        for proc in procs[1:]:
            proc.wait_line("ready")
        yield endpoint, procs
    finally:
        for proc in procs[::-1]:
            proc.stop()


@pytest.fixture(scope="module")
def cluster(cluster_procs: tuple[str, list[Proc]]) -> str:
    return cluster_procs[0]


# --- in one process ------------------------------------------------------------------------


def test_partial_simulations_together_equal_the_whole(scene: Path, reference: Collect) -> None:
    spec = load_scene(scene)
    parts = [SimulationPartial(spec, 0, 3), SimulationPartial(spec, 3, 8)]
    for sim in parts:
        sim.warm_up()
    for k, expected in enumerate(reference.frames, start=1):
        for sim in parts:
            if k in COMMANDS:
                sim.submit(Edit.from_json(COMMANDS[k]))
            frame = sim.step_frame()
            a, b = sim.vertex_range
            assert frame.positions[a:b].tobytes() == expected.positions[a:b].tobytes(), k
    a0, b0 = parts[0].vertex_range
    assert a0 == 0 and b0 == parts[1].vertex_range[0] and b0 > 0


def test_part_message_round_trip(scene: Path) -> None:
    sim = SimulationPartial(load_scene(scene), 2, 5)
    frame = sim.step_frame()
    part = decode_part(encode_part(sim, frame, seq=7, measures=(0.1, 2.0, 0.003, 1e-9)))
    a, b = sim.vertex_range
    assert (part.seq, part.index, part.first, part.end, part.vertex_start) == (7, 1, 2, 5, a)
    assert part.positions.tobytes() == frame.positions[a:b].tobytes()
    assert part.model_vertex_count == sim.model.vertex_count and part.measures[1] == 2.0
    assert part.base_quat.tolist() == frame.base_quat.tolist()  # type: ignore[union-attr]
    data = encode_part(sim, frame, seq=1)
    for bad in (data[:20], b"XXXX" + data[4:], data[:-8]):
        with pytest.raises(ValueError, match="part"):
            decode_part(bad)


_STRUCT = {"u16": "H", "u32": "I", "u64": "Q", "f64": "d"}


def test_part_layout_is_the_one_in_wire_md(scene: Path) -> None:
    """Every fixed-size field of docs/WIRE.md's part table, read at its documented offset,
    holds what decode_part reads; the table ends where the positions start."""
    wire = (Path(__file__).resolve().parents[2] / "docs" / "WIRE.md").read_text()
    table = wire[wire.index("**Part**") : wire.index("**Blob**")]
    rows = re.findall(r"^\| (\d+) +\| (\d+) +\| ([\w ]+?) +\| ([\w ]+?) +\|", table, re.M)
    sim = SimulationPartial(load_scene(scene), 2, 5)
    frame = sim.step_frame()
    data = encode_part(sim, frame, seq=7, measures=(0.1, 2.0, 0.003, 1e-9), session="abc")
    part = decode_part(data)
    expected = {
        "header length H": len(data) - part.positions.nbytes,
        "seq": 7, "frame index": part.index, "time": part.time, "first partition": 2,
        "end partition": 5, "partition count P": part.partition_count,
        "itemsize": part.positions.itemsize, "vertex start": part.vertex_start,
        "vertex count n": len(part.positions), "model vertex count": part.model_vertex_count,
        "resets": part.resets, "steps": part.steps, "base position": part.base_pos.tolist(),
        "base orientation": part.base_quat.tolist(), "measures": list(part.measures),
    }  # fmt: skip
    end = 0
    for offset, size, kind, name in rows:
        offset, size = int(offset), int(size)
        assert offset == end, (name, offset, end)  # no gap, no overlap
        end = offset + size
        if kind == "bytes":
            assert data[offset : offset + size] == b"HSP3"
        elif kind == "ASCII":
            assert data[offset : offset + size].rstrip(b"\0") == b"abc"
        else:
            base, _, count = kind.partition(" x ")
            values = struct.unpack_from(f"<{int(count or 1)}{_STRUCT[base]}", data, offset)
            got = list(values) if count else values[0]
            assert got == expected[name], name
    assert end == len(data) - part.positions.nbytes


def test_coordinator_refuses_parts_that_do_not_fit(scene: Path) -> None:
    """A part with this session's id and range, but another layout, dtype or NaN, is
    refused with the reason (logged) and that range counts as not arrived."""
    spec = load_scene(scene)
    session = open_session()
    coordinator = SimulationDistributed(spec, session, name="rogue")
    try:
        coordinator.ranges = [(0, 3), (3, 8)]
        worker = SimulationPartial(spec, 0, 3)
        frame = worker.step_frame()
        sid = coordinator.session_id

        def take(data: bytes) -> dict[int, Any]:
            parts: dict[int, Any] = {}
            coordinator._take("part", data, 1, parts)
            return parts

        good = encode_part(worker, frame, seq=1, session=sid)
        assert list(take(good)) == [0]
        nan = Frame(**{**frame.__dict__, "positions": frame.positions.copy()})
        nan.positions[5, 1] = np.nan
        f32 = Frame(**{**frame.__dict__, "positions": frame.positions.astype(np.float32)})
        other = SimulationPartial(spec.with_hair(segments=5), 0, 3)
        for data, reason in (
            (encode_part(worker, nan, seq=1, session=sid), "non-finite positions"),
            (encode_part(worker, f32, seq=1, session=sid), "float32, the model's are float64"),
            (encode_part(other, other.step_frame(), seq=1, session=sid), "holds vertices"),
        ):
            before = coordinator.parts_refused
            assert take(data) == {}, reason
            assert coordinator.parts_refused == before + 1
            assert reason in coordinator.last_part_refusal, coordinator.last_part_refusal
    finally:
        coordinator.close()
        session.close()


@pytest.mark.parametrize("tick", [2, 6, 12, 15, 19, 22, 24, 26])
def test_checkpoint_and_set_up_edits_resume_exactly(
    scene: Path, reference: Collect, tick: int
) -> None:
    """What a rejoining worker does: a fresh partial simulation takes the set-up edits up
    to `tick` (EditLog) and the checkpoint of that tick (through the wire message), then
    re-steps the rest with their commands: the same bits as the reference at every later
    frame, whichever commands (rebuilds, integrator, pause, step, reset, base) came before."""
    spec = load_scene(scene)
    first = SimulationPartial(spec, 2, 6)
    log = EditLog()
    for k in range(1, tick + 1):
        if k in COMMANDS:
            edit = Edit.from_json(COMMANDS[k])
            first.submit(edit)
            log.add(edit)
        first.step_frame()
    scalars, arrays = first.checkpoint()
    # the scene's BDF2 keeps a history while the implicit integrator runs (before tick 20)
    assert len(arrays) == (4 if tick < 20 else 2)
    blob = pack_blob({"state": scalars, "config": edits_json(log.snapshot())}, arrays)
    header, arrays = unpack_blob(blob)
    resumed = SimulationPartial(spec, 2, 6)
    for edit in header["config"]:
        resumed.apply(Edit.from_json(edit))
    resumed.restore(header["state"], *arrays)
    assert resumed.vertex_range == first.vertex_range
    for k in range(tick + 1, FRAMES + 1):
        if k in COMMANDS:
            resumed.submit(Edit.from_json(COMMANDS[k]))
        frame = resumed.step_frame()
        a, b = resumed.vertex_range  # moves with the segments rebuild
        assert b > a
        expected = reference.frames[k - 1]
        assert (frame.index, frame.time) == (expected.index, expected.time), k
        assert frame.positions[a:b].tobytes() == expected.positions[a:b].tobytes(), k


def test_float32_checkpoint_carries_exact_positions_and_resumes_exactly(tmp_path: Path) -> None:
    """A float32 state's solver keeps its positions in float64 between steps; a checkpoint
    carries them (with BDF2's history), so a resumed run has the same bits, and one
    without them is refused."""
    path = tmp_path / "nodding32.toml"
    path.write_text(processes.NODDING.replace('dtype = "float64"', 'dtype = "float32"'))
    spec = load_scene(path)
    first = SimulationPartial(spec, 0, 8)
    for _ in range(5):
        first.step_frame()
    scalars, arrays = first.checkpoint()
    assert scalars["exact_positions"] is True and len(arrays) == 5
    assert arrays[0].dtype == np.float32 and arrays[2].dtype == np.float64
    assert np.array_equal(arrays[2].astype(np.float32), arrays[0])  # it rounds to them
    assert np.abs(arrays[2] - arrays[0]).max() > 0.0  # and holds more than they do
    resumed = SimulationPartial(spec, 0, 8)
    resumed.restore(scalars, *arrays)
    for _ in range(5):
        a, b = first.step_frame(), resumed.step_frame()
        assert a.positions.tobytes() == b.positions.tobytes()
    with pytest.raises(ValueError, match="with 2 carried arrays"):
        SimulationPartial(spec, 0, 8).restore(scalars, arrays[0], arrays[1], *arrays[3:])


def test_restore_refuses_another_layout(scene: Path) -> None:
    spec = load_scene(scene)
    sim = SimulationPartial(spec, 0, 4)
    sim.step_frame()
    scalars, (positions, velocities, *history) = sim.checkpoint()
    assert len(history) == 2 and scalars["history_dt"] == spec.simulation.dt
    with pytest.raises(ValueError, match="does not fit"):
        SimulationPartial(spec, 4, 8).restore(scalars, positions, velocities, *history)
    with pytest.raises(ValueError, match="with 0 carried arrays"):  # BDF2's went missing
        SimulationPartial(spec, 0, 4).restore(scalars, positions, velocities)
    with pytest.raises(ValueError, match="checkpoint message"):
        unpack_blob(pack_blob({"a": 1}, [positions])[:-8])


@pytest.mark.parametrize(
    ("text", "expected"), [("0-3", (0, 4)), ("5", (5, 6)), ("4-7", (4, 8)), ("2-2", (2, 3))]
)
def test_parse_partitions(text: str, expected: tuple[int, int]) -> None:
    assert parse_partitions(text, 8) == expected


@pytest.mark.parametrize("text", ["3-1", "0-8", "-1", "a-b", "", "9"])
def test_parse_partitions_refuses(text: str) -> None:
    with pytest.raises(ValueError, match="--partitions"):
        parse_partitions(text, 8)


# --- over the bus ----------------------------------------------------------------------------


def test_router_and_two_workers_equal_one_process(
    scene: Path, reference: Collect, cluster: str
) -> None:
    session = open_session(connect=[cluster])
    sim = SimulationDistributed(load_scene(scene), session, name="nodding", timeout=5.0)
    try:
        found = sim.discover(timeout=30)
        assert [w["partitions"] for w in found] == [[0, 4], [4, 8]]
        assembled = _drive(Loop(sim, name="ref"))
    finally:
        sim.close()
        session.close()
    _assert_same(reference, assembled)
    assert assembled.frames[-1].vertex_count == 40 * 8  # the segments rebuild reached all
    assert sim.retried_ticks == 0
    # the workers' solver residual reaches the coordinator's measures (BDF2's projection:
    # converged to rounding)
    assert 0.0 <= sim.measure()["solver_residual"] < 1e-9


def test_serve_with_workers_publishes_single_process_frames(scene: Path, cluster: str) -> None:
    """A second coordinator (`hairsim serve --workers 2`): the workers start again from the
    scene's initial state at its tick 1, and what it publishes equals one process."""
    server = Proc("serve", str(scene), "--headless", "--workers", "2", "--connect", cluster)
    try:
        server.wait_line("ready")
        session = open_session(connect=[cluster])
        sub = RingSubscriber(session, "hairsim/nodding/frame", capacity=2)
        got: dict[int, bytes] = {}
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            sample = sub.recv(0.1)
            if sample is not None:
                data = sample.payload.to_bytes()
                got[decode_frame(data).index] = data
        sub.close()
        session.close()
    finally:
        server.stop()
    assert len(got) >= 30
    sim = Simulation(load_scene(scene))
    checked = 0
    for k in range(1, max(got) + 1):
        frame = Frame(**{**sim.step_frame().__dict__, "control_seq": 0})
        if k in got:
            assert encode_frame(frame) == got[k], f"frame {k} differs"
            checked += 1
    assert checked == len(got)


def test_discovery_names_what_is_missing_or_mismatched(scene: Path, cluster: str) -> None:
    session = open_session(connect=[cluster])
    spec = load_scene(scene)
    try:
        lonely = SimulationDistributed(spec, session, name="nobody")
        with pytest.raises(BusError, match=r"found partitions none of 0-7; missing \[0, 1"):
            lonely.discover(timeout=0.5)
        lonely.close()
        odd = Worker(spec.with_simulation(substeps=5), session, first=0, end=8, name="odd")
        coordinator = SimulationDistributed(spec, session, name="odd")
        with pytest.raises(BusError, match="runs another scene or options"):
            coordinator.discover(timeout=0.8)
        coordinator.close()
        odd.close()
    finally:
        session.close()


def test_stalled_worker_is_reported_missing_then_catches_up(
    scene: Path, reference: Collect, cluster_procs: tuple[str, list[Proc]]
) -> None:
    """A third coordinator on the same workers; worker 0-3 frozen (SIGSTOP) at tick 4:
    after 2 x 0.4 s it is reported missing and frames go on with its vertices held; thawed,
    it steps the ticks it queued, is back without a resume, and every frame from then on
    equals the single-process run bit for bit."""
    endpoint, procs = cluster_procs
    frozen = procs[1]
    session = open_session(connect=[endpoint])
    try:
        sim = SimulationDistributed(
            load_scene(scene), session, name="nodding", timeout=0.4, retries=1
        )
        sim.discover(timeout=30)
        loop = Loop(sim, name="ref", paused_republish=0.0)
        sink = loop.sinks.add(Collect())

        def frame(k: int) -> None:
            if k in COMMANDS:
                assert loop.submit_command(COMMANDS[k])["ok"]
            loop.run_frames(1)

        for k in range(1, 4):
            frame(k)
        frozen.popen.send_signal(signal.SIGSTOP)
        t0 = time.monotonic()
        frame(4)
        waited = time.monotonic() - t0
        assert loop.stats()["workers"]["missing_partitions"] == [0, 1, 2, 3]
        assert 0.7 < waited < 5.0, waited  # two tries of 0.4 s, then no more waiting
        t0 = time.monotonic()
        for k in range(5, 8):
            frame(k)
        assert time.monotonic() - t0 < 2.0  # the missing range is not waited for
        frozen.popen.send_signal(signal.SIGCONT)
        time.sleep(0.5)  # it steps the ticks 4-7 it has queued
        k = 8
        while sim.missing and k < 16:
            frame(k)
            k += 1
        assert sim.missing == [], "the thawed worker did not come back"
        back = k
        for k in range(back, FRAMES + 1):
            frame(k)
        sim.close()
    finally:
        frozen.popen.send_signal(signal.SIGCONT)
        session.close()
    frames = sink.frames  # type: ignore[attr-defined]
    assert [f.index for f in frames] == [f.index for f in reference.frames]
    a, b = SimulationPartial(load_scene(scene), 0, 4).vertex_range  # partitions 0-3
    for got, expected in zip(frames[3:7], reference.frames[3:7], strict=True):  # ticks 4-7
        assert got.positions[a:b].tobytes() == frames[2].positions[a:b].tobytes()  # held
        assert got.positions[b:].tobytes() == expected.positions[b:].tobytes(), got.index
        assert got.positions[a:b].tobytes() != expected.positions[a:b].tobytes()
    for got, expected in zip(frames[back:], reference.frames[back:], strict=True):
        assert got.positions.tobytes() == expected.positions.tobytes(), got.index
        assert got.control_seq == expected.control_seq
    assert sim.resumes_sent == 0 and sim.retried_ticks >= 1


@pytest.mark.parametrize("order", [1, 2])
def test_checkpoints_advance_and_a_fresh_worker_resumes_from_the_latest(
    tmp_path: Path, order: int, caplog: pytest.LogCaptureFixture
) -> None:
    """Two workers in this process on one session, a float32 scene (its checkpoints carry
    the positions' float64 copy, and with BDF2 its history: 3 or 5 arrays), a checkpoint
    every 4 ticks and a wind edit every tick: the coordinator keeps every checkpoint (its
    tick in the stats advances), keeps a bounded number of set-ups and tick edits, and a
    fresh worker for a closed one's range is resumed from the latest checkpoint before the
    loss, re-stepping only the ticks since, to the single-process run's bits."""
    path = tmp_path / "nodding32.toml"
    text = NODDING.replace('dtype = "float64"', 'dtype = "float32"')
    path.write_text(text.replace("order = 2", f"order = {order}"))
    spec = load_scene(path)
    every, name = 4, f"ckpt{order}"
    session = open_session()
    stops: list[Any] = []

    def start(first: int, end: int) -> Worker:
        worker = Worker(spec, session, first=first, end=end, name=name)
        stop = threading.Event()
        thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
        thread.start()
        stops.append((stop, thread, worker))
        return worker

    def stop(index: int) -> None:
        event, thread, worker = stops[index]
        event.set()
        thread.join(5)
        worker.close()

    reference = Simulation(spec)
    coordinator = SimulationDistributed(
        spec, session, name=name, timeout=0.4, retries=1, checkpoint_every=every
    )
    frames: list[Frame] = []
    expected: list[Frame] = []

    def frame(k: int) -> None:
        edit = Edit.from_json({"wind": {"velocity": [0.1 * (k % 7), -1.0, 0.0]}})
        coordinator.submit(edit)
        reference.submit(edit)
        frames.append(coordinator.step_frame())
        expected.append(reference.step_frame())

    caplog.set_level(logging.WARNING, logger="hairsim.worker")
    try:
        start(0, 4), start(4, 8)
        coordinator.discover(timeout=30)
        seen = []
        for k in range(1, 26):
            frame(k)
            seen.append(coordinator.status()["checkpoint_ticks"])
        status = coordinator.status()
        # the latest checkpoint of each range is at most one interval old, and advanced
        assert set(status["checkpoint_ticks"]) == {"0", "4"}
        assert all(25 - every <= t <= 24 for t in status["checkpoint_ticks"].values()), status
        assert seen[-1] != seen[every * 2]
        assert status["kept_setups"] <= 2 and status["kept_tick_edits"] <= 2 * every, status
        arrays = 2 + 1 + 2 * (order == 2)
        # positions and velocities in float32, the carried arrays in float64
        vertex_count = reference.model.vertex_count
        assert status["checkpoint_bytes"] == vertex_count * 3 * (2 * 4 + (arrays - 2) * 8)
        latest = status["checkpoint_ticks"]["4"]
        stop(1)  # the worker of 4-7 goes
        k = 26
        while not coordinator.missing and k < 40:
            frame(k)
            k += 1
        assert coordinator.missing == [4, 5, 6, 7]
        frame(k)
        start(4, 8)  # a fresh worker for 4-7
        deadline = time.monotonic() + 30
        while coordinator.missing and time.monotonic() < deadline:
            k += 1
            frame(k)
        assert coordinator.missing == [], "the fresh worker was not resumed"
        back = len(frames)
        for _ in range(10):
            k += 1
            frame(k)
    finally:
        coordinator.close()
        for index in range(len(stops)):
            if not stops[index][0].is_set():
                stop(index)
        session.close()
    resumed = [r.getMessage() for r in caplog.records if "resuming worker" in r.getMessage()]
    assert len(resumed) == 1 and f"from the checkpoint of tick {latest} " in resumed[0], resumed
    for got, want in zip(frames[back:], expected[back:], strict=True):
        assert got.index == want.index
        assert got.positions.tobytes() == want.positions.tobytes(), got.index


def test_coordinator_info_carries_the_followers() -> None:
    """With [hair] followers the coordinator's `info` carries their binding (the workers'
    frames are the guides alone), so a view draws them with --workers too."""
    from dataclasses import replace

    from server.loop import info_json
    from sim.followers import followers_from_info

    spec = load_scene("head")
    spec = replace(spec.with_hair(followers=2), base=replace(spec.base, strand_count=40))
    session = open_session(listen=[f"tcp/127.0.0.1:{_free_port()}"])
    try:
        coordinator = SimulationDistributed(spec, session, name="fol")
        info = info_json(coordinator, name="fol")
        coordinator.close()
    finally:
        session.close()
    assert info["guides"] == 40 and info["drawn_strands"] == 120
    followers, why = followers_from_info(info)
    assert why is None and followers is not None
    assert followers.binding.follower_count == 80
