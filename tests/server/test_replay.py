"""MCAP replay: --verify, pace, play/pause/seek/loop, damaged files, bad input, the bus."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from server.bus import open_session, process_udp_sockets
from server.cli import main
from server.mcap_format import METADATA_INFO, TOPIC_CONTROL, TOPIC_FRAME, build_info
from server.record import SinkMcap
from server.recording import read_recording
from server.replay import BusReplay, Replayer
from server.verify import verify_recording
from sim.control import Edit
from sim.frame import Frame, decode_frame
from sim.scene import load_scene
from sim.simulation import Simulation

HAIRSIM = [sys.executable, "-c", "import sys; from server.cli import main; sys.exit(main())"]
SCENE = "human_hair"
CONTROLS = {15: {"wind": {"velocity": [5.0, 0.0, 2.0]}}, 40: {"gravity": [0.0, 0.0, -3.0]}}


def make_recording(path: Path, frames: int = 90, dtype: str = "float32") -> list[Frame]:
    sim = Simulation(load_scene(SCENE))
    sim.warm_up()
    made = [sim.frame()]
    with SinkMcap(
        path,
        info=build_info(sim, dtype=dtype),  # type: ignore[arg-type]
        scene_text=sim.spec.text,
        frame_dt=sim.frame_dt,
        dtype=dtype,  # type: ignore[arg-type]
        when_full="block",
    ) as sink:
        sink.offer(made[0])
        for i in range(frames):
            if i in CONTROLS:
                sim.submit(Edit.from_json(CONTROLS[i]))
            frame = sim.step_frame()
            sink.offer(frame)
            made.append(frame)
    assert sink.error is None
    return made


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Frame]]:
    path = tmp_path_factory.mktemp("rec") / "a.mcap"
    return path, make_recording(path)


def rewrite(
    src: Path,
    dst: Path,
    *,
    keep: Callable[[str, int], bool] = lambda topic, i: True,
    attachments: bool = True,
    metadata: bool = True,
    frame_encoding: str | None = None,
    frame_data: Callable[[bytes], bytes] | None = None,
    topic_map: dict[str, str] | None = None,
    chunk_size: int = 1024 * 1024,
    info_change: Callable[[dict[str, str]], None] | None = None,
) -> Path:
    """Copy a finished recording with changes (through the mcap library, not server.record);
    ``info_change`` edits the info metadata's dict of str in place."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        atts = list(reader.iter_attachments())
        metas = list(reader.iter_metadata())
        messages = list(reader.iter_messages(log_time_order=False))
    with open(dst, "wb") as out:
        w = Writer(out, chunk_size=chunk_size)
        w.start()
        if attachments:
            for a in atts:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        if metadata:
            for m in metas:
                data = dict(m.metadata)
                if m.name == METADATA_INFO and info_change is not None:
                    info_change(data)
                w.add_metadata(m.name, data)
        schema_ids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        channel_ids = {}
        for cid, c in summary.channels.items():
            encoding = c.message_encoding
            if c.topic == TOPIC_FRAME and frame_encoding is not None:
                encoding = frame_encoding
            topic = (topic_map or {}).get(c.topic, c.topic)
            channel_ids[cid] = w.register_channel(topic, encoding, schema_ids[c.schema_id])
        counts: dict[str, int] = {}
        for _, channel, m in messages:
            n = counts.get(channel.topic, 0)
            counts[channel.topic] = n + 1
            if not keep(channel.topic, n):
                continue
            data = m.data
            if channel.topic == TOPIC_FRAME and frame_data is not None:
                data = frame_data(data)
            w.add_message(channel_ids[channel.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()
    return dst


# -- verify ---------------------------------------------------------------------------


def test_verify_is_zero_for_a_deterministic_run(recorded: tuple[Path, list[Frame]]) -> None:
    path, made = recorded
    report = verify_recording(read_recording(path))
    assert report["ok"] and report["max_diff_m"] == 0.0
    assert report["frames_compared"] == len(made) and report["controls_applied"] == 2
    assert [p["index"] for p in report["per_frame"]] == [f.index for f in made]
    assert all(p["max_diff_m"] == 0.0 for p in report["per_frame"])


def test_verify_is_nonzero_when_a_control_is_dropped(
    recorded: tuple[Path, list[Frame]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = recorded
    dropped = rewrite(path, tmp_path / "dropped.mcap", keep=lambda t, i: t != TOPIC_CONTROL or i)
    assert len(read_recording(dropped).controls) == 1
    report = verify_recording(read_recording(dropped))
    assert not report["ok"] and report["max_diff_m"] > 1e-4
    first = report["first_diff_frame"]
    assert first == 16  # the wind was applied before frame 16
    assert all(p["max_diff_m"] == 0.0 for p in report["per_frame"] if p["index"] < first)
    # the CLI: one JSON object on stdout, exit 1, the reason on stderr
    assert main(["replay", str(dropped), "--verify"]) == 1
    out, err = capsys.readouterr()
    assert json.loads(out)["max_diff_m"] == report["max_diff_m"]
    assert "differ" in err
    assert main(["replay", str(path), "--verify"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True


def test_a_whole_recording_is_not_truncated(recorded: tuple[Path, list[Frame]]) -> None:
    path, made = recorded
    report = verify_recording(read_recording(path))
    assert report["truncated"] is False and report["frames_match"] is True
    assert report["lost"] == {
        "footer": True,
        "bytes_lost": 0,
        "chunks_lost": 0,
        "frames_lost": 0,
        "frames_lost_exact": True,
        "lost_time_s": [],
        "last_good_frame": made[-1].index,
        "last_good_time_s": made[-1].time,
    }


def _damaged(path: Path, tmp_path: Path, how: str) -> tuple[Path, dict[str, Any]]:
    """A real recording cut or damaged as a killed recorder or a bad disk leaves it, and
    the loss that `--verify` must report for it (from the whole file's own index)."""
    full = read_recording(path)
    assert len(full.chunks) == 2  # 60 frames (0-59) a chunk: frames 60-90 are in chunk 1
    data = bytearray(path.read_bytes())
    chunk = full.chunks[1]
    in_chunk = [e for e in full.frames if e.chunk == 1]
    assert [e.index for e in in_chunk] == list(range(60, 91))
    span = [[chunk.start_time * 1e-9, chunk.end_time * 1e-9]]
    if how == "cut":  # the file ends in the middle of chunk 1 (a killed recorder)
        cut = chunk.offset + chunk.length // 2
        data = data[:cut]
        lost = {"footer": False, "bytes_lost": cut - chunk.offset, "chunks_lost": 1,
                "frames_lost": 31, "frames_lost_exact": False, "lost_time_s": span}  # fmt: skip
    elif how == "cut_in_header":  # the file ends 5 bytes into chunk 1's header
        data = data[: chunk.offset + 5]
        lost = {"footer": False, "bytes_lost": 5, "chunks_lost": 1, "frames_lost": None,
                "frames_lost_exact": False, "lost_time_s": []}  # fmt: skip
    elif how == "no_footer":  # every chunk whole, the summary and footer never written
        index_end = chunk.offset + chunk.length
        while data[index_end] == 0x07:  # chunk 1's message index records (opcode 0x07)
            index_end += 9 + int.from_bytes(data[index_end + 1 : index_end + 9], "little")
        data = data[:index_end]
        lost = {"footer": False, "bytes_lost": 0, "chunks_lost": 0, "frames_lost": 0,
                "frames_lost_exact": True, "lost_time_s": []}  # fmt: skip
    elif how == "zeroed":  # 64 bytes zeroed inside chunk 1 of a finished file
        middle = chunk.offset + chunk.length // 2
        data[middle : middle + 64] = bytes(64)
        lost = {"footer": True, "bytes_lost": chunk.length, "chunks_lost": 1,
                "frames_lost": 31, "frames_lost_exact": True, "lost_time_s": span}  # fmt: skip
    elif how == "bad_length":  # chunk 1's record length overwritten: reading stops there
        data[chunk.offset + 1 : chunk.offset + 9] = (2**62).to_bytes(8, "little")
        lost = {"footer": False, "bytes_lost": len(data) - chunk.offset, "chunks_lost": 1,
                "frames_lost": 31, "frames_lost_exact": True, "lost_time_s": span}  # fmt: skip
    else:
        raise ValueError(how)
    last = full.frames[59]
    lost.update(last_good_frame=last.index, last_good_time_s=last.time)
    if how == "no_footer":
        lost.update(last_good_frame=90, last_good_time_s=full.frames[90].time)
    out = tmp_path / f"{how}.mcap"
    out.write_bytes(bytes(data))
    return out, lost


@pytest.mark.parametrize("how", ["cut", "cut_in_header", "no_footer", "zeroed", "bad_length"])
def test_verify_fails_a_truncated_or_damaged_file_unless_allowed(
    recorded: tuple[Path, list[Frame]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    how: str,
) -> None:
    path, _ = recorded
    bad, lost = _damaged(path, tmp_path, how)
    kept = 91 if how == "no_footer" else 60
    # --verify: the frames that are left match, but the file lost some: exit 1
    assert main(["replay", str(bad), "--verify"]) == 1
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert report["truncated"] is True and report["ok"] is False
    assert report["frames_match"] is True and report["frames_compared"] == kept
    assert report["lost"] == lost
    assert "verify: the recording is truncated or damaged" in err and "exit 1" in err
    assert "differ" not in err
    # --allow-truncated: the same report, passing
    assert main(["replay", str(bad), "--verify", "--allow-truncated"]) == 0
    out, err = capsys.readouterr()
    allowed = json.loads(out)
    assert allowed["ok"] is True and allowed["truncated"] is True and allowed["lost"] == lost
    assert "truncated or damaged" in err and "exit 1" not in err
    # --summary says so too, and exits 0 (it checks nothing)
    assert main(["replay", str(bad), "--summary"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["truncated"] is True and summary["lost"] == lost
    assert summary["frames"] == kept


def test_allow_truncated_goes_with_verify(
    recorded: tuple[Path, list[Frame]], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(recorded[0]), "--allow-truncated"]) == 2
    assert "--allow-truncated goes with --verify" in capsys.readouterr().err


def test_a_lost_frame_is_still_reported_with_allow_truncated(
    recorded: tuple[Path, list[Frame]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A damaged file whose remaining frames differ fails with --allow-truncated too."""
    path, _ = recorded
    dropped = rewrite(path, tmp_path / "dropped.mcap", keep=lambda t, i: t != TOPIC_CONTROL or i,
                      chunk_size=200_000)  # fmt: skip
    chunks = read_recording(dropped).chunks
    assert len(chunks) >= 3
    bad = tmp_path / "dropped_cut.mcap"
    bad.write_bytes(dropped.read_bytes()[: chunks[-1].offset + 1000])
    assert main(["replay", str(bad), "--verify", "--allow-truncated"]) == 1
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert report["truncated"] is True and report["lost"]["chunks_lost"] == 1
    assert report["frames_match"] is False and report["first_diff_frame"] == 16
    assert "differ" in err and "truncated or damaged" in err


@pytest.mark.parametrize("dtype", ["float16", "uint16"])
def test_verify_is_zero_for_quantised_recordings(tmp_path: Path, dtype: str) -> None:
    path = tmp_path / f"{dtype}.mcap"
    make_recording(path, 30, dtype=dtype)
    assert verify_recording(read_recording(path))["max_diff_m"] == 0.0


# -- playback -------------------------------------------------------------------------


def _collect(replayer: Replayer) -> list[tuple[float, Frame]]:
    got: list[tuple[float, Frame]] = []
    replayer.on_frame = lambda f: got.append((time.perf_counter(), f))
    return got


def test_replay_keeps_the_recorded_pace(recorded: tuple[Path, list[Frame]]) -> None:
    path, made = recorded
    rec = read_recording(path)
    with Replayer(rec) as replayer:
        got = _collect(replayer)
        payloads: list[bytes] = []
        replayer.publish = payloads.append
        replayer.start()
        assert replayer.wait(10)
    assert [f.index for _, f in got] == [f.index for f in made]
    assert len(payloads) == len(made) and decode_frame(payloads[5]).index == 5
    w0, t0 = got[0][0], got[0][1].time
    drift = [abs((w - w0) - (f.time - t0)) for w, f in got]  # [s]
    # on pace: typically within a few ms, never accumulating; a loaded machine may stall
    # a frame now and then, but the next ones are on time again
    assert float(np.median(drift)) < 0.01 and drift[-1] < 0.05, drift
    assert max(drift) < 0.25 and replayer.pace.lag_mean_s < 0.02
    np.testing.assert_array_equal(got[-1][1].positions, made[-1].positions)

    with Replayer(rec, speed=4.0) as fast:
        got = _collect(fast)
        fast.start()
        assert fast.wait(10)
    span = got[-1][0] - got[0][0]
    assert span == pytest.approx(rec.duration / 4, abs=0.08)


def test_pause_seek_speed_and_loop(recorded: tuple[Path, list[Frame]]) -> None:
    path, made = recorded
    rec = read_recording(path)
    replayer = Replayer(rec)
    got = _collect(replayer)
    try:
        replayer.start(paused=True)
        time.sleep(0.1)
        assert got == []  # paused: nothing plays
        replayer.seek(0.5)  # shows the frame at 0.5 s at once, still paused
        deadline = time.monotonic() + 2
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [f.index for _, f in got] == [30] and replayer.paused
        assert replayer.position == pytest.approx(0.5, abs=1e-9)
        replayer.play()
        time.sleep(0.2)
        replayer.pause()
        time.sleep(0.05)
        n = len(got)
        assert 5 <= n <= 25, n  # ~12 frames in 0.2 s at 60 fps
        time.sleep(0.2)
        assert len(got) == n  # held
        assert [f.index for _, f in got] == list(range(30, 30 + n))
        replayer.speed = 10.0
        replayer.loop = True
        replayer.play()
        time.sleep(0.6)  # 6 s of recording at 10x: wraps around at 1.5 s
        assert not replayer.finished.is_set()
        indices = [f.index for _, f in got]
        wrap = indices.index(0)
        assert indices[wrap - 1] == made[-1].index
        with pytest.raises(ValueError, match="speed"):
            replayer.speed = 0.0
        assert replayer.frame_at(1.0).index == 60
    finally:
        replayer.stop()
    assert replayer.duration == pytest.approx(made[-1].time, abs=1e-9)


# -- damaged files and bad input ------------------------------------------------------


def test_truncated_file_plays_what_can_be_read(
    recorded: tuple[Path, list[Frame]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, made = recorded
    full = read_recording(path)
    cut = full.chunks[1].offset + full.chunks[1].length // 2  # in the middle of chunk 1
    short = tmp_path / "short.mcap"
    short.write_bytes(path.read_bytes()[:cut])
    rec = read_recording(short)
    assert not rec.complete and len(rec.chunks) == 1
    assert any("truncated" in p and f"byte {full.chunks[1].offset}" in p for p in rec.problems)
    n = len(rec.frames)
    assert n > 30 and [e.index for e in rec.frames] == list(range(n))
    np.testing.assert_array_equal(rec.frame(n - 1).positions, made[n - 1].positions)
    assert main(["replay", str(short), "--summary"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["frames"] == n and "warning: the file ends inside a record" in err
    with Replayer(rec, speed=20) as replayer:
        got = _collect(replayer)
        replayer.start()
        assert replayer.wait(5)
    # at 20x (a frame every 0.8 ms) frames that fall far behind are skipped to keep the pace
    assert len(got) + replayer.pace.frames_skipped == n and got[-1][1].index == n - 1


def test_corrupt_chunk_is_skipped_and_the_rest_plays(
    recorded: tuple[Path, list[Frame]], tmp_path: Path
) -> None:
    path, _ = recorded
    full = read_recording(path)
    data = bytearray(path.read_bytes())
    middle = full.chunks[1].offset + full.chunks[1].length // 2
    data[middle : middle + 64] = bytes(64)  # zero a run inside chunk 1's compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rec = read_recording(bad)
    assert rec.bad_chunks == [1]
    assert any("chunk 1" in p and "corrupt" in p for p in rec.problems)
    lost = {e.index for e in full.frames if e.chunk == 1}
    assert {e.index for e in rec.frames} == {e.index for e in full.frames} - lost
    assert rec.complete  # the framing after the chunk is intact

    data = bytearray(path.read_bytes())
    at = full.chunks[1].offset
    data[at + 1 : at + 9] = (2**62).to_bytes(8, "little")  # an absurd record length
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    rec = read_recording(broken)
    assert any(f"corrupt data at byte {at}" in p for p in rec.problems)
    assert len(rec.chunks) == 1 and not rec.complete
    assert [e.index for e in rec.frames] == [e.index for e in full.frames if e.chunk == 0]


def _mcap_without_hairsim(path: Path) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("other.Thing", "jsonschema", b"{}")
        cid = w.register_channel("/other/topic", "json", sid)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()
    return path


BAD_INPUTS: dict[str, tuple[Callable[[Path, Path], Path], str]] = {
    "not_mcap": (
        lambda src, d: (d.write_text("hello, not a recording\n"), d)[1],
        "not an MCAP file",
    ),
    "empty": (lambda src, d: (d.write_bytes(b""), d)[1], "empty file"),
    "missing": (lambda src, d: d, "cannot open"),
    "no_hairsim_channels": (lambda src, d: _mcap_without_hairsim(d), "no hairsim channels"),
    "newer_wire_format": (
        lambda src, d: rewrite(src, d, frame_encoding="hairsim-frame-v2"),
        "newer than this reader",
    ),
    "other_frame_magic": (
        lambda src, d: rewrite(src, d, frame_data=lambda b: b"HSF2" + b[4:]),
        "no frame could be decoded",
    ),
    "missing_attachment": (lambda src, d: rewrite(src, d, attachments=False), "scene.toml"),
    "missing_metadata": (lambda src, d: rewrite(src, d, metadata=False), "'hairsim' metadata"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_gets_a_message_and_a_nonzero_exit(
    case: str,
    recorded: tuple[Path, list[Frame]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    make, message = BAD_INPUTS[case]
    bad = make(recorded[0], tmp_path / f"{case}.mcap")
    for extra in ([], ["--verify"], ["--summary"]):
        assert main(["replay", str(bad), *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and err.startswith("hairsim replay: error:"), err
        assert len(err.strip().splitlines()) == 1


def test_a_newer_header_version_plays_with_a_note(
    recorded: tuple[Path, list[Frame]], tmp_path: Path
) -> None:
    path, made = recorded

    def bump(data: bytes) -> bytes:  # version 9: same layout, more header would be skipped
        return data[:8] + (9).to_bytes(2, "little") + data[10:]

    newer = rewrite(path, tmp_path / "v9.mcap", frame_data=bump)
    rec = read_recording(newer)
    assert any("newer than this reader's" in p for p in rec.problems)
    np.testing.assert_array_equal(rec.frame(10).positions, made[10].positions)


# -- the bus --------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _subscriber(port: int) -> tuple[Any, list[bytes], Any]:
    session = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    got: list[bytes] = []
    sub = session.declare_subscriber("hairsim/*/frame", lambda s: got.append(s.payload.to_bytes()))
    return session, got, sub


def _get(session: Any, key: str, payload: bytes | None = None) -> dict[str, Any]:
    for _ in range(50):
        replies = list(session.get(key, payload=payload, timeout=2.0))
        for r in replies:
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        time.sleep(0.05)
    raise AssertionError(f"no reply on {key}")


def test_bus_replay_publishes_frames_info_and_takes_controls(
    recorded: tuple[Path, list[Frame]],
) -> None:
    path, made = recorded
    port = free_port()
    viewer, got, sub = _subscriber(port)
    replay_session = open_session(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    assert process_udp_sockets() == []  # no multicast scouting, no datagrams
    rec = read_recording(path)
    bus = BusReplay(replay_session, "t1", rec)
    published: list[int] = []

    def publish(payload: bytes) -> None:
        published.append(decode_frame(payload).index)
        bus.publish(payload)

    replayer = Replayer(rec, speed=2.0, publish=publish)
    bus.replayer = replayer
    try:
        info = _get(viewer, "hairsim/t1/info")
        assert info["replay"] is True and info["name"] == "t1"
        assert info["strand_offsets"] == rec.info["strand_offsets"]
        assert info["wire_version"] == rec.info["wire_version"]
        replayer.start()
        assert replayer.wait(10)
        time.sleep(0.2)
        indices = [decode_frame(b).index for b in got]
        # what was published arrives, in order (the replayer may skip a frame when the
        # machine stalls it for more than 0.1 s: it keeps the pace)
        assert len(published) + replayer.pace.frames_skipped == len(made)
        assert len(indices) >= 0.9 * len(published) and indices == sorted(indices)
        assert _get(viewer, "hairsim/t1/control", b'{"seek": 0.25}') == {"ok": True}
        reply = _get(viewer, "hairsim/t1/control", b'{"wind": {"velocity": [1, 0, 0]}}')
        assert reply["ok"] is False and "live service" in reply["error"]
        replies: list[bytes] = []
        listener = viewer.declare_subscriber(
            "hairsim/t1/control/reply", lambda s: replies.append(s.payload.to_bytes())
        )
        viewer.put("hairsim/t1/control", b'{"speed": 3}')  # a put gets its reply there
        deadline = time.monotonic() + 5
        while not replies and time.monotonic() < deadline:
            time.sleep(0.02)
        listener.undeclare()
        assert replies and json.loads(replies[0]) == {"ok": True} and replayer.speed == 3.0
    finally:
        replayer.stop()
        bus.close()
        sub.undeclare()
        replay_session.close()
        viewer.close()


def test_cli_replay_to_the_bus(recorded: tuple[Path, list[Frame]]) -> None:
    path, made = recorded
    port = free_port()
    viewer, got, sub = _subscriber(port)
    try:
        res = subprocess.run(
            [*HAIRSIM, "replay", str(path), "--connect", f"tcp/127.0.0.1:{port}", "--name",
             "cli", "--speed", "3", "--seek", "0.5"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        pace = json.loads(res.stderr.strip().splitlines()[-1])["pace"]
        assert pace["frames_skipped"] == 0
        indices = [decode_frame(b).index for b in got]
        # from 0.5 s (frame 30) to the end (the first few may pass before the link is up)
        assert indices and indices[-1] == made[-1].index and 30 <= indices[0] <= 45
        assert len(indices) >= 0.7 * (made[-1].index - 30)
    finally:
        sub.undeclare()
        viewer.close()


def _playing_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "hairsim-replay" and t.is_alive()]


def test_replayers_leave_no_threads_behind() -> None:
    time.sleep(0.1)
    assert _playing_threads() == []
