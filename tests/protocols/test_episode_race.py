"""Several processes writing one episode store at once, one of them killed mid-episode:
every finished episode reads back whole and holds the frames of exactly one take."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
from gendp_protocols.episodes import STATUS_DISCARDED, STATUS_RECORDING, EpisodeStore

from tests.protocols.episode_race_writer import take_frame

REPO = Path(__file__).resolve().parents[2]
WRITERS, TAKES = 3, 100


def _spawn(path: Path, writer: int, takes: int, hang: bool = False) -> subprocess.Popen:
    args = [sys.executable, "-m", "tests.protocols.episode_race_writer", str(path)]
    args += [str(writer), str(takes), str(1234 + writer)] + (["hang"] if hang else [])
    return subprocess.Popen(
        args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip


def test_racing_writers_and_a_sigkill_lose_nothing(tmp_path: Path) -> None:
    path = tmp_path / "race.zarr"
    EpisodeStore(path)  # created once, as collect does before its workers
    victim = _spawn(path, WRITERS, 20, hang=True)
    writers = [_spawn(path, w, TAKES) for w in range(WRITERS)]
    try:
        line = victim.stdout.readline() if victim.stdout else ""
        assert line.strip() == "RECORDING", victim.stderr.read() if victim.stderr else ""
        os.kill(victim.pid, signal.SIGKILL)  # mid-append, while the others still write
        victim.wait(timeout=60)
        for p in writers:
            _, err = p.communicate(timeout=600)
            assert p.returncode == 0, err
    finally:
        for p in [victim, *writers]:
            if p.poll() is None:
                p.kill()

    store = EpisodeStore(path, mode="r")
    records = store.records()
    indices = [r.index for r in records]
    assert indices == sorted(set(indices))
    # every take claimed exactly one number, the killed one included
    takes = sorted((r.meta["writer"], r.meta["take"]) for r in records)
    want = [(w, t) for w in range(WRITERS) for t in range(TAKES)] + [
        (WRITERS, t) for t in range(21)
    ]
    assert takes == sorted(want)
    assert store.unfinished() == [
        (r.index, STATUS_RECORDING) for r in records if r.meta["frames"] == -1
    ]
    finished = store.episodes()
    discarded = [r for r in records if r.status == STATUS_DISCARDED]
    assert len(finished) + len(discarded) + 1 == len(records)
    assert 0.15 < len(discarded) / len(records) < 0.45
    for info in finished:
        writer, take, n = (info.meta[k] for k in ("writer", "take", "frames"))
        assert info.length == n, info
        actions = store.actions(info.index)
        assert actions.shape == (n, 4)
        for t in range(n):
            want_obs, want_action = take_frame(writer, take, t)
            got = store.read_observation(info.index, t)
            assert (got.robot_id, got.episode_id, got.seq) == (
                want_obs.robot_id, want_obs.episode_id, t,
            )  # fmt: skip
            assert got.capture_time_ns == want_obs.capture_time_ns
            np.testing.assert_array_equal(got.cameras[0].depth, want_obs.cameras[0].depth)
            np.testing.assert_array_equal(actions[t], want_action)
    # a tombstone keeps no frames, and the store takes new episodes after all of it
    for r in discarded[:5]:
        folder = path / f"episode_{r.index:06d}"
        assert [p.name for p in folder.iterdir()] == ["zarr.json"]
    w = EpisodeStore(path).begin_episode({"writer": 9, "take": 0, "frames": 1})
    assert w.index == max(indices) + 1
    w.append(*take_frame(9, 0, 0))
    assert w.finish().index == max(indices) + 1
