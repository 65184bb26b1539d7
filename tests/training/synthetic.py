"""Small synthetic demonstration datasets (arrays) for training tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from gendp_server.training.dataset import EpisodeArrays


def make_episodes(
    n: int = 3, length: int = 24, num_points: int = 32, num_fields: int = 2, seed: int = 0
) -> list[EpisodeArrays]:
    """Episodes whose actions (14-D: per arm 6 smooth joints + a gripper step) depend on
    time and on the episode; the point cloud moves with time so the policy can tell
    where in the episode it is."""
    rng = np.random.default_rng(seed)
    out = []
    for e in range(n):
        base = rng.uniform(-0.1, 0.1, (num_points, 3)).astype(np.float32)
        t = np.arange(length)[:, None]
        phase = 0.7 * e
        arm = np.concatenate(
            [np.sin(0.25 * t + phase + np.arange(6)), (np.cos(0.2 * t + phase) > 0)], axis=1
        )
        actions = np.concatenate([arm, 0.5 * arm], axis=1).astype(np.float32)
        frames = []
        for i in range(length):
            shift = 0.02 * np.array(
                [np.sin(0.25 * i + phase), np.cos(0.25 * i + phase), i / length]
            )
            sims = np.broadcast_to(
                np.array([i / length, e / n] + [0.5] * (num_fields - 2))[:num_fields],
                (num_points, num_fields),
            )
            frames.append(np.concatenate([base + shift, sims], axis=1))
        out.append(EpisodeArrays(np.stack(frames).astype(np.float32), actions))
    return out


def write_store(path: Path, episodes: int = 3, frames: int = 10) -> Path:
    """A real episode store of ``episodes`` x ``frames`` synthetic 2-camera observations
    (48 x 64) with 14-D joint actions, 10 Hz capture times."""
    from gendp_protocols.episodes import EpisodeStore
    from gendp_protocols.synthetic import synthetic_observation

    store = EpisodeStore(path)
    for e in range(episodes):
        w = store.begin_episode({"action_space": "joint_pos", "task": "synthetic"})
        for t in range(frames):
            action = np.sin(0.3 * t + e + np.arange(14)).astype(np.float32)
            obs = synthetic_observation(
                n_cameras=2,
                height=48,
                width=64,
                seq=t,
                seed=100 * e + t,
                episode_id=f"ep{e}",
                capture_time_ns=1_700_000_000_000_000_000 + t * 100_000_000,
            )
            w.append(obs, action)
        w.finish(success=True)
    return path
