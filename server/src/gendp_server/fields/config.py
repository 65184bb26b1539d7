"""Settings of the semantic-fields pipeline and the key that identifies its output.

Everything the fields output depends on is a field of :class:`FieldsConfig`, so
:meth:`FieldsConfig.cache_key` can hash all of it (GenDP's own cache key forgot some).
A config whose backbone has weights is *resolved* once the weights are loaded: the
pipeline fills in ``backbone.weights_sha256`` (save ``pipeline.config``, not the
config you started from, in checkpoints).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

if TYPE_CHECKING:
    from gendp_server.fields.references import ReferenceDescriptors

FIELDS_CODE_VERSION = "3"
"""Bump when a change in this package changes the numbers it produces."""


def path_beside(value: Any, folder: Path) -> Any:
    """A relative path made absolute against ``folder`` where it exists there.

    A committed report's config names its files relative to itself, so it loads from any
    working directory; anything else (an absolute path, a hub id, a path that is not
    there) is returned as it is.
    """
    if isinstance(value, str) and value and not Path(value).is_absolute():
        candidate = Path(folder) / value
        if candidate.exists():
            return str(candidate.resolve())
    return value


def resolve_backbone_beside(fields: Any, folder: Path) -> None:
    """``backbone.model`` of a fields mapping (as read from a config file) resolved
    against the file's folder, in place (see :func:`path_beside`)."""
    backbone = fields.get("backbone") if isinstance(fields, dict) else None
    if isinstance(backbone, dict) and "model" in backbone:
        backbone["model"] = path_beside(backbone["model"], folder)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BackboneConfig(_Strict):
    """Which feature extractor turns an RGB image into a dense feature map.

    kind: ``rgb`` (the weight-free stand-in: the pixel colour centred on mid-grey,
    ``colour / 255 - 0.5``, 3-D, no weights; not semantic), ``dinov2`` (through
    ``transformers``; ``model`` is a hub id such as ``facebook/dinov2-large`` or a local
    directory), ``onnx`` (``model`` is the path of an exported DINOv2 ``.onnx``),
    ``learned`` (``model`` is the directory ``gendp-fields train-backbone`` wrote: a
    small dense descriptor net trained on the simulator's part labels; it runs at the
    camera's resolution, so ``input_hw`` and ``prescale`` are not used).
    input_hw: the (height, width) the image is resized to before the ViT; both must be
    multiples of the patch size (GenDP: 336x448 -> a 24x32 patch grid).
    prescale: resize factor applied first (GenDP: 0.5, 640x480 -> 320x240).
    dtype: ``auto`` is float16 on CUDA for dinov2, float32 otherwise.
    weights_sha256: hash of the weights; filled in by the pipeline when it loads them,
    checked against the loaded weights when given.
    """

    kind: Literal["rgb", "dinov2", "onnx", "learned"] = "rgb"
    model: str = ""
    input_hw: tuple[int, int] = (336, 448)
    prescale: float = Field(0.5, gt=0, le=1)
    dtype: Literal["auto", "float32", "float16"] = "auto"
    weights_sha256: str | None = None

    @model_validator(mode="after")
    def _model_given(self) -> BackboneConfig:
        if self.kind != "rgb" and not self.model:
            raise ValueError(
                f"backbone.model: the {self.kind} backbone needs a model "
                "(hub id such as facebook/dinov2-small, a local directory, an .onnx path, or a "
                "learned backbone's directory)"
            )
        return self


class WorkspaceBox(_Strict):
    """Axis-aligned crop box in the output frame, metres (GenDP's example box)."""

    x: tuple[float, float] = (-0.35, 0.35)
    y: tuple[float, float] = (-0.3, 0.5)
    z: tuple[float, float] = (0.01, 0.5)

    @field_validator("x", "y", "z")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"workspace bounds {v} must be (low, high) with low < high")
        return v

    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """((x0, y0, z0), (x1, y1, z1))."""
        return (self.x[0], self.y[0], self.z[0]), (self.x[1], self.y[1], self.z[1])


class FieldsConfig(_Strict):
    """All settings of geometry, fusion and semantic fields.

    num_points: K, points per observation (GenDP: 1000, or 4000 for hang mug), including
    the appended gripper points.
    frame: ``world`` or ``base`` (arm ``base_arm``'s ``proprio.T_world_base``): the frame of
    the workspace box and of the output points.
    voxel_size_m: voxel downsampling (GenDP: 2 mm); 0 turns it off.
    pixel_stride: back-project every n-th pixel in each image direction (1 = all).
    surface_threshold_m: keep points whose fused depth difference is within this of a
    surface (GenDP: 5 mm); None turns the filter off.
    surface_filter_oversample: the surface filter runs on evenly strided subsets of the
    voxelized cloud until it has kept this many times ``num_points`` surface points (FPS
    then samples from those, a uniform subsample of all surface points); None runs it on
    every point (the reference behaviour, and what any value falls back to when the
    cloud holds fewer surface points than that). With it, the back-projection also uses
    only every s-th pixel (s = 2, 4 or 8, on top of ``pixel_stride``) when that coarser
    grid still holds 4x the target inside the box; when the filter keeps fewer than the
    target there, a finer grid (at last every pixel) is used.
    mu_m: fusion truncation (D3Fields/GenDP: 0.02 m).
    normalization: ``count`` divides the weighted sum by the number of valid views
    (GenDP); ``weight_sum`` by the sum of the weights.
    feature_sampling: ``gendp`` normalizes pixel coordinates by the image size and samples
    the patch map with ``align_corners=True`` (GenDP); ``geometric`` maps pixel centres
    onto the patch map exactly (``align_corners=False``).
    remove_robot_radius_m: remove points within this distance of the arms' surface
    (GenDP: 0.02 m); None keeps them. Needs ``proprio.T_world_base``.
    gripper_points_per_arm: points sampled on each gripper model at its current pose and
    appended (0 = none). Needs ``proprio.T_world_base``.
    fps: ``auto`` uses fpsample on CPU and the batched torch path on CUDA.
    """

    backbone: BackboneConfig = BackboneConfig()
    num_points: int = Field(1000, ge=1)
    frame: Literal["world", "base"] = "world"
    base_arm: int = Field(0, ge=0)
    workspace: WorkspaceBox = WorkspaceBox()
    pixel_stride: int = Field(1, ge=1)
    voxel_size_m: float = Field(0.002, ge=0)
    surface_threshold_m: float | None = Field(0.005, gt=0)
    surface_filter_oversample: int | None = Field(16, ge=1)
    mu_m: float = Field(0.02, gt=0)
    normalization: Literal["count", "weight_sum"] = "count"
    feature_sampling: Literal["gendp", "geometric"] = "gendp"
    remove_robot_radius_m: float | None = Field(None, gt=0)
    gripper_points_per_arm: int = Field(0, ge=0)
    fps: Literal["auto", "fpsample", "torch"] = "auto"
    fps_bucket_height: int = Field(7, ge=1)

    @model_validator(mode="after")
    def _gripper_fits(self) -> FieldsConfig:
        if self.gripper_points_per_arm >= self.num_points:
            raise ValueError(
                f"gripper_points_per_arm: {self.gripper_points_per_arm} leaves no scene points "
                f"in num_points={self.num_points}"
            )
        return self

    @property
    def needs_robot_state(self) -> bool:
        return (
            self.remove_robot_radius_m is not None
            or self.gripper_points_per_arm > 0
            or self.frame == "base"
        )

    def cache_key(self, references: ReferenceDescriptors | None = None) -> str:
        """sha256 over every setting, the weights hash, the references and the code version.

        Raises ``ValueError`` for a backbone with weights whose ``weights_sha256`` is not
        resolved yet (use ``FieldsPipeline(...).cache_key()`` or its ``.config``).
        """
        if self.backbone.kind != "rgb" and not self.backbone.weights_sha256:
            raise ValueError(
                "backbone.weights_sha256: not resolved; the cache key would not identify the "
                "weights. Use FieldsPipeline(config, refs).cache_key() or its resolved .config"
            )
        payload = {
            "code_version": FIELDS_CODE_VERSION,
            "config": self.model_dump(mode="json"),
            "references": None if references is None else references.content_sha256(),
        }
        blob = json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()
