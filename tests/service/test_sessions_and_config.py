"""Session history sampling, latest-wins intake, episodes, and settings precedence."""

from __future__ import annotations

import numpy as np
import pytest
from gendp_protocols.synthetic import synthetic_observation
from gendp_server.service.config import load_settings
from gendp_server.service.pipeline import FrameFeatures
from gendp_server.service.sessions import SessionRegistry
from pydantic import ValidationError

MS = 1_000_000


def _obs(seq: int, t_ms: float, episode: str = "ep0", robot: str = "r1"):
    o = synthetic_observation(1, 8, 8, seq=seq, robot_id=robot, episode_id=episode)
    return o.model_copy(update={"capture_time_ns": int(t_ms * MS)})


def _features() -> FrameFeatures:
    z = np.zeros((4, 3), np.float32)
    return FrameFeatures(z, np.zeros((4, 1), np.float32), np.zeros((4, 4), np.float32))


def test_history_is_sampled_at_the_obs_interval_from_a_30hz_stream() -> None:
    reg = SessionRegistry(obs_horizon=3, obs_interval_s=0.1, idle_s=60)
    for i in range(20):  # 30 Hz: 0, 33.3, 66.7, ... ms
        reg.receive(_obs(i, i * 1000 / 30), received_ns=i, decode_ms=0.0)
    s = reg.session("r1")
    current = s.pending
    assert current is not None and current.seq == 19
    hist = s.history_for(current, 3, 0.1)
    # 633 ms -> nearest to 533 ms is seq 16 (533), to 433 ms seq 13 (433)
    assert [f.seq for f in hist] == [13, 16, 19]


def test_computed_frames_are_reused_when_close_enough() -> None:
    reg = SessionRegistry(obs_horizon=2, obs_interval_s=0.1, idle_s=60)
    for i in range(13):  # 40 Hz: seq 12 at 300 ms, the ideal history frame is seq 8
        reg.receive(_obs(i, i * 25.0), received_ns=i, decode_ms=0.0)
    s = reg.session("r1")
    ring = {f.seq: f for f in s.ring}
    ring[7].features = _features()  # 25 ms early: less than a third of the interval
    assert [f.seq for f in s.history_for(ring[12], 2, 0.1)] == [7, 12]
    ring[7].features, ring[6].features = None, _features()  # 50 ms early: too far
    assert [f.seq for f in s.history_for(ring[12], 2, 0.1)] == [8, 12]


def test_episode_start_pads_with_the_first_frame_and_a_new_episode_resets() -> None:
    reg = SessionRegistry(obs_horizon=2, obs_interval_s=0.1, idle_s=60)
    superseded, new = reg.receive(_obs(0, 0.0), 0, 0.0)
    assert (superseded, new) == (False, True)
    s = reg.session("r1")
    assert [f.seq for f in s.history_for(s.pending, 2, 0.1)] == [0, 0]
    superseded, new = reg.receive(_obs(1, 33.0), 1, 0.0)
    assert (superseded, new) == (True, False)  # the unserved frame 0 lost to frame 1
    assert s.pending.seq == 1
    superseded, new = reg.receive(_obs(0, 66.0, episode="ep1"), 2, 0.0)
    assert new and s.episode_id == "ep1" and [f.seq for f in s.ring] == [0]
    assert [f.capture_time_ns for f in s.history_for(s.pending, 2, 0.1)] == [66 * MS] * 2


def test_take_pending_serves_each_robot_once_oldest_first() -> None:
    reg = SessionRegistry(obs_horizon=2, obs_interval_s=0.1, idle_s=60)
    reg.receive(_obs(0, 0.0, robot="b"), 10, 0.0)
    reg.receive(_obs(0, 0.0, robot="a"), 20, 0.0)
    reg.receive(_obs(0, 0.0, robot="c"), 30, 0.0)
    with reg.cond:
        jobs = reg.take_pending(2, exclude={"b"})
    assert [s.robot_id for s, _ in jobs] == ["a", "c"]
    with reg.cond:
        assert [s.robot_id for s, _ in reg.take_pending(8, set())] == ["b"]
        assert reg.take_pending(8, set()) == []  # a and c are busy, b has nothing new
    reg.release(["a", "b", "c"])
    assert reg.expire_idle(now_ns=10**12) == ["b", "a", "c"]


def test_settings_defaults_yaml_env_flags_precedence(tmp_path, monkeypatch) -> None:
    cfg = tmp_path / "server.yaml"
    cfg.write_text(
        "checkpoint: /ckpt\nmax_batch: 3\nmax_obs_age_s: 0.25\n"
        "zenoh:\n  mode: client\n  connect: [tcp/10.0.0.1:7447]\n"
    )
    s = load_settings(cfg)
    assert s.max_batch == 3 and s.max_obs_age_s == 0.25 and str(s.checkpoint) == "/ckpt"
    assert s.zenoh.mode == "client" and s.zenoh.connect == ["tcp/10.0.0.1:7447"]
    assert s.streaming and s.request and not s.debug_fields and s.metrics_port == 9464
    monkeypatch.setenv("GENDP_SERVER_MAX_BATCH", "5")
    monkeypatch.setenv("GENDP_SERVER_DEBUG_FIELDS", "true")
    s = load_settings(cfg)
    assert s.max_batch == 5 and s.debug_fields
    assert load_settings(cfg, max_batch=7, server_id=None).max_batch == 7
    cfg.write_text("checkpoint: /ckpt\nmax_bach: 3\n")
    with pytest.raises(ValidationError, match="max_bach"):
        load_settings(cfg)
    with pytest.raises(FileNotFoundError):
        load_settings(tmp_path / "missing.yaml")


def test_default_zenoh_is_a_peer_listening_on_7447(monkeypatch) -> None:
    s = load_settings(None, checkpoint="/c")
    assert s.zenoh.mode == "peer" and s.zenoh.listen == ["tcp/0.0.0.0:7447"]
    assert s.zenoh.connect == []
    # a partial override keeps the server defaults for the rest (no stray connect endpoint)
    monkeypatch.setenv("GENDP_SERVER_ZENOH__LISTEN", '["tcp/127.0.0.1:7500"]')
    s = load_settings(None, checkpoint="/c")
    assert s.zenoh.listen == ["tcp/127.0.0.1:7500"] and s.zenoh.connect == []
    assert s.zenoh.mode == "peer"
