"""Real-time chunking under injected delay (issue 25 item 3), end to end: a real server
subprocess (``--prefix-mode rtc --inject-delay-ms 200``, random-weight tiny checkpoint),
real zenoh on loopback, real SAPIEN at 160x120. The async rollout in ``rtc`` mode sends
the committed prefix with every frame, the server freezes chunk steps to it, and the
frame -> chunk latency the rollout measures includes the delay. Deadlines are generous:
nothing here asks the machine to be quiet."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_sim import cli
from gendp_sim.env import SimEnv
from gendp_sim.rollout import run_async_policy_rollout

from tests.e2e.server_fixture import make_checkpoint, server_factory  # noqa: F401
from tests.e2e.test_sim_closed_loop import BOX_HI, BOX_LO, TOP_DOWN_6D

pytestmark = pytest.mark.timeout(600)

DELAY_MS = 200.0


def test_rtc_async_episode_under_injected_delay(
    tmp_path: Path,
    port: int,
    server_factory,  # noqa: F811
    capsys,
) -> None:
    lo = np.concatenate([BOX_LO, TOP_DOWN_6D - 0.02, [0.0]])
    hi = np.concatenate([BOX_HI, TOP_DOWN_6D + 0.02, [1.0]])
    ckpt = make_checkpoint(
        tmp_path / "ckpt", action_space="ee_pose", action_dim=10, action_limits=(lo, hi)
    )
    flags = ["--prefix-mode", "rtc", "--inject-delay-ms", str(DELAY_MS), "--max-obs-age-s", "30"]
    # an rtc server exports the denoiser's backward graph for ONNX Runtime at start-up
    # (15-50 s on 2 cores); it then serves rtc on ONNX Runtime
    server_factory(ckpt, port, extra_args=flags, ready_timeout_s=300)
    env = SimEnv("insert_pencil", width=160, height=120, robot_id="sim-rtc")
    with open_session(loopback(port)) as session:
        client = PolicyClient(session, "sim-rtc", accept_action_spaces=["ee_pose"])
        try:
            info = client.connect(timeout_s=60)
            assert info.prefix_mode == "rtc" and info.inject_delay_ms == DELAY_MS
            # guided by the exported backward graph: the same chunks as torch's autograd
            assert info.policy_backend == "onnx", info.policy_backend_reason
            # the eval refuses a mode the server does not serve, before the episode
            with pytest.raises(ValueError, match="--prefix-mode inpaint"):
                run_async_policy_rollout(env, client, 0, "train", execution="inpaint")
            result, stats = run_async_policy_rollout(
                env, client, seed=0, split="train", real_time_factor=1.0,
                execution="rtc", max_steps=60,
            )  # fmt: skip
        finally:
            client.close()
    assert result.steps == 60 or result.ended_early  # the episode completed
    assert result.chunks >= 2, (result, stats)
    assert min(stats.latency_ms) >= DELAY_MS  # measured frame -> chunk includes the delay
    assert stats.committed_steps and min(stats.committed_steps) >= 1
    assert sum(stats.prefix_steps) > 0, stats  # the server froze steps to the prefix
    assert stats.server_prefix_mode == "rtc" and stats.inject_delay_ms == DELAY_MS
    assert len(stats.delay_estimate_ms) == len(stats.committed_steps)
    line = stats.summary()
    assert line["execution"] == "rtc" and line["latency_ms_p50"] >= DELAY_MS
    assert line["prefix_steps_total"] > 0

    # the command line: the per-episode log line and the table record the same
    out = tmp_path / "rtc-report"
    argv = ["eval", "--task", "insert_pencil", "--connect", f"tcp/127.0.0.1:{port}",
            "--robot-id", "sim-rtc-cli", "--episodes", "1", "--max-steps", "40",
            "--mode", "async", "--execution", "rtc", "--gif-episodes", "0",
            "--out", str(out)]  # fmt: skip
    capsys.readouterr()
    assert cli.main(argv) == 0
    episode = json.loads(capsys.readouterr().out.splitlines()[0])
    assert episode["mode"] == "async" and episode["execution"] == "rtc"
    assert episode["latency_ms_p50"] >= DELAY_MS and episode["prefix_steps_total"] > 0
    table = json.loads((out / "success.json").read_text())
    a = table["async"]
    assert table["execution"] == "rtc" and a["execution"] == "rtc"
    assert a["inject_delay_ms"] == DELAY_MS and a["latency_ms_median"] >= DELAY_MS
    assert a["prefixes_sent"] >= 1 and a["prefix_steps_total"] > 0
    md = (out / "success.md").read_text()
    assert "Asynchronous (rtc)" in md and f"+{DELAY_MS:g} ms" in md
    # sync has no prefix to commit: refused before connecting
    sync = ["eval", "--task", "insert_pencil", "--connect", f"tcp/127.0.0.1:{port}",
            "--episodes", "1", "--execution", "rtc"]  # fmt: skip
    with pytest.raises(SystemExit, match="async only"):
        cli.main(sync)
