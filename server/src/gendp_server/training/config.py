"""Training settings (`TrainConfig`), read from YAML or JSON or named presets."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field

from gendp_server.fields.config import path_beside, resolve_backbone_beside

PRESET_DIR = Path(__file__).resolve().parent / "presets"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OptimConfig(_Strict):
    """AdamW with warm-up + schedule (GenDP / Diffusion Policy values by default)."""

    lr: float = Field(1e-4, gt=0)
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-8
    weight_decay: float = Field(1e-6, ge=0)
    lr_scheduler: Literal["cosine", "constant_with_warmup", "linear"] = "cosine"
    warmup_steps: int = Field(500, ge=0)
    max_grad_norm: float | None = Field(None, gt=0)


class AugmentConfig(_Strict):
    """Training-time augmentation of whole windows (validation sees the data as it is).

    ``translate_m``: each window's scene (every point's xyz, the gripper points included)
    and its action positions move by one shift drawn uniformly from
    ``[-translate_m, translate_m]`` per world axis. A rigid translation of everything the
    policy sees and does, so what it learns is where to go *relative to* the objects: the
    mug tree's branch hangs 0.5-6 cm lower on unseen trees than on any training tree, and a
    policy trained on absolute positions hangs unseen mugs at the training heights. Needs
    ``ee_pose`` actions in the points' frame (positions are 3 of each arm's 10 numbers); the
    action normalizer's position limits widen by the same range, so the served policy can
    reach the shifted targets. Off (zeros) by default.
    """

    translate_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def enabled(self) -> bool:
        return any(v > 0 for v in self.translate_m)


class EmaConfig(_Strict):
    """EMA decay ``1 - (1 + step / inv_gamma) ** -power`` clamped to [min_value, max_value]."""

    enabled: bool = True
    power: float = 0.75
    inv_gamma: float = 1.0
    min_value: float = 0.0
    max_value: float = 0.9999
    update_after_step: int = 0


class TrainConfig(_Strict):
    """Everything a training run depends on.

    ``policy`` overrides the ``preset``'s `PolicyConfig` (nested dict); ``fields`` are
    the `FieldsConfig` settings used to compute the inputs (``num_points`` there and in
    the policy must agree: it defaults to the policy's). ``references`` is a reference
    descriptor directory (`ReferenceDescriptors.load`).
    """

    preset: str = "small"
    policy: dict[str, Any] = Field(default_factory=dict)
    fields: dict[str, Any] = Field(default_factory=dict)
    references: str | None = None
    num_steps: int = Field(10000, gt=0)
    batch_size: int = Field(64, gt=0)
    val_fraction: float = Field(0.1, ge=0, lt=1)
    val_every: int = Field(500, gt=0)
    val_batches: int = Field(8, gt=0)
    checkpoint_every: int = Field(1000, gt=0)
    keep_step_checkpoints: bool = True
    log_every: int = Field(10, gt=0)
    seed: int = 0
    device: str = "auto"
    mixed_precision: Literal["auto", "no", "bf16"] = "auto"
    """``auto``: bfloat16 autocast on CUDA, none on CPU."""
    fields_batch_size: int = Field(8, gt=0)
    grad_accum_steps: int = Field(1, gt=0)
    """Micro-batches per optimizer step: each process runs ``batch_size / (world_size x
    grad_accum_steps)`` windows at a time and the gradients add up to the global batch's."""
    max_minutes: float | None = Field(None, gt=0)
    """Wall-clock budget of the training loop (from the start of `train`): the run stops at
    the first step boundary after it and saves the checkpoint and resumable state as at a
    normal end; ``--resume`` continues it."""
    optim: OptimConfig = Field(default_factory=OptimConfig)
    ema: EmaConfig = Field(default_factory=EmaConfig)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)

    # settings that may change between an interrupted run and its resumption
    RESUMABLE_CHANGES: ClassVar[frozenset[str]] = frozenset(
        {
            "val_every",
            "val_batches",
            "checkpoint_every",
            "log_every",
            "device",
            "keep_step_checkpoints",
            "grad_accum_steps",
            "max_minutes",
        }
    )

    def run_identity(self) -> dict[str, Any]:
        """The settings a resumed run must share with the run it continues."""
        d = self.model_dump(mode="json")
        return {k: v for k, v in d.items() if k not in self.RESUMABLE_CHANGES}


def load_train_config(spec: str | Path, **overrides: Any) -> TrainConfig:
    """A preset name (``tiny``, ``small``, ``gendp``) or a ``.yaml``/``.yml``/``.json`` file.

    A file may name ``base: PRESET`` to start from a preset; its keys override it. In a
    file, a relative ``references`` or ``fields.backbone.model`` that names a path beside
    the file is read from there (a committed report's config names its files relative to
    itself and still trains from any working directory); a hub id stays as it is.
    """
    path = Path(spec)
    if not path.suffix and (PRESET_DIR / f"{spec}.yaml").is_file():
        path = PRESET_DIR / f"{spec}.yaml"
    if not path.is_file():
        presets = sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))
        raise FileNotFoundError(f"config: {spec} is neither a file nor a preset {presets}")
    text = path.read_text()
    data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    data = data or {}
    if not isinstance(data, dict):
        raise ValueError(f"config: {path} must hold a mapping")
    _resolve_beside(data, path.parent)
    base = data.pop("base", None)
    if base is not None:
        merged = load_train_config(base).model_dump(mode="json")
        data = _merge(merged, data)
    data = _merge(data, overrides)
    return TrainConfig.model_validate(data)


def _resolve_beside(data: dict[str, Any], folder: Path) -> None:
    """Relative file paths of a config file made absolute against its folder, where they
    exist there (see :func:`load_train_config`)."""
    if "references" in data:
        data["references"] = path_beside(data["references"], folder)
    resolve_backbone_beside(data.get("fields") or {}, folder)


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
