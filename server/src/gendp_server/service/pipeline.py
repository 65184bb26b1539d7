"""What the service needs from a model: per-frame features, then a batched policy step.

The service only talks to :class:`Pipeline`; :class:`CheckpointPipeline` is the real one
(semantic fields + diffusion policy loaded from a checkpoint directory).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from gendp_protocols.messages import ACTION_SPACES, Observation


@dataclass(frozen=True)
class PipelineSpec:
    """What a pipeline expects and produces (fills :class:`ServerInfo`)."""

    policy_name: str
    checkpoint_hash: str
    cameras: tuple[str, ...]
    image_size: tuple[int, int]
    """(height, width) every camera must have."""
    action_space: str
    action_dim: int
    obs_horizon: int
    obs_interval_s: float
    horizon: int
    """Actions the policy predicts; the chunk holds those from ``obs_horizon - 1`` on."""
    n_action_steps: int
    dt: float
    channels: tuple[str, ...] = ()
    """Names of the semantic channels (reference descriptors)."""
    action_offset_s: float = 0.0
    """Time of the chunk's first action after the newest observation's capture time."""
    workspace_box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """((x0, y0, z0), (x1, y1, z1)) metres in ``workspace_frame``: where the fields' points
    come from (None: not known, not checked)."""
    workspace_frame: str = "world"
    """``world``, or ``base`` (arm ``base_arm``'s ``proprio.T_world_base``)."""
    base_arm: int = 0

    @property
    def n_arms(self) -> int | None:
        """Arms the actions are for (action_dim / per-arm size), None when that does not
        divide."""
        per_arm = ACTION_SPACES.get(self.action_space)
        if not per_arm or self.action_dim % per_arm:
            return None
        return self.action_dim // per_arm

    @property
    def chunk_horizon(self) -> int:
        return self.horizon - (self.obs_horizon - 1)

    def server_info_fields(self) -> dict[str, Any]:
        """The :class:`~gendp_protocols.messages.ServerInfo` fields this spec fills."""
        return {
            "policy_name": self.policy_name,
            "checkpoint_hash": self.checkpoint_hash,
            "cameras": list(self.cameras),
            "image_size": self.image_size,
            "action_space": self.action_space,
            "action_dim": self.action_dim,
            "obs_horizon": self.obs_horizon,
            "obs_interval_s": self.obs_interval_s,
            "action_horizon": self.n_action_steps,
            "chunk_horizon": self.chunk_horizon,
            "dt": self.dt,
            "workspace_box": [v for corner in self.workspace_box or () for v in corner],
            "workspace_frame": self.workspace_frame if self.workspace_box else "",
        }


@dataclass
class FrameFeatures:
    """What one observation frame turns into; computed once, reused across steps.

    points: (K, 3) float32; semantic: (K, M) float32; policy_input: (K, 3 + M) float32.
    """

    points: np.ndarray
    semantic: np.ndarray
    policy_input: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)


class Pipeline(Protocol):
    spec: PipelineSpec

    def compute_frames(self, observations: list[Observation]) -> list[FrameFeatures]:
        """Fields for several frames in one batch (same order)."""
        ...

    def predict(self, histories: list[list[FrameFeatures]]) -> np.ndarray:
        """One batched policy step: ``B`` histories of ``obs_horizon`` frames (oldest first)
        -> (B, horizon, action_dim) float32 unnormalized actions.

        A pipeline with a ``prefix`` attribute (a
        :class:`~gendp_server.policy.prefix.PrefixConditioning` whose mode is not ``none``)
        also takes ``prefixes=`` (one ``PrefixTarget`` or None per history): the robots'
        committed prefixes on their chunks' grids, which the chunks must continue. One with
        a true ``seeded_noise`` attribute also takes ``noise_keys=`` (one string per
        history, naming the robot, episode and frame it answers), so that a chunk's
        sampling noise does not depend on the other requests."""
        ...
