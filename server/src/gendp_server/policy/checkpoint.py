"""Policy checkpoints: a directory of safetensors + JSON (never pickle).

Layout::

    DIR/model.safetensors       EMA weights of DiffusionPolicy (encoder.*, denoiser.*)
    DIR/references.safetensors  reference descriptors "descriptors" (M, C) float32 (optional)
    DIR/config.json             CheckpointConfig: policy architecture + horizons + action
                                space, cameras, image size, fields config, reference names,
                                normalizer, sha256 of both weight files, dataset/code hashes

This module is the format: the schema, hashing, atomic writes and checked reads.
`gendp_server.policy.loaded.load_checkpoint` builds a `LoadedPolicy` from it;
`gendp_server.policy.testing.create_random_checkpoint` makes random-weight ones.
Every read raises `CheckpointError` naming the file and what is wrong.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from gendp_server.fields.config import FieldsConfig
from gendp_server.policy.config import PolicyConfig
from gendp_server.policy.diffusion import DiffusionPolicy

FORMAT = "gendp-policy-checkpoint"
FORMAT_VERSION = 1
MODEL_FILE = "model.safetensors"
REFERENCES_FILE = "references.safetensors"
CONFIG_FILE = "config.json"


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing, truncated, corrupted or does not match its config."""

    def __init__(self, path: str | os.PathLike[str], message: str) -> None:
        self.path = str(path)
        super().__init__(f"{self.path}: {message}")


class ReferenceInfo(BaseModel):
    """Where the reference descriptors are and what they are called (row i = names[i])."""

    model_config = ConfigDict(extra="forbid")
    names: list[str]
    dim: int = Field(gt=0)
    file: str = REFERENCES_FILE
    sha256: str
    descriptor_space: str = "unknown"
    """The backbone's descriptor space the references were made in (e.g. ``rgb``)."""
    metadata: dict[str, Any] | None = None
    """`ReferenceDescriptors.metadata()` (names, space, model, sources) when known."""


class CheckpointConfig(BaseModel):
    """Contents of ``config.json``."""

    model_config = ConfigDict(extra="forbid")
    format: Literal["gendp-policy-checkpoint"] = FORMAT
    format_version: int = FORMAT_VERSION
    policy: PolicyConfig
    cameras: list[str] = Field(min_length=1)
    image_size: tuple[int, int]
    """(height, width) of the camera images the policy was trained on."""
    fields: dict[str, Any] | None = None
    """`gendp_server.fields.FieldsConfig.model_dump()` used to make the training inputs."""
    references: ReferenceInfo | None = None
    normalizer: dict[str, Any]
    model_sha256: str
    dataset_hash: str | None = None
    code_hash: str = ""
    created: str = ""
    training: dict[str, Any] = Field(default_factory=dict)
    """Free-form training facts (step, epoch, losses, train config)."""

    @model_validator(mode="after")
    def _consistent(self) -> CheckpointConfig:
        m = self.policy.num_fields
        if self.references is not None and len(self.references.names) != m:
            raise ValueError(
                f"references.names has {len(self.references.names)} entries but "
                f"policy.num_fields={m}"
            )
        if self.fields is not None and "num_points" in self.fields:
            if self.fields["num_points"] != self.policy.num_points:
                raise ValueError(
                    f"fields.num_points={self.fields['num_points']} != "
                    f"policy.num_points={self.policy.num_points}"
                )
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras: duplicate names {self.cameras}")
        if min(self.image_size) <= 0:
            raise ValueError(f"image_size: {self.image_size} must be positive (H, W)")
        return self


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def code_hash() -> str:
    """sha256 over the source of the policy and fields packages (what inputs and weights mean)."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in ("policy", "fields"):
        for p in sorted((root / pkg).glob("**/*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def fields_as_dict(fields: FieldsConfig | Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The JSON form of a `FieldsConfig` (or of a dict of its settings) for ``config.json``."""
    if fields is None:
        return None
    if isinstance(fields, BaseModel):
        return fields.model_dump(mode="json")
    if isinstance(fields, Mapping):
        return json.loads(json.dumps(dict(fields)))
    raise TypeError(f"fields: expected a FieldsConfig or dict, got {type(fields).__name__}")


def validate_fields_config(fields: Mapping[str, Any] | None) -> FieldsConfig | None:
    """The `FieldsConfig` stored as ``fields`` (raises `ValueError` naming the bad setting)."""
    if fields is None:
        return None
    try:
        return FieldsConfig.model_validate(dict(fields))
    except ValidationError as e:
        raise ValueError(f"fields: {format_validation_error(e)}") from e


def as_references(references: Any) -> tuple[list[str], np.ndarray] | None:
    """Normalize reference descriptors to ``(names, (M, C) float32)``.

    Accepts ``None``, ``{name: (C,)}``, ``(names, (M, C))`` or an object with ``names``
    and one of ``descriptors`` / ``vectors`` / ``features`` (`ReferenceDescriptors`).
    """
    if references is None:
        return None
    if isinstance(references, Mapping) and "descriptors" in references and "names" in references:
        references = (references["names"], references["descriptors"])
    if isinstance(references, Mapping):
        names = [str(n) for n in references]
        arr = np.stack([np.asarray(v, dtype=np.float32).reshape(-1) for v in references.values()])
    elif isinstance(references, tuple) and len(references) == 2:
        names, arr = list(map(str, references[0])), np.asarray(references[1], dtype=np.float32)
    else:
        names = list(map(str, references.names))
        for attr in ("descriptors", "vectors", "features"):
            if hasattr(references, attr):
                value = getattr(references, attr)
                arr = (
                    value.detach().cpu().numpy() if torch.is_tensor(value) else np.asarray(value)
                ).astype(np.float32)
                break
        else:
            raise TypeError("references: object has names but no descriptors/vectors/features")
    if arr.ndim != 2 or arr.shape[0] != len(names):
        raise ValueError(f"references: {len(names)} names but descriptors of shape {arr.shape}")
    return names, np.ascontiguousarray(arr)


def reference_metadata(references: Any) -> dict[str, Any] | None:
    meta = getattr(references, "metadata", None)
    if callable(meta):
        return json.loads(json.dumps(meta()))
    return None


def format_validation_error(e: ValidationError) -> str:
    """Pydantic errors as one line: ``loc: message; ...``."""
    return "; ".join(
        f"{'.'.join(str(x) for x in err['loc']) or '(root)'}: {err['msg']}" for err in e.errors()
    )


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    _publish(tmp, path)


def _publish(tmp: Path, path: Path) -> None:
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


LEARNED_BACKBONE_DIR = "backbone"
"""Where a checkpoint keeps the ``learned`` backbone it was trained with (its fields
config names it relative to the checkpoint, so the checkpoint is one movable directory)."""


def _bundle_learned_backbone(fields: dict[str, Any] | None, out: Path) -> dict[str, Any] | None:
    """Copy a ``learned`` backbone's two files into ``out/backbone`` and name it there."""
    backbone = (fields or {}).get("backbone") or {}
    if backbone.get("kind") != "learned" or not backbone.get("model"):
        return fields
    from gendp_server.fields.backbones import learned_weights_dir
    from gendp_server.fields.descriptor_net import META_FILE, WEIGHTS_FILE

    src = learned_weights_dir(backbone["model"])
    dst = out / LEARNED_BACKBONE_DIR
    if not src.is_absolute():
        if (out / src / WEIGHTS_FILE).is_file():
            return fields  # already relative to this checkpoint (re-saving one)
        src = src.resolve()  # relative to the working directory, as the config was written
    if src == dst.resolve():
        return {**fields, "backbone": {**backbone, "model": LEARNED_BACKBONE_DIR}}
    dst.mkdir(parents=True, exist_ok=True)
    for name in (WEIGHTS_FILE, META_FILE):
        if not (src / name).is_file():
            raise FileNotFoundError(f"fields.backbone.model: {src / name} does not exist")
        tmp = dst / (name + ".tmp")
        tmp.write_bytes((src / name).read_bytes())
        _publish(tmp, dst / name)
    return {**fields, "backbone": {**backbone, "model": LEARNED_BACKBONE_DIR}}


def save_checkpoint(
    out_dir: str | os.PathLike[str],
    model: DiffusionPolicy,
    *,
    cameras: Iterable[str],
    image_size: tuple[int, int],
    fields: FieldsConfig | Mapping[str, Any] | None = None,
    references: Any = None,
    dataset_hash: str | None = None,
    training: dict[str, Any] | None = None,
) -> Path:
    """Write ``model``'s weights (pass the EMA model) and config into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()
    }
    tmp = out / (MODEL_FILE + ".tmp")
    save_file(state, str(tmp), metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION)})
    _publish(tmp, out / MODEL_FILE)
    ref_info = None
    refs = as_references(references)
    if refs is not None:
        names, arr = refs
        ref_meta = reference_metadata(references)
        tmp = out / (REFERENCES_FILE + ".tmp")
        save_file(
            {"descriptors": torch.from_numpy(arr)},
            str(tmp),
            metadata={"names": json.dumps(names), "references": json.dumps(ref_meta)},
        )
        _publish(tmp, out / REFERENCES_FILE)
        ref_info = ReferenceInfo(
            names=names,
            dim=int(arr.shape[1]),
            sha256=sha256_file(out / REFERENCES_FILE),
            descriptor_space=str((ref_meta or {}).get("descriptor_space", "unknown")),
            metadata=ref_meta,
        )
    elif (out / REFERENCES_FILE).exists():
        (out / REFERENCES_FILE).unlink()
    fields_dict = _bundle_learned_backbone(fields_as_dict(fields), out)
    validate_fields_config(fields_dict)
    cfg = CheckpointConfig(
        policy=model.config,
        cameras=list(cameras),
        image_size=(int(image_size[0]), int(image_size[1])),
        fields=fields_dict,
        references=ref_info,
        normalizer=model.normalizer.to_dict(),
        model_sha256=sha256_file(out / MODEL_FILE),
        dataset_hash=dataset_hash,
        code_hash=code_hash(),
        created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        training=training or {},
    )
    _atomic_write_bytes(out / CONFIG_FILE, cfg.model_dump_json(indent=2).encode())
    return out


def read_checkpoint_config(path: str | os.PathLike[str]) -> CheckpointConfig:
    """Parse and validate ``DIR/config.json``."""
    d = Path(path)
    if not d.is_dir():
        raise CheckpointError(d, "not a checkpoint directory (does not exist or is a file)")
    cfg_path = d / CONFIG_FILE
    if not cfg_path.is_file():
        raise CheckpointError(d, f"{CONFIG_FILE} is missing")
    try:
        raw = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(cfg_path, f"not valid JSON (truncated or corrupted?): {e}") from e
    if not isinstance(raw, dict):
        raise CheckpointError(cfg_path, "expected a JSON object")
    if raw.get("format") != FORMAT:
        raise CheckpointError(cfg_path, f"format={raw.get('format')!r}, expected {FORMAT!r}")
    if raw.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            cfg_path,
            f"format_version={raw.get('format_version')!r} is not supported "
            f"(this code reads {FORMAT_VERSION})",
        )
    try:
        return CheckpointConfig.model_validate(raw)
    except ValidationError as e:
        raise CheckpointError(cfg_path, format_validation_error(e)) from e


def read_safetensors(path: Path, expect_sha256: str) -> tuple[dict[str, torch.Tensor], dict]:
    """Tensors and metadata of ``path`` after checking its sha256 against ``config.json``."""
    if not path.is_file():
        raise CheckpointError(path, "file is missing")
    actual = sha256_file(path)
    if actual != expect_sha256:
        raise CheckpointError(
            path,
            f"sha256 {actual[:12]}... does not match config.json ({expect_sha256[:12]}...): "
            "the file is truncated, corrupted or from another checkpoint",
        )
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            return {k: f.get_tensor(k) for k in f.keys()}, meta
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(path, f"not a readable safetensors file: {e}") from e
