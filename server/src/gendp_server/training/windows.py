"""Training windows over episodes, padded like Diffusion Policy's SequenceSampler.

A window of ``horizon`` frames starts anywhere from ``-pad_before`` to
``length - horizon + pad_after``; frames outside the episode repeat its first or last
frame. With ``pad_before = obs_horizon - 1`` the first executed action of the first
window is the episode's first action; ``pad_after = n_action_steps - 1`` lets the last
executed chunk start at the last frame.
"""

from __future__ import annotations

import numpy as np


def window_starts(
    episode_lengths: list[int], horizon: int, pad_before: int, pad_after: int
) -> np.ndarray:
    """``(N, 2)`` int64 rows of (episode, start frame) for every window."""
    rows = []
    for e, length in enumerate(episode_lengths):
        last = length - horizon + pad_after
        for s in range(-pad_before, last + 1):
            rows.append((e, s))
    return np.asarray(rows, dtype=np.int64).reshape(-1, 2)


def padded_indices(start: int, length: int, episode_length: int) -> np.ndarray:
    """Frame indices ``(length,)`` of a window starting at ``start``, clamped to the episode."""
    return np.clip(np.arange(start, start + length), 0, episode_length - 1)
