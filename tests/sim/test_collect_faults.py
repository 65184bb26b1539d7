"""`gendp-sim collect --workers 2` on hang_mug survives a take that raises, a worker
that dies and a collection killed outright, and `--resume` finishes it to its count
with every seed once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from gendp_protocols.episodes import STATUS_RECORDING, EpisodeStore

GENDP_SIM = str(Path(sys.executable).with_name("gendp-sim"))
SMALL = ["--task", "hang_mug", "--width", "64", "--height", "48", "--record-every", "8"]


def _collect(out: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [GENDP_SIM, "collect", *SMALL, "--out", str(out), "--workers", "2", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=1200)


def _check_whole(store: EpisodeStore) -> list[int]:
    seeds = []
    for info in store.episodes():
        assert info.success is True
        seeds.append(info.meta["seed"])
        assert store.actions(info.index).shape[0] == info.length
        assert store.capture_times(info.index).shape == (info.length,)
        store.read_observation(info.index, info.length - 1)
    assert len(seeds) == len(set(seeds)), f"a seed was recorded twice: {sorted(seeds)}"
    return seeds


def test_collect_survives_faults_and_resumes_after_a_kill(tmp_path: Path) -> None:
    out = tmp_path / "mug.zarr"
    done = _collect(out, "--episodes", "3", "--inject-fault", "1:raise", "--inject-fault", "2:exit")
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["kept"] == 3 and summary["error"] == [1] and summary["crashed"] == [2]
    assert "seed 1: error (RuntimeError: injected fault at seed 1)" in done.stderr
    assert "died (exit 17) at seed 2" in done.stderr
    store = EpisodeStore(out, mode="r")
    assert len(_check_whole(store)) == 3
    crashed = [r for r in store.records() if r.meta.get("seed") == 2]
    assert [r.status for r in crashed] == [STATUS_RECORDING]
    assert (crashed[0].index, STATUS_RECORDING) in store.unfinished()

    refused = _collect(out, "--episodes", "3")
    assert refused.returncode == 1 and "--resume" in refused.stderr

    # a collection killed outright (the whole process group, workers included) ...
    cmd = [GENDP_SIM, "collect", *SMALL, "--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(
        [*cmd, "--episodes", "8", "--resume"], stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 900
        while len(EpisodeStore(out, mode="r").episodes()) < 4 and proc.poll() is None:
            assert time.monotonic() < deadline, "the resumed collection made no progress"
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    killed_at = len(EpisodeStore(out, mode="r").episodes())
    assert 4 <= killed_at < 8

    # ... resumes to its count without repeating a seed
    resumed = _collect(out, "--episodes", "8", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    seeds = _check_whole(EpisodeStore(out, mode="r"))
    assert len(seeds) == 8 and 1 not in seeds  # the seed whose take raised is not retried
    again = _collect(out, "--episodes", "8", "--resume")
    assert again.returncode == 0 and json.loads(again.stdout.splitlines()[-1])["takes"] == 0
