"""Subprocess used by test_episodes: records finished episodes, then records a partial
one forever until it is killed. ``python -m tests.protocols.episode_recorder DIR N``."""

from __future__ import annotations

import sys

import numpy as np
from gendp_protocols.episodes import EpisodeStore
from gendp_protocols.synthetic import synthetic_observation

H, W, CAMERAS = 48, 64, 2


def frame(episode: int, t: int):
    obs = synthetic_observation(
        n_cameras=CAMERAS, height=H, width=W, seq=t, seed=1000 * episode + t,
        capture_time_ns=10**18 + 10**8 * t, episode_id=f"ep{episode}",
    )  # fmt: skip
    return obs, np.full(14, episode + t / 100, np.float32)


def episode_length(episode: int) -> int:
    return 5 + 3 * episode


def main(path: str, finished: int) -> None:
    store = EpisodeStore(path, flush_every=4)
    for e in range(finished):
        with store.begin_episode({"task": "mug_hang", "objects": [f"mug_{e}"]}) as w:
            for t in range(episode_length(e)):
                w.append(*frame(e, t))
            w.finish(success=e % 2 == 0)
    w = store.begin_episode({"task": "partial"})
    t = 0
    while True:
        w.append(*frame(finished, t))
        t += 1
        if t == 6:
            print("RECORDING", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
