"""Per-request sampling noise: a chunk's noise is seeded by the robot, episode and frame it
answers (``sampler_noise = per_request``, the default), so the same episode replayed gets
the same chunks whatever else the server served in between or batched beside it.

The policy-level tests use a random-weight checkpoint through ``LoadedPolicy.predict``;
the served one a real server in this process over zenoh loopback (peer mode, multicast
scouting off, tcp/127.0.0.1 on a free port) with a second robot in between.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_protocols.messages import CommittedPrefix
from gendp_server import cli
from gendp_server.policy import load_checkpoint
from gendp_server.policy.loaded import noise_seed
from gendp_server.policy.prefix import PrefixConditioning, align_prefix
from gendp_server.policy.testing import create_random_checkpoint
from gendp_server.service.server import build_service

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint
from tests.service.test_frame_path import _settings

pytestmark = pytest.mark.timeout(300)


def test_noise_seed_is_stable_and_keyed() -> None:
    assert 0 <= noise_seed(0, "r/ep0/3") < 2**63
    seeds = {noise_seed(s, k) for s in (0, 1) for k in ("r/ep0/3", "r/ep0/4", "q/ep0/3")}
    assert len(seeds) == 6
    # fixed value: the seed must not change between processes or releases unnoticed
    assert noise_seed(0, "robot/ep/0") == 2867409372891232255


@pytest.mark.parametrize("scheduler", ["ddim", "ddpm"])
@pytest.mark.parametrize("mode", ["none", "inpaint"])
def test_a_rows_noise_depends_on_its_key_alone(tmp_path: Path, mode: str, scheduler: str) -> None:
    """DDIM draws noise once; DDPM (and inpaint) at every step, through diffusers' step
    with one generator per row."""
    d = create_random_checkpoint(
        tmp_path / "ck", num_points=40, noise={"inference_scheduler": scheduler}
    )
    pol = load_checkpoint(d, num_inference_steps=4, prefix=PrefixConditioning(mode=mode))
    x = torch.rand(3, pol.obs_horizon, 40, 5) * 0.2
    prefixes = None
    if mode == "inpaint":
        t0 = 10**18
        target = np.full((4, pol.action_dim), 0.02, np.float32)
        cp = CommittedPrefix(actions=target, start_time_ns=t0, dt=pol.dt, committed_steps=2)
        p = align_prefix(cp, t0, pol.dt, pol.horizon, pol.obs_horizon - 1)
        prefixes = [p, None, p]
    keys = ["a/ep/0", "b/ep/0", "c/ep/5"]
    batch = pol.predict(x, prefixes=prefixes, noise_keys=keys)
    # other requests first, then each row alone: the same chunk
    pol.predict(x[:2], noise_keys=["z/ep/1", "y/ep/2"])
    for i in (2, 0, 1):
        alone = pol.predict(
            x[i : i + 1],
            prefixes=None if prefixes is None else [prefixes[i]],
            noise_keys=[keys[i]],
        )
        np.testing.assert_allclose(alone[0], batch[i], atol=1e-5)
    # another frame of the same robot gets other noise
    other = pol.predict(x[:1], prefixes=None if prefixes is None else prefixes[:1],
                        noise_keys=["a/ep/1"])  # fmt: skip
    assert np.abs(other[0] - batch[0]).max() > 1e-3
    # shared noise: keys are ignored and the chunk depends on what was drawn before
    shared = load_checkpoint(d, num_inference_steps=4, noise="shared")
    s1 = shared.predict(x[:1], noise_keys=keys[:1])
    s2 = shared.predict(x[:1], noise_keys=keys[:1])
    assert np.abs(s1 - s2).max() > 1e-3
    with pytest.raises(ValueError, match="noise_keys: 2 for a batch of 3"):
        pol.predict(x, noise_keys=keys[:2])


def _episode(client: PolicyClient, robot: str, episode: str, n: int) -> list[np.ndarray]:
    src = FrameSource(robot, episode_id=episode)
    t0 = time.time_ns()
    out = []
    for k in range(n):
        chunk = client.infer(src.next(t0 + k * 100_000_000), timeout_s=60)
        out.append(np.asarray(chunk.actions))
    return out


@pytest.mark.parametrize("noise", ["per_request", "shared"])
def test_a_replayed_episode_gets_the_same_chunks_over_zenoh(tmp_path: Path, noise: str) -> None:
    checkpoint = make_checkpoint(tmp_path)
    port = free_port()
    settings = _settings(checkpoint, port).model_copy(update={"sampler_noise": noise})
    server = build_service(settings)
    server.start()
    try:
        with open_session(loopback(port)) as session:
            robot = PolicyClient(session, "robot-r")
            other = PolicyClient(session, "robot-q")
            robot.wait_ready(60)
            first = _episode(robot, "robot-r", "ep-1", 3)
            _episode(other, "robot-q", "ep-9", 2)  # another robot draws noise meanwhile
            _episode(robot, "robot-r", "ep-2", 1)
            again = _episode(robot, "robot-r", "ep-1", 3)
            robot.close()
            other.close()
    finally:
        server.stop()
    diffs = [float(np.abs(a - b).max()) for a, b in zip(first, again)]
    if noise == "per_request":
        assert max(diffs) < 1e-4, diffs
    else:
        assert min(diffs) > 1e-4, diffs


def test_sampler_flags_reach_the_settings(tmp_path: Path) -> None:
    args = cli._parser().parse_args(
        ["serve", "--checkpoint", str(tmp_path), "--sampler-noise", "shared", "--sampler-seed", "7"]
    )
    st = cli._settings(args, need_checkpoint=True)
    assert (st.sampler_noise, st.sampler_seed) == ("shared", 7)
    default = cli._settings(
        cli._parser().parse_args(["serve", "--checkpoint", str(tmp_path)]), True
    )
    assert (default.sampler_noise, default.sampler_seed) == ("per_request", 0)
