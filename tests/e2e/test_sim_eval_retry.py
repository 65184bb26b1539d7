"""A ``stale`` reply does not end a closed-loop episode at once: the rollout asks again
with a fresh observation, a bounded number of times (issue 16 item 9)."""

from __future__ import annotations

import numpy as np
import pytest
from gendp_client.policy_client import PolicyClient, ServerError
from gendp_client.session import loopback, open_session
from gendp_sim.env import SimEnv
from gendp_sim.rollout import INFER_RETRIES, run_policy_rollout

from tests.e2e.server_fixture import make_checkpoint, server_factory  # noqa: F401

pytestmark = pytest.mark.timeout(300)


def test_stale_replies_are_retried_a_bounded_number_of_times(tmp_path, port, server_factory):  # noqa: F811
    lo = np.concatenate([[-0.16, -0.06, 0.14], np.zeros(6) - 1, [0.0]])
    hi = np.concatenate([[-0.08, 0.02, 0.22], np.zeros(6) + 1, [1.0]])
    ckpt = make_checkpoint(
        tmp_path / "ckpt", action_space="ee_pose", action_dim=10, action_limits=(lo, hi)
    )
    # every observation is older than 1 µs when it arrives: always stale
    server_factory(ckpt, port, env={"GENDP_SERVER_MAX_OBS_AGE_S": "0.000001"})
    env = SimEnv("insert_pencil", width=160, height=120, robot_id="sim-retry")
    with open_session(loopback(port)) as session:
        client = PolicyClient(session, "sim-retry", accept_action_spaces=["ee_pose"])
        try:
            client.connect(timeout_s=30)
            before = client.refresh_info().counters.get("frames_dropped_stale", 0)
            with pytest.raises(ServerError) as e:
                run_policy_rollout(env, client, seed=0, split="train", max_steps=20)
            after = client.refresh_info().counters.get("frames_dropped_stale", 0)
        finally:
            client.close()
    assert e.value.error.code == "stale"
    # the history frame published first is stale too; then 1 request + INFER_RETRIES
    assert after - before == 1 + 1 + INFER_RETRIES
