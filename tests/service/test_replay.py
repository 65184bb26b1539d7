"""The replay pipeline (``scripts/replay_through_bridges.py``): a real server in this process
on zenoh loopback answers each observation with the stored actions from the step its
capture time is at, counted from its episode's first observation; the k-th episode replays
the k-th stored one; past the end the last action holds."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
from gendp_server.service.config import ServerSettings
from gendp_server.service.replay import ReplayPipeline, replay_spec
from gendp_server.service.server import build_service

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint

pytestmark = pytest.mark.timeout(300)


def _ramp(spec, steps: int, offset: float) -> np.ndarray:
    """Action k of every dimension is offset + k: a chunk says which steps it holds."""
    return (offset + np.arange(steps, dtype=np.float32))[:, None].repeat(spec.action_dim, 1)


def test_chunks_hold_the_stored_steps_of_their_capture_time(tmp_path: Path) -> None:
    ckpt = make_checkpoint(tmp_path / "ckpt")
    spec = replay_spec(CheckpointPipeline.load(ckpt, "cpu").spec, "demos.zarr")
    assert spec.policy_name == "replay of demos.zarr"
    steps = 30
    pipeline = ReplayPipeline(spec, [_ramp(spec, steps, 0.0), _ramp(spec, steps, 1000.0)])
    port = free_port()
    settings = ServerSettings(
        checkpoint=ckpt, server_id="replay", device="cpu", zenoh=loopback(port, listen=True),
        grpc_port=None, metrics_port=None, warmup_iterations=1, max_obs_age_s=60.0,
    )  # fmt: skip
    server = build_service(settings, pipeline)
    server.start()
    dt_ns = round(spec.dt * 1e9)
    s = spec.obs_horizon - 1
    try:
        with open_session(loopback(port)) as session:
            client = PolicyClient(session, "robot-r")
            client.wait_ready(60)
            for episode, offset in (("first", 0.0), ("second", 1000.0)):
                src = FrameSource("robot-r", episode_id=episode)
                # every frame in the past, the episode's first at t0
                t0 = time.time_ns() - (steps + 20) * dt_ns
                for k in (0, 5, steps + 10):  # the start, a later step, past the end
                    for i in range(max(0, k - s), k):  # the history the policy reads
                        client.publish(src.next(t0 + i * dt_ns), history_only=True)
                    obs = src.next(t0 + k * dt_ns)
                    chunk = client.infer(obs, timeout_s=60)
                    want = offset + np.minimum(k + np.arange(len(chunk.actions)), steps - 1)
                    np.testing.assert_allclose(chunk.actions[:, 0], want)
                    assert chunk.start_time_ns == obs.capture_time_ns + server.worker.offset_ns
            client.close()
        assert pipeline.assigned == {"first": 0, "second": 1}
    finally:
        server.stop()


def test_a_store_of_another_step_or_shape_is_refused(tmp_path: Path) -> None:
    ckpt = make_checkpoint(tmp_path / "ckpt")
    spec = CheckpointPipeline.load(ckpt, "cpu").spec
    with pytest.raises(ValueError, match="expected"):
        ReplayPipeline(spec, [np.zeros((5, spec.action_dim + 1), np.float32)])
    with pytest.raises(ValueError, match="nothing to replay"):
        ReplayPipeline(spec, [])
