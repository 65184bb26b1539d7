"""Collected episodes round-trip through the episode store and reproduce from their seed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from gendp_protocols.episodes import EpisodeStore
from gendp_sim.collect import CollectConfig, collect, run_expert_episode
from gendp_sim.env import SimEnv


class _ListWriter:
    """Stands in for an EpisodeWriter: keeps what would be written."""

    def __init__(self) -> None:
        self.frames: list = []

    def append(self, obs, action) -> int:
        self.frames.append((obs, action))
        return len(self.frames) - 1


def test_collected_episode_round_trips_and_reproduces(tmp_path: Path) -> None:
    out = tmp_path / "pencil.zarr"
    cfg = CollectConfig(
        task="insert_pencil", out=str(out), width=64, height=48, color_codec="zstd",
        record_every=4, labels=True,
    )  # fmt: skip
    results = collect(cfg, episodes=1, workers=1, seed_start=3)
    assert [r.success for r in results] == [True]

    store = EpisodeStore(out, mode="r")
    (info,) = store.episodes()
    assert info.success is True
    assert info.meta["task"] == "insert_pencil" and info.meta["seed"] == 3
    assert info.meta["action_space"] == "ee_pose"
    assert info.cameras == ["camera_0", "camera_1", "camera_2", "camera_3"]
    actions = store.actions(info.index)
    assert actions.shape == (info.length, 10)

    # the same seed in this process gives the same frames, bit for bit
    env = SimEnv("insert_pencil", 64, 48)
    writer = _ListWriter()
    ok, n = run_expert_episode(env, 3, "train", writer, record_every=4)
    assert ok and n == info.length
    np.testing.assert_array_equal(np.stack([a for _, a in writer.frames]), actions)
    for t in (0, n // 2, n - 1):
        stored = store.read_observation(info.index, t)
        obs, _ = writer.frames[t]
        for cam, ref in zip(stored.cameras, obs.cameras):
            assert cam.name == ref.name
            np.testing.assert_array_equal(cam.depth, ref.depth)
            np.testing.assert_array_equal(cam.color, ref.color)
            np.testing.assert_allclose(cam.K, ref.K)
            np.testing.assert_allclose(cam.T_world_camera, ref.T_world_camera)
        np.testing.assert_allclose(stored.proprio.joint_pos, obs.proprio.joint_pos)
    # the part labels stored beside the frames are the simulator's, frame for frame
    env.reset(3, "train")
    _, labels = env.observe_labelled()
    for cam, lab in zip(info.cameras, labels):
        np.testing.assert_array_equal(store.read_labels(info.index, cam, 0, 1)[0], lab)
