"""The real pipeline: a checkpoint's semantic fields + diffusion policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from gendp_protocols.messages import Observation
from gendp_server.fields import FieldsPipeline, load_backbone
from gendp_server.fields.learned_onnx import (
    FieldsBackend,
    FieldsBackendChoice,
    choose_learned_runtime,
)
from gendp_server.policy import LoadedPolicy, load_checkpoint
from gendp_server.policy.backend import BackendChoice, PolicyBackend
from gendp_server.policy.loaded import NoiseMode
from gendp_server.policy.prefix import PrefixConditioning, PrefixTarget
from gendp_server.service.pipeline import FrameFeatures, PipelineSpec


class CheckpointPipeline:
    """:class:`FieldsPipeline` with the checkpoint's fields config and reference
    descriptors, feeding the checkpoint's :class:`LoadedPolicy`."""

    def __init__(
        self,
        policy: LoadedPolicy,
        fields: FieldsPipeline,
        fields_backend: FieldsBackendChoice | None = None,
    ) -> None:
        self.policy = policy
        self.fields = fields
        self.fields_backend = fields_backend
        """The learned backbone's runtime (torch or onnx) and why; None: not chosen here."""
        self.prefix: PrefixConditioning = policy.prefix
        """How committed prefixes are honoured (the policy's setting)."""
        self.seeded_noise: bool = policy.noise == "per_request"
        """The worker passes ``noise_keys=`` (robot, episode, frame) to `predict`, so each
        chunk's sampling noise is its own (`LoadedPolicy`)."""
        self.backend: BackendChoice = policy.backend
        """The policy's runtime (torch or onnx) and why (the info reply and metrics say)."""
        cfg = policy.config
        p = cfg.policy
        if fields.config.num_points != p.num_points:
            raise ValueError(
                f"fields.num_points={fields.config.num_points} != policy.num_points={p.num_points}"
            )
        if len(fields.channels) != p.num_fields:
            raise ValueError(
                f"references: {len(fields.channels)} channels, the policy expects "
                f"num_fields={p.num_fields}"
            )
        self.spec = PipelineSpec(
            policy_name=f"{Path(policy.path).name} ({p.encoder.kind} + unet{p.denoiser.down_dims})",
            checkpoint_hash=cfg.model_sha256[:16],
            cameras=tuple(cfg.cameras),
            image_size=(int(cfg.image_size[0]), int(cfg.image_size[1])),
            action_space=p.action_space,
            action_dim=p.action_dim,
            obs_horizon=p.obs_horizon,
            obs_interval_s=p.obs_interval_s,
            horizon=p.horizon,
            n_action_steps=p.n_action_steps,
            dt=p.dt,
            channels=tuple(fields.channels),
            workspace_box=fields.config.workspace.bounds(),
            workspace_frame=fields.config.frame,
            base_arm=fields.config.base_arm,
        )

    @classmethod
    def load(
        cls,
        checkpoint: str | Path,
        device: str = "cpu",
        num_inference_steps: int | None = None,
        backend: PolicyBackend = "torch",
        prefix: PrefixConditioning | None = None,
        cache_dir: str | Path | None = None,
        seed: int = 0,
        noise: NoiseMode = "per_request",
        fields_backend: FieldsBackend = "torch",
    ) -> CheckpointPipeline:
        """``fields_backend``: the learned backbone's runtime
        (`gendp_server.fields.learned_onnx.choose_learned_runtime`; exports go to the
        ``onnx-fields`` folder of the same cache as the policy's)."""
        policy = load_checkpoint(
            checkpoint,
            device,
            num_inference_steps,
            seed=seed,
            backend=backend,
            prefix=prefix,
            cache_dir=cache_dir,
            noise=noise,
        )
        fields_cfg = policy.fields_config()
        if fields_cfg is None:
            raise ValueError(
                f"{checkpoint}: config.json has no fields settings; the server needs them"
            )
        from gendp_server.policy.onnx_runtime import writable_cache_dir

        backbone = load_backbone(fields_cfg.backbone, device)
        try:
            cache_root = writable_cache_dir(cache_dir) if fields_backend != "torch" else None
        except OSError:
            cache_root = None
        backbone, choice = choose_learned_runtime(backbone, fields_backend, cache_root)
        fields = FieldsPipeline(
            fields_cfg, policy.reference_descriptors(), device=device, backbone=backbone
        )
        return cls(policy, fields, choice)

    def compute_frames(self, observations: list[Observation]) -> list[FrameFeatures]:
        outs = self.fields.compute(observations)
        return [
            FrameFeatures(o.points, o.semantic, self.fields.policy_input(o), o.timings)
            for o in outs
        ]

    def predict(
        self,
        histories: list[list[FrameFeatures]],
        prefixes: list[PrefixTarget | None] | None = None,
        noise_keys: list[str] | None = None,
    ) -> np.ndarray:
        x = np.stack([np.stack([f.policy_input for f in h]) for h in histories])
        return self.policy.predict(torch.from_numpy(x), prefixes=prefixes, noise_keys=noise_keys)
