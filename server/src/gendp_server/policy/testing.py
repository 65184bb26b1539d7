"""Random-weight checkpoints of the real architectures, for tests, benchmarks and demos."""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import ValidationError

from gendp_server.fields.backbones import RGB_DESCRIPTOR_SPACE
from gendp_server.fields.config import FieldsConfig
from gendp_server.fields.references import ReferenceDescriptors
from gendp_server.policy.checkpoint import (
    as_references,
    fields_as_dict,
    format_validation_error,
    save_checkpoint,
)
from gendp_server.policy.config import ActionSpace, preset_config
from gendp_server.policy.diffusion import DiffusionPolicy
from gendp_server.policy.normalizer import LinearNormalizer

DEFAULT_ACTION_LIMITS: dict[str, tuple[list[float], list[float]]] = {
    # per arm: 6 joints (rad) around the zero pose, then the normalized gripper
    "joint_pos": ([-0.3] * 6 + [0.0], [0.3] * 6 + [1.0]),
    # per arm: xyz (m) in a 0.6 m box, 6D rotation, gripper
    "ee_pose": ([-0.3, -0.3, 0.0] + [-1.0] * 6 + [0.0], [0.3, 0.3, 0.6] + [1.0] * 6 + [1.0]),
}


def create_random_checkpoint(
    out_dir: str | os.PathLike[str],
    preset: str = "tiny",
    action_space: ActionSpace = "joint_pos",
    action_dim: int = 14,
    cameras: Iterable[str] = ("cam_0", "cam_1", "cam_2", "cam_3"),
    image_size: tuple[int, int] = (480, 640),
    num_points: int | None = None,
    fields: FieldsConfig | Mapping[str, Any] | None = None,
    references: Any = None,
    seed: int = 0,
    num_fields: int | None = None,
    reference_dim: int | None = None,
    action_limits: tuple[np.ndarray, np.ndarray] | None = None,
    **policy_overrides: Any,
) -> Path:
    """A random-weight checkpoint of ``preset`` for tests, the server and the bridges.

    ``num_fields`` (M) defaults to the number of references, else 2. ``fields`` defaults
    to ``FieldsConfig(num_points=K)`` (the weight-free ``rgb`` backbone); without
    ``references``, M random unit descriptors in that backbone's space (``reference_dim``
    defaults to its feature dim: 3 for rgb, else 384) are stored. The
    normalizer spans ``action_limits`` (min (D,), max (D,)), by default a small range
    per arm (`DEFAULT_ACTION_LIMITS`), so random actions stay modest.
    """
    refs = as_references(references)
    m = num_fields if num_fields is not None else (len(refs[0]) if refs else 2)
    overrides: dict[str, Any] = dict(policy_overrides)
    overrides.update(action_space=action_space, action_dim=action_dim, num_fields=m)
    if num_points is not None:
        overrides["num_points"] = num_points
    try:
        config = preset_config(preset, **overrides)
    except ValidationError as e:
        raise ValueError(format_validation_error(e)) from e
    if action_limits is None:
        lo, hi = DEFAULT_ACTION_LIMITS[action_space]
        arms = config.num_arms
        action_limits = (np.array(lo * arms), np.array(hi * arms))
    normalizer = LinearNormalizer(*action_limits)
    torch.manual_seed(seed)
    model = DiffusionPolicy(config, normalizer)
    fields_dict = fields_as_dict(
        fields if fields is not None else FieldsConfig(num_points=config.num_points)
    )
    if references is None and m > 0:
        kind = ((fields_dict or {}).get("backbone") or {}).get("kind", "random")
        space = RGB_DESCRIPTOR_SPACE if kind == "rgb" else kind
        dim = reference_dim or (3 if kind == "rgb" else 384)
        gen = torch.Generator().manual_seed(seed)
        vecs = torch.randn(m, dim, generator=gen)
        vecs = (vecs / vecs.norm(dim=-1, keepdim=True)).numpy()
        names = [f"reference_{i}" for i in range(m)]
        references = ReferenceDescriptors(names=names, descriptors=vecs, descriptor_space=space)
    return save_checkpoint(
        out_dir,
        model,
        cameras=cameras,
        image_size=image_size,
        fields=fields_dict,
        references=references,
        training={"random_weights": True, "preset": preset, "seed": seed},
    )
