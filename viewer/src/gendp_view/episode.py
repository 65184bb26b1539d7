"""Replaying a stored episode (the zarr episode store of ``gendp_protocols.episodes``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
from gendp_protocols.messages import ACTION_SPACES
from tqdm import tqdm

from gendp_view.view_logger import ViewLogger


def parse_episode_ref(ref: str) -> tuple[Path, int]:
    """``STORE:INDEX`` -> (store path, episode index); the last ``:`` separates them."""
    store, sep, index = ref.rpartition(":")
    if not sep or not store or not index.lstrip("-").isdigit():
        raise ValueError(f"--episode {ref!r}: expected STORE:INDEX, e.g. data/demos.zarr:3")
    return Path(store), int(index)


def guess_action_space(meta: dict, action_dim: int) -> str | None:
    """The episode's action space: ``meta["action_space"]`` if recorded, else the one
    space whose per-arm size divides ``action_dim`` (None when ambiguous)."""
    space = meta.get("action_space")
    if isinstance(space, str) and space in ACTION_SPACES:
        return space
    fits = [s for s, n in ACTION_SPACES.items() if action_dim and action_dim % n == 0]
    return fits[0] if len(fits) == 1 else None


def replay_episode(
    logger: ViewLogger,
    store_path: str | Path,
    index: int,
    action_space: str | None = None,
    progress: bool = True,
) -> int:
    """Log every step of episode ``index``: cameras, proprio and the recorded action,
    each at the step's capture time; the whole action trajectory as a static strip.
    Returns the number of steps logged."""
    from gendp_protocols.episodes import EpisodeStore

    store = EpisodeStore(store_path, mode="r")
    infos = {e.index: e for e in store.episodes()}
    if index not in infos:
        known = ", ".join(str(i) for i in sorted(infos)) or "none"
        raise ValueError(f"episode {index} is not in {store_path} (finished episodes: {known})")
    info = infos[index]
    try:
        actions = np.asarray(store.actions(index))
    except KeyError:  # recorded without actions (e.g. observation-only)
        actions = np.zeros((0, 0), np.float32)
    action_space = (
        action_space
        or info.action_space
        or (guess_action_space(dict(info.meta), actions.shape[-1]) if actions.size else None)
    )
    first = store.read_observation(index, 0)
    logger.log_proprio_base(first)
    if action_space is not None and actions.size:
        logger.log_trajectory("world/episode/actions", actions, action_space)
    logger.set_time(first.capture_time_ns, first.seq)
    outcome = {True: "success", False: "failure", None: "no outcome"}[info.success]
    logger.rec.log(
        "episode",
        rr.TextLog(f"episode {index} ({info.episode_id}, {outcome}): {info.meta}", level="INFO"),
    )
    for t in tqdm(range(info.length), desc=f"episode {index}", unit="step", disable=not progress):
        obs = first if t == 0 else store.read_observation(index, t)
        logger.log_observation(obs)
        if t < len(actions):
            logger.log_action(actions[t], action_space, obs.capture_time_ns, obs.seq)
    logger.rec.flush()
    return info.length
