"""Policy architecture, horizons and action space (`PolicyConfig`) and its presets.

A `PolicyConfig` is everything needed to rebuild the network with random weights:
encoder, denoiser, noise schedule, horizons and the action space. It is stored in a
checkpoint's ``config.json`` under ``"policy"``.
"""

from __future__ import annotations

from typing import Any, Literal

from gendp_protocols.messages import ACTION_SPACES
from pydantic import BaseModel, ConfigDict, Field, model_validator

ActionSpace = Literal["joint_pos", "ee_pose"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DP3EncoderConfig(_Strict):
    """DP3's LayerNorm PointNet: per-point MLP with LayerNorm, max-pool, linear."""

    kind: Literal["dp3"] = "dp3"
    hidden_dims: list[int] = Field(default_factory=lambda: [64, 128, 256], min_length=1)
    out_dim: int = Field(64, gt=0)


class SetAbstractionConfig(_Strict):
    """One PointNet++ single-scale-grouping level; ``num_centres=None`` = group all."""

    num_centres: int | None = Field(None, gt=0)
    radius: float | None = Field(None, gt=0)
    num_samples: int | None = Field(None, gt=0)
    mlp: list[int] = Field(min_length=1)

    @model_validator(mode="after")
    def _complete(self) -> SetAbstractionConfig:
        local = (self.num_centres, self.radius, self.num_samples)
        if any(v is None for v in local) and any(v is not None for v in local):
            raise ValueError(
                "set abstraction: num_centres, radius and num_samples must be all set "
                "(ball query) or all null (group all)"
            )
        return self


class PointNet2EncoderConfig(_Strict):
    """GenDP's PointNet++ (SSG, no BatchNorm); xyz groups, similarity channels are features."""

    kind: Literal["pointnet2"] = "pointnet2"
    set_abstractions: list[SetAbstractionConfig] = Field(
        default_factory=lambda: [
            SetAbstractionConfig(num_centres=512, radius=0.04, num_samples=32, mlp=[64, 64, 128]),
            SetAbstractionConfig(num_centres=128, radius=0.08, num_samples=64, mlp=[128, 128, 256]),
            SetAbstractionConfig(mlp=[256, 512, 1024]),
        ],
        min_length=1,
    )
    fc_dims: list[int] = Field(default_factory=lambda: [512, 256], min_length=1)
    dropout: float = Field(0.4, ge=0, lt=1)

    @property
    def out_dim(self) -> int:
        return self.fc_dims[-1]


EncoderConfig = DP3EncoderConfig | PointNet2EncoderConfig


class UnetConfig(_Strict):
    """Diffusion Policy's ConditionalUnet1D."""

    down_dims: list[int] = Field(default_factory=lambda: [512, 1024, 2048], min_length=1)
    kernel_size: int = Field(5, gt=0)
    n_groups: int = Field(8, gt=0)
    step_embed_dim: int = Field(128, gt=0)

    @model_validator(mode="after")
    def _groups(self) -> UnetConfig:
        bad = [d for d in self.down_dims if d % self.n_groups]
        if bad:
            raise ValueError(f"denoiser.down_dims {bad} not divisible by n_groups={self.n_groups}")
        if self.step_embed_dim % 2:
            raise ValueError("denoiser.step_embed_dim must be even")
        return self


class NoiseConfig(_Strict):
    """DDPM training schedule and the inference sampler."""

    num_train_timesteps: int = Field(100, gt=0)
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4
    beta_end: float = 2e-2
    prediction_type: Literal["epsilon", "sample"] = "epsilon"
    clip_sample: bool = True
    inference_scheduler: Literal["ddim", "ddpm"] = "ddim"
    num_inference_steps: int = Field(16, gt=0)


class PolicyConfig(_Strict):
    """Network + horizons + action space.

    Inputs: ``(B, obs_horizon, num_points, 3 + num_fields)`` (xyz then similarities).
    Output: ``(B, horizon, action_dim)``; executed actions are
    ``[obs_horizon - 1, obs_horizon - 1 + n_action_steps)``, one every ``dt`` seconds;
    observations are ``obs_interval_s`` apart.
    """

    action_space: ActionSpace = "ee_pose"
    action_dim: int = Field(20, gt=0)
    num_points: int = Field(4000, gt=0)
    num_fields: int = Field(2, ge=0)
    horizon: int = Field(16, gt=0)
    obs_horizon: int = Field(2, gt=0)
    n_action_steps: int = Field(8, gt=0)
    dt: float = Field(0.1, gt=0)
    obs_interval_s: float = Field(0.1, gt=0)
    encoder: DP3EncoderConfig | PointNet2EncoderConfig = Field(
        default_factory=PointNet2EncoderConfig, discriminator="kind"
    )
    denoiser: UnetConfig = Field(default_factory=UnetConfig)
    noise: NoiseConfig = Field(default_factory=NoiseConfig)

    @property
    def in_channels(self) -> int:
        return 3 + self.num_fields

    @property
    def num_arms(self) -> int:
        return self.action_dim // ACTION_SPACES[self.action_space]

    @model_validator(mode="after")
    def _consistent(self) -> PolicyConfig:
        per_arm = ACTION_SPACES[self.action_space]
        if self.action_dim % per_arm:
            raise ValueError(
                f"action_dim={self.action_dim} is not a multiple of {per_arm} "
                f"(action_space={self.action_space!r} has {per_arm} per arm)"
            )
        if self.obs_horizon - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"horizon={self.horizon} < obs_horizon-1+n_action_steps="
                f"{self.obs_horizon - 1 + self.n_action_steps}"
            )
        factor = 2 ** (len(self.denoiser.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(
                f"horizon={self.horizon} must be divisible by {factor} "
                f"for {len(self.denoiser.down_dims)} U-Net levels"
            )
        return self


def _tiny() -> dict[str, Any]:
    return {
        "num_points": 64,
        "encoder": {"kind": "dp3", "hidden_dims": [16, 32, 32], "out_dim": 32},
        "denoiser": {"down_dims": [32, 64, 64], "step_embed_dim": 32},
        "noise": {"num_inference_steps": 8},
    }


def _small() -> dict[str, Any]:
    return {
        "num_points": 1024,
        "encoder": {"kind": "dp3", "hidden_dims": [64, 128, 256], "out_dim": 64},
        "denoiser": {"down_dims": [128, 256, 384], "step_embed_dim": 128},
        "noise": {"num_inference_steps": 8},
    }


def _gendp() -> dict[str, Any]:
    return {
        "num_points": 4000,
        "encoder": PointNet2EncoderConfig().model_dump(),
        "denoiser": UnetConfig().model_dump(),
        "noise": {"num_inference_steps": 16},
    }


PRESETS = {"tiny": _tiny, "small": _small, "gendp": _gendp}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "encoder":
            out[k] = _merge(out[k], v)
        elif k == "encoder" and isinstance(v, dict) and isinstance(out.get(k), dict):
            # switching encoder kind drops the other kind's settings
            out[k] = (
                _merge(out[k], v)
                if v.get("kind", out[k].get("kind")) == out[k].get("kind")
                else dict(v)
            )
        else:
            out[k] = v
    return out


def preset_config(name: str, **overrides: Any) -> PolicyConfig:
    """`PolicyConfig` of preset ``name`` ("tiny", "small", "gendp") with nested overrides."""
    if name not in PRESETS:
        raise ValueError(f"preset: unknown {name!r}, expected one of {sorted(PRESETS)}")
    return PolicyConfig.model_validate(_merge(PRESETS[name](), overrides))
