"""`DiffusionPolicy`: point-cloud encoder + ConditionalUnet1D + diffusers noise schedulers."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from gendp_server.policy.config import DP3EncoderConfig, PolicyConfig
from gendp_server.policy.normalizer import LinearNormalizer
from gendp_server.policy.pointnet import DP3PointNet
from gendp_server.policy.pointnet2 import PointNet2Encoder
from gendp_server.policy.unet import ConditionalUnet1D


def build_encoder(config: PolicyConfig) -> nn.Module:
    """The point encoder named by ``config.encoder`` (``(B, K, 3+M) -> (B, F)``)."""
    enc = config.encoder
    if isinstance(enc, DP3EncoderConfig):
        return DP3PointNet(config.in_channels, enc.hidden_dims, enc.out_dim)
    return PointNet2Encoder(config.in_channels, enc)


def make_train_scheduler(config: PolicyConfig) -> DDPMScheduler:
    n = config.noise
    return DDPMScheduler(
        num_train_timesteps=n.num_train_timesteps,
        beta_start=n.beta_start,
        beta_end=n.beta_end,
        beta_schedule=n.beta_schedule,
        variance_type="fixed_small",
        clip_sample=n.clip_sample,
        prediction_type=n.prediction_type,
    )


def make_inference_scheduler(config: PolicyConfig) -> DDPMScheduler | DDIMScheduler:
    n = config.noise
    kwargs = dict(
        num_train_timesteps=n.num_train_timesteps,
        beta_start=n.beta_start,
        beta_end=n.beta_end,
        beta_schedule=n.beta_schedule,
        clip_sample=n.clip_sample,
        prediction_type=n.prediction_type,
    )
    if n.inference_scheduler == "ddim":
        return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **kwargs)
    return DDPMScheduler(variance_type="fixed_small", **kwargs)


class DiffusionPolicy(nn.Module):
    """Denoises a normalized action chunk conditioned on ``obs_horizon`` point clouds.

    ``point_inputs`` are ``(B, To, K, 3+M)``; actions are ``(B, H, D)``. The normalizer
    maps data-unit actions to [-1, 1]; `predict_actions` returns data units.
    """

    def __init__(self, config: PolicyConfig, normalizer: LinearNormalizer | None = None) -> None:
        super().__init__()
        self.config = config
        self.encoder = build_encoder(config)
        self.denoiser = ConditionalUnet1D(
            input_dim=config.action_dim,
            global_cond_dim=self.encoder.out_dim * config.obs_horizon,
            step_embed_dim=config.denoiser.step_embed_dim,
            down_dims=config.denoiser.down_dims,
            kernel_size=config.denoiser.kernel_size,
            n_groups=config.denoiser.n_groups,
        )
        self.normalizer = normalizer or LinearNormalizer.identity(config.action_dim)
        if self.normalizer.dim != config.action_dim:
            raise ValueError(
                f"normalizer has {self.normalizer.dim} dims, action_dim={config.action_dim}"
            )
        self.train_scheduler = make_train_scheduler(config)
        self.inference_scheduler = make_inference_scheduler(config)
        self.num_inference_steps = config.noise.num_inference_steps

    def set_num_inference_steps(self, n: int) -> None:
        if n <= 0 or n > self.config.noise.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps={n} must be in [1, {self.config.noise.num_train_timesteps}]"
            )
        self.num_inference_steps = n

    def check_inputs(self, point_inputs: torch.Tensor) -> None:
        c = self.config
        if (
            point_inputs.ndim != 4
            or point_inputs.shape[1] != c.obs_horizon
            or (point_inputs.shape[3] != c.in_channels)
        ):
            raise ValueError(
                f"point_inputs: shape {tuple(point_inputs.shape)} does not match "
                f"(B, {c.obs_horizon}, K, {c.in_channels})"
            )

    def encode(self, point_inputs: torch.Tensor) -> torch.Tensor:
        """``(B, To, K, 3+M) -> global condition (B, To * F)``."""
        self.check_inputs(point_inputs)
        b, to = point_inputs.shape[:2]
        feats = self.encoder(point_inputs.flatten(0, 1))
        return feats.reshape(b, to * feats.shape[-1])

    def compute_loss(
        self,
        point_inputs: torch.Tensor,
        actions: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """MSE diffusion loss; ``actions (B, H, D)`` in data units."""
        cond = self.encode(point_inputs)
        target_actions = self.normalizer.normalize(actions)
        b = actions.shape[0]
        noise = torch.randn(
            target_actions.shape, generator=generator, device=actions.device, dtype=actions.dtype
        )
        t = torch.randint(
            0,
            self.config.noise.num_train_timesteps,
            (b,),
            generator=generator,
            device=actions.device,
        )
        noisy = self.train_scheduler.add_noise(target_actions, noise, t)
        pred = self.denoiser(noisy, t, cond)
        target = noise if self.config.noise.prediction_type == "epsilon" else target_actions
        return F.mse_loss(pred, target)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Global condition ``(B, G)`` -> normalized actions ``(B, H, D)``."""
        c = self.config
        x = torch.randn(
            (cond.shape[0], c.horizon, c.action_dim),
            generator=generator,
            device=cond.device,
            dtype=cond.dtype,
        )
        sched = self.inference_scheduler
        sched.set_timesteps(self.num_inference_steps, device=cond.device)
        for t in sched.timesteps:
            out = self.denoiser(x, t, cond)
            x = sched.step(out, t, x, generator=generator).prev_sample
        return x

    @torch.no_grad()
    def predict_actions(
        self, point_inputs: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """``(B, To, K, 3+M) -> (B, H, D)`` actions in data units."""
        return self.normalizer.unnormalize(self.sample(self.encode(point_inputs), generator))
