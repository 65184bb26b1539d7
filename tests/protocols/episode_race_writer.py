"""Subprocess used by test_episode_race: one of several writers sharing one store.

``python -m tests.protocols.episode_race_writer DIR WRITER TAKES SEED [hang]``: begins
TAKES short episodes (1 to 4 frames), discards about 30% of them at random, and marks
every frame with its writer and take (episode_id, seq, capture time, action), so a
reader can tell whether a finished episode holds frames of one take only. With
``hang`` the last take never ends: it prints ``RECORDING`` and appends forever until
the test kills it.
"""

from __future__ import annotations

import sys

import numpy as np
from gendp_protocols.episodes import EpisodeStore
from gendp_protocols.synthetic import synthetic_observation

H, W = 16, 16


def take_frame(writer: int, take: int, t: int):
    obs = synthetic_observation(
        n_cameras=1, height=H, width=W, seq=t, seed=writer * 100_000 + take * 10 + t,
        robot_id=f"writer{writer}", episode_id=f"w{writer}-t{take}",
        capture_time_ns=10**18 + writer * 10**15 + take * 10**9 + t,
    )  # fmt: skip
    return obs, np.full(4, writer * 10_000 + take + t / 100, np.float32)


def main(path: str, writer: int, takes: int, seed: int, hang: bool) -> None:
    rng = np.random.default_rng(seed)
    store = EpisodeStore(path, flush_every=2)
    for take in range(takes):
        n = int(rng.integers(1, 5))
        w = store.begin_episode({"writer": writer, "take": take, "frames": n})
        for t in range(n):
            w.append(*take_frame(writer, take, t))
        if rng.random() < 0.3:
            w.discard("random discard")
        else:
            w.finish(success=True)
    if hang:
        w = store.begin_episode({"writer": writer, "take": takes, "frames": -1})
        t = 0
        while True:
            w.append(*take_frame(writer, takes, t))
            t += 1
            if t == 3:
                print("RECORDING", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), "hang" in sys.argv)
