"""Encoders, U-Net, normalizer and sampling: shapes, sizes, and the geometry of grouping."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gendp_server.policy import DiffusionPolicy, LinearNormalizer, PolicyConfig, preset_config
from gendp_server.policy.config import PointNet2EncoderConfig
from gendp_server.policy.pointnet2 import (
    PointNet2Encoder,
    ball_query,
    farthest_point_sample,
)
from gendp_server.policy.unet import ConditionalUnet1D


def test_ball_query_matches_brute_force() -> None:
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 200, 3, generator=g) * 0.3
    centres = xyz[:, :10]
    idx = ball_query(xyz, centres, radius=0.06, num_samples=8)
    assert idx.shape == (2, 10, 8)
    for b in range(2):
        for s in range(10):
            d = (xyz[b] - centres[b, s]).norm(dim=-1)
            inside = torch.nonzero(d <= 0.06).flatten().tolist()
            want = inside[:8] + [inside[0]] * max(0, 8 - len(inside))
            assert idx[b, s].tolist() == want


def test_farthest_point_sample_spreads_points() -> None:
    g = torch.Generator().manual_seed(1)
    cluster = torch.randn(1, 500, 3, generator=g) * 0.01
    far = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]])
    xyz = torch.cat([cluster, far], dim=1)
    idx = farthest_point_sample(xyz, 4)[0].tolist()
    assert len(set(idx)) == 4 and set(idx[1:]) == {500, 501, 502}


def test_pointnet2_gendp_sizes() -> None:
    enc = PointNet2Encoder(3 + 2, PointNet2EncoderConfig())
    assert enc.out_dim == 256
    convs = [m for m in enc.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [64, 64, 128, 128, 128, 256, 256, 512, 1024]
    assert convs[0].in_channels == 3 + 2 and convs[3].in_channels == 3 + 128
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in enc.modules())
    out = enc.eval()(torch.rand(2, 600, 5) * 0.2)
    assert out.shape == (2, 256) and torch.isfinite(out).all()


@pytest.mark.parametrize(("dims", "millions"), [([128, 256, 384], 13), ([256, 512, 1024], 67)])
def test_unet_sizes_and_shapes(dims: list[int], millions: float) -> None:
    net = ConditionalUnet1D(input_dim=14, global_cond_dim=256, down_dims=dims)
    n = sum(p.numel() for p in net.parameters()) / 1e6
    assert abs(n - millions) / millions < 0.1, n
    out = net(torch.rand(3, 16, 14), torch.tensor([1, 5, 99]), torch.rand(3, 256))
    assert out.shape == (3, 16, 14)


def test_normalizer_limits_and_constant_dims() -> None:
    data = np.stack([np.linspace(-2, 4, 50), np.full(50, 3.0), np.linspace(0, 1, 50)], axis=1)
    norm = LinearNormalizer.fit(data)
    x = torch.from_numpy(data).float()
    y = norm.normalize(x)
    assert torch.allclose(y[:, 0].min(), torch.tensor(-1.0)) and torch.allclose(
        y[:, 0].max(), torch.tensor(1.0)
    )
    assert torch.all(y[:, 1] == 0)
    assert torch.allclose(norm.unnormalize(y), x, atol=1e-5)
    back = LinearNormalizer.from_dict(norm.to_dict())
    assert torch.equal(back.normalize(x), y)


def test_config_errors_name_the_setting() -> None:
    with pytest.raises(ValueError, match="horizon=10 must be divisible by 4"):
        preset_config("tiny", horizon=10, n_action_steps=4)
    with pytest.raises(ValueError, match="unknown 'huge'"):
        preset_config("huge")
    with pytest.raises(ValueError, match="n_groups"):
        preset_config("tiny", denoiser={"down_dims": [30, 60, 60]})
    assert isinstance(preset_config("gendp").encoder, PointNet2EncoderConfig)
    assert PolicyConfig.model_validate(preset_config("small").model_dump()) == preset_config(
        "small"
    )


def test_ddpm_and_ddim_sampling_shapes() -> None:
    for sched in ("ddim", "ddpm"):
        cfg = preset_config(
            "tiny", num_points=16, noise={"inference_scheduler": sched, "num_inference_steps": 5}
        )
        pol = DiffusionPolicy(cfg).eval()
        out = pol.predict_actions(torch.rand(2, 2, 16, 5), torch.Generator().manual_seed(0))
        assert out.shape == (2, 16, 20) and out.abs().max() <= 1.0 + 1e-5
