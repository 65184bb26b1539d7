"""The sampler honours a committed prefix (real-time chunking, protocol 1.2).

A small DiffusionPolicy of the real architecture (ConditionalUnet1D, DP3 encoder) is trained
briefly on smooth random trajectories, so that its chunks have a typical step-to-step change
to compare the seam with. ``inpaint`` reproduces the frozen steps exactly (after
unnormalisation, to float tolerance); ``rtc`` within the tolerance measured here: over 10
trajectories of amplitude 0.15..0.3 the largest frozen-step error is median 0.093, max 0.164
(unconditioned: median 0.68), asserted at 0.15 / 0.3. Both are continuous at the seam: the
first step after the prefix is within (median / max) 1.0 / 1.22 (inpaint) and 0.29 / 0.42
(rtc) typical step-to-step changes of the prefix's last action. Without a prefix, sampling
is bit-identical to before.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_protocols.messages import CommittedPrefix
from gendp_server.policy import load_checkpoint
from gendp_server.policy.config import preset_config
from gendp_server.policy.diffusion import DiffusionPolicy, PrefixGuide
from gendp_server.policy.normalizer import LinearNormalizer
from gendp_server.policy.prefix import PrefixConditioning, align_prefix, decay_weights
from gendp_server.policy.testing import create_random_checkpoint

pytestmark = pytest.mark.timeout(600)

D = 7
T0 = 1_000_000_000


def _smooth(b: int, horizon: int, g: torch.Generator) -> torch.Tensor:
    """(b, horizon, D) sinusoids, amplitude 0.3..0.6, in data units (normalizer: [-2, 2])."""
    j = torch.arange(horizon, dtype=torch.float32)[None, :, None]
    amp = 0.3 + 0.3 * torch.rand(b, 1, D, generator=g)
    w = 0.15 + 0.25 * torch.rand(b, 1, D, generator=g)
    ph = 6.3 * torch.rand(b, 1, D, generator=g)
    off = 0.2 * (torch.rand(b, 1, D, generator=g) - 0.5)
    return amp * torch.sin(w * j + ph) + off


@pytest.fixture(scope="module")
def trained() -> DiffusionPolicy:
    cfg = preset_config(
        "tiny",
        action_space="joint_pos",
        action_dim=D,
        num_points=16,
        num_fields=0,
        denoiser={"down_dims": [16, 32], "step_embed_dim": 16},
    )
    torch.manual_seed(0)
    # a normalizer that is not the identity, so the prefix must be normalized
    model = DiffusionPolicy(cfg, LinearNormalizer(-0.5 * np.ones(D), 0.5 * np.ones(D)))
    opt = torch.optim.AdamW(model.parameters(), 3e-3)
    g = torch.Generator().manual_seed(0)
    pts = torch.zeros(32, 2, 16, 3)
    for _ in range(300):
        loss = model.compute_loss(pts, _smooth(32, cfg.horizon, g) * 0.5, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def _guide(mode: str, p) -> PrefixGuide:
    return PrefixGuide(
        mode,  # type: ignore[arg-type]
        torch.from_numpy(p.actions)[None],
        torch.from_numpy(p.weights)[None],
        torch.from_numpy(p.frozen)[None],
    )


def test_alignment_puts_the_prefix_on_the_chunk_grid() -> None:
    acts = np.arange(6, dtype=np.float32)[:, None] * np.ones((1, D), np.float32)
    # prefix starts 30 ms after the chunk's first action, on a 0.1 s grid like the chunk
    p = CommittedPrefix(actions=acts, start_time_ns=T0 + 30_000_000, dt=0.1, committed_steps=3)
    t = align_prefix(p, T0, 0.1, 16, first_index=1)
    assert t is not None
    # horizon step j is at T0 + (j - 1) * 0.1 s: steps 2, 3 (0.13..0.23 s) lie in the
    # committed span [0.03, 0.23] s; step 4..6 in the plan's tail, decaying
    assert t.frozen.nonzero()[0].tolist() == [2, 3]
    np.testing.assert_allclose(t.actions[2:4, 0], [0.7, 1.7], atol=1e-5)  # interpolated
    assert t.weights[2] == t.weights[3] == 1.0
    assert 1 > t.weights[4] > t.weights[5] > t.weights[6] > 0 and t.weights[7:].sum() == 0
    limited = align_prefix(p, T0, 0.1, 16, first_index=1, decay_steps=1)
    assert limited is not None and limited.weights[4] > 0 and limited.weights[5:].sum() == 0
    far = p.model_copy(update={"start_time_ns": T0 + 10**10})
    assert align_prefix(far, T0, 0.1, 16, first_index=1) is None
    w = decay_weights(4)
    assert np.all(np.diff(w) < 0) and w[0] < 1 and w[-1] > 0


def _trial(model: DiffusionPolicy, mode: str, seed: int):
    cfg = model.config
    traj = (_smooth(1, cfg.horizon, torch.Generator().manual_seed(100 + seed))[0] * 0.5).numpy()
    # the robot executes traj[1:4] (committed) and would go on with traj[4:9]
    cp = CommittedPrefix(actions=traj[1:9], start_time_ns=T0, dt=cfg.dt, committed_steps=3)
    p = align_prefix(cp, T0, cfg.dt, cfg.horizon, first_index=1)
    assert p is not None and p.frozen.nonzero()[0].tolist() == [1, 2, 3]
    pts = torch.zeros(1, 2, 16, 3)
    guide = None if mode == "none" else _guide(mode, p)
    a = model.predict_actions(pts, torch.Generator().manual_seed(seed), guide)[0].numpy()
    err = np.abs(a[p.frozen] - traj[1:4]).max()
    seam = np.abs(a[4] - traj[3]).mean() / np.abs(np.diff(a, axis=0)).mean()
    return err, seam


def test_inpaint_reproduces_the_prefix_exactly(trained: DiffusionPolicy) -> None:
    for seed in range(10):
        err, seam = _trial(trained, "inpaint", seed)
        assert err < 1e-5, err
        assert seam < 1.6, seam  # the step after the prefix: about one typical step away


def test_rtc_reproduces_the_prefix_within_tolerance(trained: DiffusionPolicy) -> None:
    errs, seams, free = [], [], []
    for seed in range(10):
        err, seam = _trial(trained, "rtc", seed)
        errs.append(err)
        seams.append(seam)
        free.append(_trial(trained, "none", seed)[0])
    # measured on this model: median 0.093, max 0.164 (unconditioned: median 0.68)
    assert np.median(errs) < 0.15 and max(errs) < 0.3, errs
    assert np.median(errs) < 0.3 * np.median(free), (errs, free)
    assert np.median(seams) < 0.6 and max(seams) < 1.0, seams


def test_no_prefix_samples_exactly_as_before(trained: DiffusionPolicy) -> None:
    pts = torch.zeros(2, 2, 16, 3)
    a = trained.predict_actions(pts, torch.Generator().manual_seed(3))
    b = trained.predict_actions(
        pts, torch.Generator().manual_seed(3), PrefixGuide("none", *(torch.zeros(1),) * 3)
    )
    assert torch.equal(a, b)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_loaded_policy_honours_prefixes_per_robot(
    tmp_path: Path, prediction_type: str, backend: str
) -> None:
    """A checkpoint (random weights) through ``LoadedPolicy.predict``: robot 0 sends a
    prefix, robot 1 none; inpaint freezes robot 0's steps exactly and leaves robot 1's chunk
    as it is without prefixes; rtc (the exact VJP: torch autograd, or ONNX Runtime running
    the exported backward graph) runs and pulls robot 0 toward its prefix."""
    d = create_random_checkpoint(
        tmp_path / "ck", num_points=40, noise={"prediction_type": prediction_type}
    )
    x = torch.rand(2, 2, 40, 5) * 0.2
    base = load_checkpoint(d, num_inference_steps=6, backend=backend)
    h, dim = base.horizon, base.action_dim
    ref = base.predict(x, generator=torch.Generator().manual_seed(0))
    target = (0.05 * np.sin(np.arange(6)[:, None] + np.arange(dim)[None])).astype(np.float32)
    cp = CommittedPrefix(actions=target, start_time_ns=T0, dt=base.dt, committed_steps=4)
    p = align_prefix(cp, T0, base.dt, h, base.obs_horizon - 1)
    assert p is not None and p.frozen_steps == 4
    for mode in ("inpaint", "rtc"):
        pol = load_checkpoint(
            d, num_inference_steps=6, backend=backend, prefix=PrefixConditioning(mode=mode)
        )
        out = pol.predict(x, generator=torch.Generator().manual_seed(0), prefixes=[p, None])
        got = out[0, p.frozen]
        if mode == "inpaint":
            np.testing.assert_allclose(got, target[:4], atol=1e-5)
            np.testing.assert_allclose(out[1], ref[1], atol=1e-4)  # robot 1 untouched
        else:
            assert np.isfinite(out).all()
            assert np.abs(got - target[:4]).mean() < np.abs(ref[0, p.frozen] - target[:4]).mean()
    off = load_checkpoint(
        d, num_inference_steps=6, backend=backend, prefix=PrefixConditioning("none")
    )
    np.testing.assert_array_equal(
        off.predict(x, generator=torch.Generator().manual_seed(0), prefixes=[p, None]), ref
    )
