"""The zarr episode store: round trips, windows, crash safety, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gendp_protocols.episodes import (
    STATUS_ABORTED,
    STATUS_DISCARDED,
    STATUS_EMPTY,
    STATUS_RECORDING,
    EpisodeStore,
)
from gendp_protocols.messages import Observation, Proprio
from gendp_protocols.synthetic import synthetic_observation

from tests.protocols.episode_recorder import episode_length, frame

REPO = Path(__file__).resolve().parents[2]


def assert_frame_equal(a: Observation, b: Observation, color_tol: float | None) -> None:
    assert (b.robot_id, b.episode_id, b.seq, b.capture_time_ns) == (
        a.robot_id, a.episode_id, a.seq, a.capture_time_ns,
    )  # fmt: skip
    assert [c.name for c in a.cameras] == [c.name for c in b.cameras]
    for x, y in zip(a.cameras, b.cameras):
        assert y.capture_time_ns == x.capture_time_ns
        np.testing.assert_array_equal(y.depth, x.depth)
        assert y.depth.dtype == x.depth.dtype
        np.testing.assert_array_equal(y.K, x.K)
        np.testing.assert_array_equal(y.T_world_camera, x.T_world_camera)
        if color_tol is None:
            np.testing.assert_array_equal(y.color, x.color)
        else:
            assert np.abs(y.color.astype(float) - x.color).mean() < color_tol
    for name in ("joint_pos", "ee_pose", "gripper", "T_world_base"):
        va, vb = getattr(a.proprio, name), getattr(b.proprio, name)
        assert (va is None) == (vb is None), name
        if va is not None:
            np.testing.assert_array_equal(va, vb)


def record(store: EpisodeStore, episode: int, success: bool | None = True) -> list:
    frames = [frame(episode, t) for t in range(episode_length(episode))]
    with store.begin_episode({"task": "mug_hang", "objects": [f"mug_{episode}"]}) as w:
        for obs, action in frames:
            w.append(obs, action)
        w.finish(success=success)
    return frames


@pytest.mark.parametrize(("codec", "tol"), [("jpeg", 6.0), ("zstd", None)])
def test_round_trip_of_several_episodes(tmp_path: Path, codec: str, tol: float | None) -> None:
    store = EpisodeStore(tmp_path / "demos.zarr", color_codec=codec, flush_every=3)
    recorded = [record(store, e, success=[True, False, None][e]) for e in range(3)]
    for reopened in (store, EpisodeStore(tmp_path / "demos.zarr", mode="r")):
        infos = reopened.episodes()
        assert [i.index for i in infos] == [0, 1, 2]
        assert [i.length for i in infos] == [episode_length(e) for e in range(3)]
        assert [i.success for i in infos] == [True, False, None]
        assert infos[1].meta == {"task": "mug_hang", "objects": ["mug_1"]}
        assert infos[1].cameras == ["camera_0", "camera_1"] and infos[1].episode_id == "ep1"
        for e, frames in enumerate(recorded):
            actions = reopened.actions(e)
            assert actions.shape == (len(frames), 14) and actions.dtype == np.float32
            np.testing.assert_array_equal(actions, np.stack([a for _, a in frames]))
            np.testing.assert_array_equal(
                reopened.proprio(e), np.stack([o.proprio.joint_pos for o, _ in frames])
            )
            assert reopened.proprio(e, "ee_pose").shape == (len(frames), 2, 4, 4)
            np.testing.assert_array_equal(
                reopened.capture_times(e), [o.capture_time_ns for o, _ in frames]
            )
            for t in (0, len(frames) // 2, len(frames) - 1, -1):
                got = reopened.read_observation(e, t)
                want, action = frames[t]
                assert_frame_equal(want, got, tol)
                np.testing.assert_array_equal(got.demo_action, action)


def test_windowed_reads(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s", color_codec="zstd")
    frames = record(store, 2)
    win = store.read_camera(0, "camera_1", 3, 7)
    assert win["color"].shape == (4, 48, 64, 3) and win["depth"].shape == (4, 48, 64)
    assert win["K"].shape == (4, 3, 3) and win["T_world_camera"].shape == (4, 4, 4)
    for i, t in enumerate(range(3, 7)):
        cam = frames[t][0].cameras[1]
        np.testing.assert_array_equal(win["color"][i], cam.color)
        np.testing.assert_array_equal(win["depth"][i], cam.depth)
        assert win["capture_time_ns"][i] == cam.capture_time_ns
    obs = store.read_observations(0, 5, 7)
    assert [o.seq for o in obs] == [5, 6]
    assert store.read_camera(0, "camera_0")["color"].shape[0] == len(frames)
    with pytest.raises(KeyError, match="camera_9"):
        store.capture_times(0, "camera_9")


def test_camera_capture_times_are_each_cameras_own(tmp_path: Path) -> None:
    """``capture_times(i, camera)`` reads that camera's frame stamps, not the step's."""
    store = EpisodeStore(tmp_path / "s", color_codec="zstd")
    with store.begin_episode({"source": "teleop"}) as w:
        for t in range(6):
            obs = synthetic_observation(2, 8, 8, seq=t, seed=t, capture_time_ns=1000 * t)
            cams = [c.model_copy(update={"capture_time_ns": 1000 * t - 7 * (i + 1)})
                    for i, c in enumerate(obs.cameras)]  # fmt: skip
            w.append(obs.model_copy(update={"cameras": cams}), np.zeros(10, np.float32))
    np.testing.assert_array_equal(store.capture_times(0), 1000 * np.arange(6))
    for i, name in enumerate(("camera_0", "camera_1")):
        np.testing.assert_array_equal(
            store.capture_times(0, name), 1000 * np.arange(6) - 7 * (i + 1)
        )


def test_long_episode_grows_past_preallocated_capacity(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s", flush_every=10)
    with store.begin_episode({"source": "sim"}) as w:
        for t in range(70):
            obs = synthetic_observation(1, 8, 8, seq=t, seed=t, capture_time_ns=t)
            w.append(obs, np.full(10, t, np.float32))
    (info,) = store.episodes()
    assert info.length == 70 and info.success is None
    np.testing.assert_array_equal(store.actions(0)[:, 0], np.arange(70))
    np.testing.assert_array_equal(store.capture_times(0), np.arange(70))
    assert store.read_observation(0, 69).seq == 69
    assert store.read_camera(0, "camera_0")["depth"].shape == (70, 8, 8)


def test_float_depth_and_no_actions(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s")
    obs = synthetic_observation(1, 16, 16)
    cam = obs.cameras[0].model_copy(update={"depth": obs.cameras[0].depth_m()})
    obs = obs.model_copy(update={"cameras": [cam], "proprio": Proprio(joint_pos=np.zeros(3))})
    with store.begin_episode() as w:
        w.append(obs)
    got = store.read_observation(0, 0)
    assert got.cameras[0].depth.dtype == np.float32
    np.testing.assert_array_equal(got.cameras[0].depth, cam.depth)
    assert got.demo_action is None and got.proprio.ee_pose is None
    with pytest.raises(KeyError, match="without actions"):
        store.actions(0)
    with pytest.raises(KeyError, match="ee_pose"):
        store.proprio(0, "ee_pose")


def test_demo_action_of_the_observation_is_the_default_action(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s")
    obs = synthetic_observation(1, 8, 8, demo_action=np.arange(20, dtype=np.float32))
    obs = obs.model_copy(update={"demo_action_space": "ee_pose"})
    with store.begin_episode() as w:
        w.append(obs)
    assert store.info(0).action_space == "ee_pose"
    got = store.read_observation(0, 0)
    np.testing.assert_array_equal(got.demo_action, np.arange(20))
    assert got.demo_action_space == "ee_pose"


def test_frames_must_match_the_first_frame(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s")
    w = store.begin_episode()
    w.append(*frame(0, 0))
    smaller = synthetic_observation(2, 24, 32)
    with pytest.raises(ValueError, match=r"cameras\.camera_0\.color"):
        w.append(smaller, np.zeros(14, np.float32))
    with pytest.raises(ValueError, match="actions"):
        w.append(frame(0, 1)[0], None)
    with pytest.raises(ValueError, match="cameras"):
        w.append(synthetic_observation(1, 48, 64), np.zeros(14, np.float32))
    with pytest.raises(ValueError, match=r"actions: float32 \(13,\)"):
        w.append(frame(0, 1)[0], np.zeros(13, np.float32))
    w.append(*frame(0, 1))
    assert w.finish().length == 2


def test_bad_indices_and_names(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s")
    record(store, 0)
    store.begin_episode().append(*frame(1, 0))  # left recording
    with pytest.raises(IndexError, match="episode 5 does not exist"):
        store.read_observation(5, 0)
    with pytest.raises(IndexError, match="episode 1 is 'recording'"):
        store.actions(1)
    with pytest.raises(IndexError, match="frame 5 is out of range"):
        store.read_observation(0, 5)
    with pytest.raises(IndexError, match="frame -6"):
        store.read_observation(0, -6)
    with pytest.raises(IndexError, match="window"):
        store.read_camera(0, "camera_0", 2, 9)
    with pytest.raises(KeyError, match="camera_9"):
        store.read_camera(0, "camera_9")
    with pytest.raises(TypeError):
        store.actions("0")  # type: ignore[arg-type]
    with pytest.raises(KeyError, match="velocity"):
        store.proprio(0, "velocity")


def test_discard_abort_and_read_only(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s")
    w = store.begin_episode()
    w.append(*frame(0, 0))
    w.discard("expert failed")
    # a tombstone: the number stays claimed, the frames are gone
    folder = tmp_path / "s" / "episode_000000"
    assert [p.name for p in folder.iterdir()] == ["zarr.json"]
    assert store.records()[0].status == STATUS_DISCARDED
    assert store.unfinished() == [] and store.episodes() == []
    with pytest.raises(RuntimeError, match="boom"):
        with store.begin_episode() as w:
            w.append(*frame(0, 0))
            raise RuntimeError("boom")
    assert store.unfinished() == [(1, STATUS_ABORTED)]  # a discarded number is not reused
    record(store, 0)
    assert [e.index for e in store.episodes()] == [2]
    with pytest.raises(IndexError, match="discarded"):
        store.read_observation(0, 0)
    ro = EpisodeStore(tmp_path / "s", mode="r")
    with pytest.raises(PermissionError):
        ro.begin_episode()
    with pytest.raises(FileNotFoundError):
        EpisodeStore(tmp_path / "nothing", mode="r")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group"}')
    with pytest.raises(ValueError, match="not an episode store"):
        EpisodeStore(tmp_path / "other")
    with pytest.raises(ValueError, match="JSON"):
        store.begin_episode({"when": object()})


def test_sigkill_mid_episode_keeps_finished_episodes(tmp_path: Path) -> None:
    path = tmp_path / "crash.zarr"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.protocols.episode_recorder", str(path), "3"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert line.strip() == "RECORDING", proc.stderr.read() if proc.stderr else ""
    finally:
        os.kill(proc.pid, signal.SIGKILL)  # mid-append: frames are still being written
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL

    store = EpisodeStore(path)
    assert [e.index for e in store.episodes()] == [0, 1, 2]
    assert store.unfinished() == [(3, STATUS_RECORDING)]
    for e in range(3):
        info = store.info(e)
        assert info.length == episode_length(e) and info.success == (e % 2 == 0)
        for t in range(info.length):
            want, action = frame(e, t)
            assert_frame_equal(want, store.read_observation(e, t), color_tol=6.0)
            np.testing.assert_array_equal(store.actions(e)[t], action)
    with pytest.raises(IndexError, match="recording"):
        store.read_observation(3, 0)
    # a later writer continues with a new episode; the store stays consistent
    record(store, 4)
    assert [e.index for e in EpisodeStore(path, mode="r").episodes()] == [0, 1, 2, 4]
    assert_frame_equal(frame(4, 2)[0], store.read_observation(4, 2), color_tol=6.0)


def test_a_claim_is_never_shared_or_undone(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s")
    (tmp_path / "s" / "episode_000000").mkdir()  # claimed by a writer killed at once
    w = store.begin_episode()
    assert w.index == 1 and store.unfinished() == [(0, STATUS_EMPTY), (1, STATUS_RECORDING)]
    w.append(*frame(0, 0))
    # another process rewrote this episode's metadata: finish refuses to mark it
    meta = tmp_path / "s" / "episode_000001" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["writer"]["token"] = "someone-else"
    meta.write_text(json.dumps(doc))
    with pytest.raises(RuntimeError, match="another writer"):
        w.finish()
    assert store.episodes() == []


def test_part_labels_are_stored_per_camera_when_given(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "s")
    obs, action = frame(0, 0)
    labels = [np.full(c.depth.shape, 3 + i, np.uint8) for i, c in enumerate(obs.cameras)]
    with store.begin_episode() as w:
        w.append(obs, action, labels)
        with pytest.raises(ValueError, match="labels"):
            w.append(*frame(0, 1))  # every frame or none
        bad = [lab[:-1] for lab in labels]
        with pytest.raises(ValueError, match=r"labels\.camera_0: want uint8"):
            w.append(*frame(0, 1), bad)
        w.append(*frame(0, 1), labels)
    assert store.has_labels(0)
    got = store.read_labels(0, obs.cameras[1].name)
    assert got.shape == (2, *obs.cameras[1].depth.shape) and (got == 4).all()
    record(store, 1)
    assert not store.has_labels(1)
    with pytest.raises(KeyError, match="without part labels"):
        store.read_labels(1, obs.cameras[0].name)
