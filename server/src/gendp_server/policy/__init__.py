"""Policy networks: point-cloud encoders, ConditionalUnet1D, diffusion sampling, checkpoints."""

from gendp_server.policy.checkpoint import (
    CheckpointConfig,
    CheckpointError,
    LoadedPolicy,
    create_random_checkpoint,
    load_checkpoint,
    read_checkpoint_config,
    save_checkpoint,
)
from gendp_server.policy.config import (
    PRESETS,
    DP3EncoderConfig,
    NoiseConfig,
    PointNet2EncoderConfig,
    PolicyConfig,
    UnetConfig,
    preset_config,
)
from gendp_server.policy.diffusion import DiffusionPolicy
from gendp_server.policy.normalizer import LinearNormalizer

__all__ = [
    "PRESETS",
    "CheckpointConfig",
    "CheckpointError",
    "DP3EncoderConfig",
    "DiffusionPolicy",
    "LinearNormalizer",
    "LoadedPolicy",
    "NoiseConfig",
    "PointNet2EncoderConfig",
    "PolicyConfig",
    "UnetConfig",
    "create_random_checkpoint",
    "load_checkpoint",
    "preset_config",
    "read_checkpoint_config",
    "save_checkpoint",
]
