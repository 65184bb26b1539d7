"""`DiffusionPolicy`: point-cloud encoder + ConditionalUnet1D + diffusers noise schedulers."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from gendp_server.policy.config import DP3EncoderConfig, PolicyConfig
from gendp_server.policy.normalizer import LinearNormalizer
from gendp_server.policy.pointnet import DP3PointNet
from gendp_server.policy.pointnet2 import PointNet2Encoder
from gendp_server.policy.prefix import PrefixMode, rtc_guidance_scale
from gendp_server.policy.unet import ConditionalUnet1D

Generators = torch.Generator | Sequence[torch.Generator] | None
"""Sampling noise: one generator for the batch, one per row (each row's noise then
depends on its own generator only, not on the rows beside it), or None (torch's global)."""


def batch_noise(
    shape: Sequence[int],
    generator: Generators,
    device: torch.device,
    dtype: torch.dtype,
    rows: Sequence[bool] | None = None,
) -> torch.Tensor:
    """Standard normal noise of ``shape``; with one generator per row, row i is drawn
    from ``generator[i]`` alone, and only for the ``rows`` that need it (zeros elsewhere),
    so a row's noise stream does not depend on what the rows beside it need."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(tuple(shape), generator=generator, device=device, dtype=dtype)
    if len(generator) != shape[0]:
        raise ValueError(f"{len(generator)} generators for a batch of {shape[0]}")
    need = [True] * shape[0] if rows is None else [bool(r) for r in rows]
    return torch.stack(
        [
            torch.randn(tuple(shape[1:]), generator=g, device=device, dtype=dtype)
            if n
            else torch.zeros(tuple(shape[1:]), device=device, dtype=dtype)
            for g, n in zip(generator, need)
        ]
    )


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


@dataclass
class PrefixGuide:
    """A batch's committed prefixes for `DiffusionPolicy.sample` (see `policy.prefix`).

    target: (B, H, D) in data units; weights: (B, H) (1 frozen, decaying overlap, 0 free;
    a row of zeros leaves that robot's chunk unconditioned); frozen: (B, H) bool.
    """

    mode: PrefixMode
    target: torch.Tensor
    weights: torch.Tensor
    frozen: torch.Tensor
    beta: float = 5.0


@dataclass(frozen=True)
class DdimPlan:
    """A DDIM (eta 0) sampling schedule read off the scheduler once, before the loop.

    ``timesteps (S,)`` on the sampling device; per step ``alpha_bar`` and the square roots
    diffusers' `DDIMScheduler.step` uses, as Python floats computed in float32 the way it
    computes them (so chunks are bit for bit the same). The loop then does no host work
    between denoiser calls: no scheduler call, no ``.item()``, no host-device copy."""

    timesteps: torch.Tensor
    alpha_bar: tuple[float, ...]
    sqrt_a: tuple[float, ...]
    sqrt_1ma: tuple[float, ...]
    sqrt_a_prev: tuple[float, ...]
    sqrt_1ma_prev: tuple[float, ...]
    prediction_type: str
    clip_range: float | None

    @classmethod
    def of(cls, sched: DDIMScheduler, n: int, device: torch.device) -> DdimPlan:
        sched.set_timesteps(n, device="cpu")
        ts = sched.timesteps.to(torch.int64)
        ac = sched.alphas_cumprod.to(torch.float32)
        final = torch.as_tensor(sched.final_alpha_cumprod, dtype=torch.float32)
        prev = ts - sched.config.num_train_timesteps // n
        a = ac[ts]
        a_prev = torch.where(prev >= 0, ac[prev.clamp_min(0)], final)

        def floats(v: torch.Tensor) -> tuple[float, ...]:
            return tuple(float(f) for f in v.to(torch.float32))

        return cls(
            timesteps=ts.to(device),
            alpha_bar=floats(a),
            sqrt_a=floats(a**0.5),
            sqrt_1ma=floats((1 - a) ** 0.5),
            sqrt_a_prev=floats(a_prev**0.5),
            sqrt_1ma_prev=floats((1 - a_prev) ** 0.5),
            prediction_type=sched.config.prediction_type,
            clip_range=float(sched.config.clip_sample_range) if sched.config.clip_sample else None,
        )

    def step(self, i: int, out: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``x_t -> x_{t-1}`` at step ``i`` from the denoiser's output ``out``."""
        if self.prediction_type == "epsilon":
            x0 = (x - self.sqrt_1ma[i] * out) / self.sqrt_a[i]
            eps = out
        else:
            x0 = out
            eps = (x - self.sqrt_a[i] * x0) / self.sqrt_1ma[i]
        if self.clip_range is not None:
            x0 = x0.clamp(-self.clip_range, self.clip_range)
        return self.sqrt_a_prev[i] * x0 + self.sqrt_1ma_prev[i] * eps

    def add_noise(self, i: int, y: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """``y`` noised to step ``i`` (`DDIMScheduler.add_noise`)."""
        return self.sqrt_a[i] * y + self.sqrt_1ma[i] * noise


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
        self._plans: dict[tuple[int, str], DdimPlan] = {}
        self.denoiser_vjp: Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]] | None = (
            None
        )
        """``(x, t, cond, y, w, c_x, c_out) -> (output, x0, (dx0/dx)^T (w (y - x0)))`` with
        ``x0 = c_x x + c_out output``, for a denoiser without autograd (ONNX Runtime running
        the exported backward graph, `gendp_server.policy.onnx_runtime`)."""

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
    def sample(
        self,
        cond: torch.Tensor,
        generator: Generators = None,
        prefix: PrefixGuide | None = None,
    ) -> torch.Tensor:
        """Global condition ``(B, G)`` -> normalized actions ``(B, H, D)``. ``prefix``
        (normalized here) conditions the chunk on committed actions: ``inpaint`` or
        ``rtc``; None or mode ``none`` samples exactly as without it."""
        c = self.config
        x = batch_noise(
            (cond.shape[0], c.horizon, c.action_dim), generator, cond.device, cond.dtype
        )
        plan = self.ddim_plan(cond.device)
        if plan is None:  # DDPM: diffusers' stochastic step (syncs on CUDA every step)
            return self._sample_ddpm(x, cond, generator, prefix)
        steps = list(enumerate(plan.timesteps))
        if prefix is None or prefix.mode == "none":
            for i, t in steps:
                x = plan.step(i, self.denoiser(x, t, cond), x)
            return x
        y = self.normalizer.normalize(prefix.target.to(x))
        if prefix.mode == "inpaint":
            m = prefix.frozen.to(x)[..., None]
            rows = prefix.frozen.any(dim=1).tolist()
            for i, t in steps:
                noise = batch_noise(x.shape, generator, x.device, x.dtype, rows)
                x = m * plan.add_noise(i, y, noise) + (1 - m) * x
                x = plan.step(i, self.denoiser(x, t, cond), x)
            return m * y + (1 - m) * x
        if prefix.mode != "rtc":
            raise ValueError(f"prefix mode {prefix.mode!r} is not none, inpaint or rtc")
        w = prefix.weights.to(x)[..., None]
        for i, t in steps:
            a = plan.alpha_bar[i]
            out, x0, vjp = self._guided_x0(x, t, cond, y, w, a)
            out = self._rtc_output(out, x0, vjp, y, w, a, prefix.beta)
            x = plan.step(i, out, x)
        return x

    def ddim_plan(self, device: torch.device) -> DdimPlan | None:
        """The schedule of `sample` for ``num_inference_steps`` on ``device`` (cached);
        None for the DDPM scheduler."""
        sched = self.inference_scheduler
        if not isinstance(sched, DDIMScheduler) or sched.config.thresholding:
            return None
        key = (self.num_inference_steps, str(device))
        if key not in self._plans:
            self._plans[key] = DdimPlan.of(sched, self.num_inference_steps, device)
        return self._plans[key]

    def _rtc_output(
        self,
        out: torch.Tensor,
        x0: torch.Tensor,
        vjp: torch.Tensor,
        y: torch.Tensor,
        w: torch.Tensor,
        a: float,
        beta: float,
    ) -> torch.Tensor:
        """The model output moved by RTC's clipped guidance ``vjp`` (ε or sample)."""
        delta = rtc_guidance_scale(a, beta) * vjp
        # never step past the target: a barely trained denoiser's Jacobian is about
        # I / sqrt(a) at high noise, which with the clip would overshoot many times
        err = (w * (y - x0)).flatten(1).norm(dim=1)
        norm = delta.flatten(1).norm(dim=1)
        delta = delta * (err / norm.clamp_min(1e-12)).clamp(max=1.0)[:, None, None]
        if self.config.noise.prediction_type == "epsilon":
            return out - (a**0.5 / max(1.0 - a, 1e-12) ** 0.5) * delta
        return out + delta

    def _sample_ddpm(
        self,
        x: torch.Tensor,
        cond: torch.Tensor,
        generator: Generators,
        prefix: PrefixGuide | None,
    ) -> torch.Tensor:
        sched = self.inference_scheduler
        sched.set_timesteps(self.num_inference_steps, device=cond.device)
        if prefix is None or prefix.mode == "none":
            for t in sched.timesteps:
                out = self.denoiser(x, t, cond)
                x = sched.step(out, t, x, generator=generator).prev_sample
            return x
        y = self.normalizer.normalize(prefix.target.to(x))
        if prefix.mode == "inpaint":
            m = prefix.frozen.to(x)[..., None]
            rows = prefix.frozen.any(dim=1).tolist()
            for t in sched.timesteps:
                noise = batch_noise(x.shape, generator, x.device, x.dtype, rows)
                x = m * sched.add_noise(y, noise, t.reshape(1)) + (1 - m) * x
                out = self.denoiser(x, t, cond)
                x = sched.step(out, t, x, generator=generator).prev_sample
            return m * y + (1 - m) * x
        if prefix.mode != "rtc":
            raise ValueError(f"prefix mode {prefix.mode!r} is not none, inpaint or rtc")
        w = prefix.weights.to(x)[..., None]
        for t in sched.timesteps:
            a = float(sched.alphas_cumprod[int(t)])
            out, x0, vjp = self._guided_x0(x, t, cond, y, w, a)
            out = self._rtc_output(out, x0, vjp, y, w, a, prefix.beta)
            x = sched.step(out, t, x, generator=generator).prev_sample
        return x

    @property
    def rtc_jacobian(self) -> str:
        """How RTC's guidance gets the denoiser's vector-Jacobian product: ``autograd``
        (the torch network), ``exported`` (ONNX Runtime running the exported backward
        graph) or ``identity`` (neither: the network's Jacobian left out)."""
        if isinstance(self.denoiser, ConditionalUnet1D):
            return "autograd"
        return "exported" if self.denoiser_vjp is not None else "identity"

    def _guided_x0(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        cond: torch.Tensor,
        y: torch.Tensor,
        w: torch.Tensor,
        a: float,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(model output, predicted x0, VJP ``W (y - x0)^T dx0/dx``), the VJP as
        `rtc_jacobian` says: pulled back through the torch denoiser, through the exported
        backward graph (the same numbers, no autograd), or with the network's Jacobian
        left out (``dx0/dx ~ I / sqrt(a)``)."""
        eps_type = self.config.noise.prediction_type == "epsilon"
        sa, s1 = a**0.5, max(1.0 - a, 0.0) ** 0.5

        def to_x0(out: torch.Tensor, xt: torch.Tensor) -> torch.Tensor:
            return (xt - s1 * out) / sa if eps_type else out

        how = self.rtc_jacobian
        if how == "autograd":
            with torch.enable_grad():
                xg = x.detach().requires_grad_(True)
                out = self.denoiser(xg, t, cond)
                x0 = to_x0(out, xg)
                (vjp,) = torch.autograd.grad(x0, xg, grad_outputs=(w * (y - x0)).detach())
            return out.detach(), x0.detach(), vjp
        if how == "identity":
            out = self.denoiser(x, t, cond)
            x0 = to_x0(out, x)
            return out, x0, w * (y - x0) / sa
        # the exported graph: forward and backward in one call, x0 = c_x x + c_out out
        # (sample prediction: 0, 1; epsilon: 1 / sqrt(a), -sqrt(1 - a) / sqrt(a))
        assert self.denoiser_vjp is not None
        c_x, c_out = (1.0 / sa, -s1 / sa) if eps_type else (0.0, 1.0)
        return self.denoiser_vjp(x, t, cond, y, w, c_x, c_out)

    @torch.no_grad()
    def predict_actions(
        self,
        point_inputs: torch.Tensor,
        generator: Generators = None,
        prefix: PrefixGuide | None = None,
    ) -> torch.Tensor:
        """``(B, To, K, 3+M) -> (B, H, D)`` actions in data units (``prefix``: see `sample`)."""
        cond = self.encode(point_inputs)
        return self.normalizer.unnormalize(self.sample(cond, generator, prefix))
