"""In-memory windows of (point inputs, actions) for training."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from gendp_protocols.messages import ACTION_SPACES

from gendp_server.training.windows import padded_indices, window_starts


@dataclass
class EpisodeArrays:
    """One episode: ``points (T, K, 3+M)`` float32 policy inputs, ``actions (T, D)`` float32."""

    points: np.ndarray
    actions: np.ndarray

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=np.float32)
        self.actions = np.ascontiguousarray(self.actions, dtype=np.float32)
        if self.points.ndim != 3 or self.actions.ndim != 2:
            raise ValueError(
                f"episode: points {self.points.shape} must be (T, K, C), actions "
                f"{self.actions.shape} must be (T, D)"
            )
        if self.points.shape[0] != self.actions.shape[0]:
            raise ValueError(
                f"episode: {self.points.shape[0]} point frames but {self.actions.shape[0]} actions"
            )
        if self.points.shape[0] == 0:
            raise ValueError("episode: empty")

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


class WindowDataset:
    """Windows ``points (To, K, C)`` and ``actions (H, D)`` over a list of episodes."""

    def __init__(
        self, episodes: list[EpisodeArrays], horizon: int, obs_horizon: int, n_action_steps: int
    ) -> None:
        if not episodes:
            raise ValueError("dataset: no episodes")
        shapes = {(e.points.shape[1:], e.actions.shape[1]) for e in episodes}
        if len(shapes) != 1:
            raise ValueError(f"dataset: episodes disagree on (K, C) / D: {sorted(shapes)}")
        self.episodes = episodes
        self.horizon, self.obs_horizon = horizon, obs_horizon
        self.windows = window_starts(
            [e.length for e in episodes], horizon, obs_horizon - 1, n_action_steps - 1
        )
        if len(self.windows) == 0:
            raise ValueError(f"dataset: episodes too short for horizon={horizon}")

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        e, start = self.windows[i]
        ep = self.episodes[e]
        idx = padded_indices(int(start), self.horizon, ep.length)
        return ep.points[idx[: self.obs_horizon]], ep.actions[idx]

    def batch(self, indices: np.ndarray, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """``points (B, To, K, C)``, ``actions (B, H, D)`` on ``device``."""
        items = [self[int(i)] for i in indices]
        pts = torch.from_numpy(np.stack([p for p, _ in items]))
        act = torch.from_numpy(np.stack([a for _, a in items]))
        return pts.to(device, non_blocking=True), act.to(device, non_blocking=True)


def position_dims(action_space: str, action_dim: int) -> np.ndarray:
    """The action dims that are positions (x, y, z of each arm's ``ee_pose``), (A, 3)."""
    if action_space != "ee_pose":
        raise ValueError(
            f"augment.translate_m: needs ee_pose actions (positions in the points' frame), "
            f"not {action_space!r}"
        )
    per_arm = ACTION_SPACES["ee_pose"]
    return np.arange(action_dim // per_arm)[:, None] * per_arm + np.arange(3)[None, :]


def translation_shifts(n: int, translate_m: tuple[float, float, float], seed: int) -> torch.Tensor:
    """(n, 3) float32 shifts, uniform in ``[-translate_m, translate_m]`` per axis, from
    ``seed`` alone (a resumed run draws the same ones)."""
    g = torch.Generator().manual_seed(int(seed))
    r = torch.tensor(translate_m, dtype=torch.float32)
    return (torch.rand(n, 3, generator=g) * 2 - 1) * r


def translate_windows(
    points: torch.Tensor, actions: torch.Tensor, shift: torch.Tensor, dims: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor]:
    """``points (B, To, K, C)`` with xyz first and ``actions (B, H, D)`` moved by ``shift
    (B, 3)``: every point and every arm's position (``dims`` (A, 3), from
    :func:`position_dims`). New tensors; the inputs are left as they are."""
    s = shift.to(points.device, points.dtype)
    points = torch.cat([points[..., :3] + s[:, None, None, :], points[..., 3:]], dim=-1)
    actions = actions.clone()
    for arm in dims:
        actions[..., arm] += s[:, None, :].to(actions.dtype)
    return points, actions


def batch_indices(num_items: int, batch_size: int, step: int, seed: int) -> np.ndarray:
    """Indices of the batch at ``step`` from an endless stream of seeded epoch permutations.

    Depends only on (num_items, batch_size, step, seed), so a resumed run sees the same
    data order as an uninterrupted one.
    """
    first = step * batch_size
    out = []
    pos = first
    while len(out) < batch_size:
        epoch, offset = divmod(pos, num_items)
        perm = np.random.default_rng([seed, epoch]).permutation(num_items)
        take = min(batch_size - len(out), num_items - offset)
        out.extend(perm[offset : offset + take].tolist())
        pos += take
    return np.asarray(out, dtype=np.int64)


def split_episodes(
    num_episodes: int, val_fraction: float, seed: int
) -> tuple[list[int], list[int]]:
    """Episode-level split: (train, val) episode positions; val is empty for < 2 episodes."""
    order = np.random.default_rng([seed, 7919]).permutation(num_episodes).tolist()
    n_val = int(round(num_episodes * val_fraction))
    if val_fraction > 0 and num_episodes >= 2:
        n_val = max(1, min(n_val, num_episodes - 1))
    else:
        n_val = 0
    return sorted(order[n_val:]), sorted(order[:n_val])
