"""A simulated episode runs closed loop over zenoh against a real server subprocess.

The server serves a random-weight tiny checkpoint for the sim's 4 cameras at 160x120
whose ee-pose normalizer spans a small box of top-down poses above the table, so every
chunk it sends is a reachable target: the arm must end up inside that box.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_sim import cli
from gendp_sim.env import SimEnv
from gendp_sim.rollout import run_policy_rollout
from gendp_sim.scene import CONTROL_DT

from tests.e2e.server_fixture import make_checkpoint, server_factory  # noqa: F401

pytestmark = pytest.mark.timeout(300)

BOX_LO = np.array([-0.16, -0.06, 0.14])
BOX_HI = np.array([-0.08, 0.02, 0.22])
TOP_DOWN_6D = np.array([0.0, 0.0, -1.0, 0.0, 1.0, 0.0])


def test_sim_episode_against_server(tmp_path: Path, port: int, server_factory) -> None:  # noqa: F811
    lo = np.concatenate([BOX_LO, TOP_DOWN_6D - 0.02, [0.0]])
    hi = np.concatenate([BOX_HI, TOP_DOWN_6D + 0.02, [1.0]])
    ckpt = make_checkpoint(
        tmp_path / "ckpt", action_space="ee_pose", action_dim=10, action_limits=(lo, hi)
    )
    server_factory(ckpt, port)
    env = SimEnv("insert_pencil", width=160, height=120, robot_id="sim-e2e")
    with open_session(loopback(port)) as session:
        client = PolicyClient(session, "sim-e2e", accept_action_spaces=["ee_pose"])
        try:
            info = client.connect(timeout_s=30)
            assert info.action_space == "ee_pose" and info.action_dim == 10
            before = client.refresh_info().counters
            result = run_policy_rollout(env, client, seed=0, split="train", max_steps=40)
            after = client.refresh_info().counters
            ee = env.cell.arms[0].ee_pose()
            # overlapping chunks (a request every 6 control steps) averaged on the
            # simulated clock: still no held step after the pre-roll
            overlap = run_policy_rollout(
                env, client, 1, "train", "ensemble", max_steps=26, replan_steps=6
            )
            with pytest.raises(ValueError, match="replan_steps"):
                run_policy_rollout(env, client, 1, "train", max_steps=4, replan_steps=100)
        finally:
            client.close()
    # the history observation before each request is kept, not answered: one chunk (and
    # one forward) per request, none streamed, about two frames per chunk received
    grew = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    answered = grew.get("chunks_published_request", 0)  # a timed-out request may be answered late
    assert result.chunks <= answered <= result.chunks + result.infer_retries, grew
    assert grew.get("chunks_published_stream", 0) == 0, grew
    assert grew["frames_received"] >= 2 * result.chunks, grew
    assert result.steps == 40 and not result.ended_early  # runs to its step limit
    assert not result.success and result.steps_to_success is None
    assert result.chunks >= 2
    # no held step (the pre-roll before the first request is not counted): each chunk is
    # executed to its last action and the next one is asked for then
    assert result.holds == 0, result
    assert result.chunks == 1 + (40 - 2 - 1) // int(
        (info.action_horizon - 1) * info.dt / CONTROL_DT
    )
    assert overlap.chunks == 4 and overlap.holds == 0, overlap
    assert np.all(ee[:3, 3] > BOX_LO - 0.03) and np.all(ee[:3, 3] < BOX_HI + 0.03), ee[:3, 3]
    assert ee[2, 0] < -0.9  # pointing down like the policy's poses

    # the command line does the same and writes the report
    out = tmp_path / "report"
    argv = ["run", "--task", "insert_pencil", "--connect", f"tcp/127.0.0.1:{port}"]
    argv += ["--robot-id", "sim-cli", "--max-steps", "12", "--out", str(out)]
    assert cli.main(argv) == 0
    table = json.loads((out / "success.json").read_text())
    assert table["task"] == "insert_pencil" and table["episodes"] == 1
    assert table["check"].startswith("strict") and table["success"]["n"] == 1
    assert set(table["milestones"]) == set(env.task.milestones)
    assert (out / "rollouts.gif").stat().st_size > 0
    md = (out / "success.md").read_text()
    assert "| strict | 1 | 0 | 0% | 0-79% |" in md and "| gendp_criterion | 1 |" in md


def test_async_episode_runs_on_while_the_server_infers(
    tmp_path: Path,
    port: int,
    server_factory,  # noqa: F811
) -> None:
    """Asynchronous eval against a real server: the sim does not wait (its first steps
    hold, no chunk yet), frames are rendered only when due, chunks go through the
    ActionScheduler on the simulated clock and steer the arm into the policy's box; the request
    cadence (ChunkRequests) renders and sends only the frames it needs."""
    from gendp_sim.rollout import run_async_policy_rollout
    from gendp_sim.scene import CONTROL_DT

    lo = np.concatenate([BOX_LO, TOP_DOWN_6D - 0.02, [0.0]])
    hi = np.concatenate([BOX_HI, TOP_DOWN_6D + 0.02, [1.0]])
    ckpt = make_checkpoint(
        tmp_path / "ckpt", action_space="ee_pose", action_dim=10, action_limits=(lo, hi)
    )
    # below real time the frames carry simulated time, which falls behind the server's clock
    server_factory(ckpt, port, extra_args=["--max-obs-age-s", "1e6"])
    env = SimEnv("insert_pencil", width=160, height=120, robot_id="sim-async")
    with open_session(loopback(port)) as session:
        client = PolicyClient(session, "sim-async", accept_action_spaces=["ee_pose"])
        published: list[tuple[int, bool]] = []
        publish = client.publish

        def recording(obs, **kw):
            published.append((obs.capture_time_ns, bool(kw.get("history_only"))))
            return publish(obs, **kw)

        client.publish = recording
        try:
            info = client.connect(timeout_s=30)
            wall0 = time.time_ns()
            result, stats = run_async_policy_rollout(
                env, client, seed=0, split="train", real_time_factor=0.5, max_steps=60
            )
        finally:
            client.close()
    obs_steps = max(1, round(info.obs_interval_s / CONTROL_DT))
    # each history frame and the request after it are the policy's obs_interval_s apart on
    # the stamps the server sees (simulated time: at RTF 0.5 wall stamps would be twice
    # that, and the server's history window would drop the older frame)
    pairs = [(a, b) for (a, ha), (b, hb) in zip(published, published[1:]) if ha and not hb]
    assert pairs, published
    for a, b in pairs:
        assert b - a == round(obs_steps * CONTROL_DT * 1e9), (a, b)
    assert wall0 <= published[0][0] <= time.time_ns()  # on the host's epoch, behind it
    assert result.steps == 60 and not result.ended_early
    uses = stats.frame_uses  # the request cadence decided on each due frame, one per interval
    assert sum(uses.values()) == -(-60 // obs_steps)
    assert stats.observations == uses.get("request", 0) + uses.get("history", 0)
    assert uses.get("skip", 0) > 0  # a chunk plans ahead: not every frame is rendered or asked
    assert result.holds >= 1  # step 0 ran before any chunk could arrive
    assert result.chunks >= 2 and result.holds < result.steps
    assert len(stats.latency_ms) == result.chunks and min(stats.latency_ms) > 0
    assert 0 < stats.sustained_rtf <= 0.5 * 1.2  # paced by the wall clock, never faster
    ee = env.cell.arms[0].ee_pose()
    assert np.all(ee[:3, 3] > BOX_LO - 0.03) and np.all(ee[:3, 3] < BOX_HI + 0.03), ee[:3, 3]

    out = tmp_path / "async-report"
    argv = ["eval", "--task", "insert_pencil", "--connect", f"tcp/127.0.0.1:{port}",
            "--robot-id", "sim-async-cli", "--episodes", "1", "--max-steps", "40",
            "--mode", "async", "--real-time-factor", "0.25", "--out", str(out)]  # fmt: skip
    # RTF 0.25: 40 steps last 6.4 s of wall time, room for a chunk on a loaded box (at
    # RTF 1, 20 steps (0.8 s) once ended before the first chunk with the load near 11)
    assert cli.main(argv) == 0
    table = json.loads((out / "success.json").read_text())
    assert table["mode"] == "async" and table["async"]["real_time_factor"] == 0.25
    assert table["async"]["chunks"] >= 1 and table["async"]["latency_ms_median"] > 0
    assert "Asynchronous (latest): real-time factor 0.25" in (out / "success.md").read_text()
