"""Policy networks: point-cloud encoders, ConditionalUnet1D, diffusion sampling, checkpoints.

Random-weight checkpoints for tests and benchmarks: `gendp_server.policy.testing`.
"""

from gendp_server.policy.checkpoint import (
    CheckpointConfig,
    CheckpointError,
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
from gendp_server.policy.loaded import LoadedPolicy, load_checkpoint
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
    "load_checkpoint",
    "preset_config",
    "read_checkpoint_config",
    "save_checkpoint",
]
