"""Followers rebuilt away from the simulation (#23 item 2): from `info` and the frames of
guides, over the wire format, from an MCAP recording through `Replayer` and on the bus
from a `BusReplay`, the same bits as the simulation's; a recording whose follower data
is missing or damaged plays the guides alone and says so."""

from __future__ import annotations

import json
import threading
from dataclasses import replace
from pathlib import Path

import pytest

from server.bus import open_session
from server.cli import main
from server.loop import info_json
from server.mcap_format import build_info
from server.record import SinkMcap
from server.recording import read_recording
from server.replay import BusReplay, Replayer
from sim.control import Edit
from sim.followers import followers_from_info
from sim.frame import decode_frame, encode_frame
from sim.scene import load_scene
from sim.simulation import Simulation
from tests.processes import free_port
from tests.server.test_replay import rewrite

FRAMES = 40


def _sim(name: str = "head", strands: int | None = 150) -> Simulation:
    spec = load_scene(name).with_hair(followers=3, follower_clump=0.3, follower_noise=0.002)
    if strands is not None:
        spec = replace(spec, base=replace(spec.base, strand_count=strands))
    return Simulation(spec)


def _record(sim: Simulation, path: Path) -> dict[int, bytes]:
    """FRAMES frames of `sim` (a gust at frame 10) into `path`; the simulation's own
    followers of each frame, by index, as bytes."""
    followers: dict[int, bytes] = {}
    with SinkMcap(path, info=build_info(sim), scene_text=sim.spec.text,
                  frame_dt=sim.frame_dt, dtype="float32", when_full="block") as sink:  # fmt: skip
        for i in range(FRAMES):
            if i == 10:
                sim.submit(Edit.from_json({"wind": {"velocity": [0.0, 4.0, 1.0]}}))
            frame = sim.step_frame()
            sink.offer(frame)
            assert sim.follower_pos is not None
            followers[frame.index] = sim.follower_pos.tobytes()
    assert sink.error is None
    return followers


@pytest.mark.parametrize("scene", ["head", "penguin"])
def test_rebuilt_from_info_and_wire_frames_bit_for_bit(scene: str) -> None:
    sim = _sim(scene, 150 if scene == "head" else None)
    info = json.loads(json.dumps(info_json(sim, name="t")))  # as a subscriber gets it
    assert info["guides"] == sim.model.strand_count
    assert info["drawn_strands"] == 4 * sim.model.strand_count
    followers, why = followers_from_info(info)
    assert why is None and followers is not None
    pushed = 0
    for i in range(FRAMES):
        if i == 5:
            sim.submit(Edit.from_json({"wind": {"velocity": [3.0, -3.0, 0.0]}}))
        frame = decode_frame(encode_frame(sim.step_frame(), dtype="float32"))
        got = followers.compute(frame.positions, frame.base_pos, frame.base_quat)
        assert sim.follower_pos is not None
        assert got.tobytes() == sim.follower_pos.tobytes(), f"frame {frame.index}"
        pushed += int(followers.push_count.sum())
    assert pushed > 0  # the rebuild pushed followers out of the collider, as the server did


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[int, bytes]]:
    path = tmp_path_factory.mktemp("followers") / "head.mcap"
    return path, _record(_sim(), path)


def test_replay_rebuilds_followers_bit_for_bit(recording: tuple[Path, dict[int, bytes]]) -> None:
    path, want = recording
    rec = read_recording(path)
    assert not rec.problems
    followers, why = followers_from_info(rec.info)
    assert why is None and followers is not None
    got: dict[int, bytes] = {}
    done = threading.Event()

    def on_frame(frame) -> None:
        pos = followers.compute(frame.positions, frame.base_pos, frame.base_quat)
        got[frame.index] = pos.tobytes()

    player = Replayer(rec, speed=20.0, on_frame=on_frame, on_end=done.set, max_lag_s=10.0)
    with player.start():
        assert done.wait(30.0)
    rec.close()
    assert set(got) == set(want)
    assert all(got[k] == want[k] for k in want)


def test_bus_subscriber_rebuilds_followers_bit_for_bit(
    recording: tuple[Path, dict[int, bytes]],
) -> None:
    """A replay on Zenoh: a subscriber asks `info`, takes frames, rebuilds the followers."""
    path, want = recording
    rec = read_recording(path)
    port = free_port()
    client = open_session(mode="peer", listen=[f"tcp/127.0.0.1:{port}"])
    server = open_session(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    bus = BusReplay(server, "fol", rec)
    got: dict[int, bytes] = {}
    lock = threading.Lock()
    try:
        replies = []
        for _ in range(50):  # bounded: the peers find each other within a few tries
            replies = [r for r in client.get("hairsim/fol/info", timeout=2.0) if r.ok]
            if replies:
                break
        info = json.loads(replies[0].ok.payload.to_bytes())
        followers, why = followers_from_info(info)
        assert why is None and followers is not None

        def on_sample(sample) -> None:
            frame = decode_frame(sample.payload.to_bytes())
            with lock:
                got[frame.index] = followers.compute(
                    frame.positions, frame.base_pos, frame.base_quat
                ).tobytes()

        sub = client.declare_subscriber("hairsim/fol/frame", on_sample)
        done = threading.Event()
        player = Replayer(rec, speed=4.0, publish=bus.publish, on_end=done.set, max_lag_s=10.0)
        bus.replayer = player
        with player.start():
            assert done.wait(30.0)
        sub.undeclare()
    finally:
        bus.close()
        client.close()
        server.close()
        rec.close()
    with lock:
        assert len(got) >= FRAMES // 2  # a subscriber may lose frames, never get wrong ones
        assert all(got[k] == want[k] for k in got)


def _damage(data: dict[str, str]) -> None:
    fol = json.loads(data["followers"])
    text = fol["root_offset"]
    fol["root_offset"] = ("B" if text[0] != "B" else "C") + text[1:]
    data["followers"] = json.dumps(fol)


@pytest.mark.parametrize(
    ("change", "said"),
    [
        (lambda d: d.pop("followers"), "info has no follower data"),
        (_damage, "follower data damaged: its digest does not match"),
    ],
)
def test_missing_or_damaged_follower_data_plays_the_guides_alone(
    recording: tuple[Path, dict[int, bytes]], tmp_path: Path, change, said: str, capsys
) -> None:
    path, _ = recording
    bad = rewrite(path, tmp_path / "bad.mcap", info_change=change)
    assert main(["replay", str(bad), "--summary"]) == 0  # `hairsim replay` says so
    err = capsys.readouterr().err
    assert f"hairsim replay: warning: follower data: {said}" in err
    rec = read_recording(bad)
    try:
        assert any(said in p and "the guides are drawn alone" in p for p in rec.problems)
        followers, why = followers_from_info(rec.info)
        assert followers is None and why is not None and said in why
        # the guides still play, every frame of them
        assert len(rec.frames) == FRAMES
        assert rec.frame(0).positions.shape == (rec.info["vertex_count"], 3)
    finally:
        rec.close()


def test_no_followers_is_no_message() -> None:
    """A scene whose followers are off (here by a spec change over a text that says 9)
    rebuilds none and says nothing; the info's counts are the guides'."""
    spec = load_scene("head")
    sim = Simulation(replace(spec.with_hair(followers=0), base=replace(spec.base, strand_count=50)))
    info = json.loads(json.dumps(info_json(sim, name="t")))
    assert "followers = 9" in info["scene_text"] and "followers" not in info
    assert info["guides"] == info["drawn_strands"] == 50
    assert followers_from_info(info) == (None, None)
