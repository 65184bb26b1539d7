"""The robot bridge's observation spacing against the server's policy (found by the dress
rehearsal: a checkpoint trained at 25 Hz got no chunk through ``gendp-robot run``)."""

from __future__ import annotations

import pytest
from gendp_client.scheduling import ActionScheduler, ChunkRequests
from gendp_protocols.messages import ServerInfo
from gendp_robot.runner import observation_interval_s


def _info(obs_interval_s: float, obs_horizon: int) -> ServerInfo:
    return ServerInfo(
        server_id="s", state="ready", action_space="joint_pos", action_dim=7, action_horizon=16,
        dt=obs_interval_s, obs_interval_s=obs_interval_s, obs_horizon=obs_horizon,
    )  # fmt: skip


def _uses(info: ServerInfo, interval_s: float, frames: int = 20) -> list[str]:
    requests = ChunkRequests.for_server(info)
    scheduler = ActionScheduler.for_server(info)
    step = round(interval_s * 1e9)
    return [requests.use(10**12 + k * step, scheduler, 0.05) for k in range(frames)]


@pytest.mark.parametrize("server_s", [0.04, 0.08, 0.1, 0.2])
def test_a_policy_with_history_gets_frames_at_its_own_interval(server_s: float) -> None:
    info = _info(server_s, obs_horizon=2)
    interval = observation_interval_s(0.1, info)
    assert interval == pytest.approx(server_s)
    assert "request" in _uses(info, interval)  # a chunk is asked for


def test_frames_further_apart_than_the_history_never_make_a_request() -> None:
    """What the bridge did before: frames every control.obs_interval_s (0.1 s) for a policy
    whose history frame is 0.04 s old: every frame went as history, no request."""
    info = _info(0.04, obs_horizon=2)
    assert set(_uses(info, 0.1)) == {"history"}


def test_without_history_the_config_may_space_frames_further() -> None:
    info = _info(0.04, obs_horizon=1)
    assert observation_interval_s(0.1, info) == pytest.approx(0.1)
    assert observation_interval_s(0.02, info) == pytest.approx(0.04)
    assert "request" in _uses(info, 0.1)
