"""Policy checkpoints: a directory of safetensors + JSON (never pickle).

Layout::

    DIR/model.safetensors       EMA weights of DiffusionPolicy (encoder.*, denoiser.*)
    DIR/references.safetensors  reference descriptors "descriptors" (M, C) float32 (optional)
    DIR/config.json             CheckpointConfig: policy architecture + horizons + action
                                space, cameras, image size, fields config, reference names,
                                normalizer, sha256 of both weight files, dataset/code hashes

`load_checkpoint` verifies the sha256 of every weight file, the config schema, and that
the weights match the architecture key by key, and raises `CheckpointError` naming the
file and what is wrong.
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

from gendp_server.policy.config import ActionSpace, PolicyConfig, preset_config
from gendp_server.policy.diffusion import DiffusionPolicy
from gendp_server.policy.normalizer import LinearNormalizer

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


def _fields_dict(fields: Any) -> dict[str, Any] | None:
    if fields is None:
        return None
    if isinstance(fields, BaseModel):
        return fields.model_dump(mode="json")
    if isinstance(fields, Mapping):
        return json.loads(json.dumps(dict(fields)))
    raise TypeError(f"fields: expected a FieldsConfig or dict, got {type(fields).__name__}")


def validate_fields_config(fields: dict[str, Any] | None) -> Any:
    """A `FieldsConfig` built from ``fields`` when `gendp_server.fields` is importable
    (raising `ValueError` naming the bad setting), else the dict itself."""
    if fields is None:
        return None
    try:
        from gendp_server.fields.config import FieldsConfig
    except ImportError:
        return fields
    try:
        return FieldsConfig.model_validate(fields)
    except ValidationError as e:
        raise ValueError(f"fields: {_format_validation(e)}") from e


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


def _reference_metadata(references: Any) -> dict[str, Any] | None:
    meta = getattr(references, "metadata", None)
    if callable(meta):
        return json.loads(json.dumps(meta()))
    return None


def _format_validation(e: ValidationError) -> str:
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


def save_checkpoint(
    out_dir: str | os.PathLike[str],
    model: DiffusionPolicy,
    *,
    cameras: Iterable[str],
    image_size: tuple[int, int],
    fields: Any = None,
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
        ref_meta = _reference_metadata(references)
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
    fields_dict = _fields_dict(fields)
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


class LoadedPolicy:
    """A checkpoint ready for inference.

    ``predict(point_inputs (B, To, K, 3+M)) -> (B, H, D) float32`` in data units (the full
    chunk; executed actions are ``[obs_horizon-1, obs_horizon-1+n_action_steps)``).
    Sampling noise comes from a generator seeded at load time, so a fresh load gives a
    reproducible sequence of chunks.
    """

    def __init__(
        self,
        config: CheckpointConfig,
        model: DiffusionPolicy,
        device: torch.device,
        references: tuple[list[str], np.ndarray] | None,
        path: Path,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.model = model
        self.device = device
        self.path = path
        self.reference_names: list[str] = references[0] if references else []
        self.references: np.ndarray | None = references[1] if references else None
        """(M, C) float32 reference descriptors, row i for ``reference_names[i]``."""
        self.generator = torch.Generator(device=device).manual_seed(seed)

    policy_config = property(lambda self: self.config.policy)
    action_space: ActionSpace = property(lambda self: self.config.policy.action_space)  # type: ignore[assignment]
    action_dim: int = property(lambda self: self.config.policy.action_dim)  # type: ignore[assignment]
    horizon: int = property(lambda self: self.config.policy.horizon)  # type: ignore[assignment]
    obs_horizon: int = property(lambda self: self.config.policy.obs_horizon)  # type: ignore[assignment]
    n_action_steps: int = property(lambda self: self.config.policy.n_action_steps)  # type: ignore[assignment]
    num_points: int = property(lambda self: self.config.policy.num_points)  # type: ignore[assignment]
    dt: float = property(lambda self: self.config.policy.dt)  # type: ignore[assignment]
    obs_interval_s: float = property(lambda self: self.config.policy.obs_interval_s)  # type: ignore[assignment]
    cameras: list[str] = property(lambda self: self.config.cameras)  # type: ignore[assignment]
    image_size: tuple[int, int] = property(lambda self: self.config.image_size)  # type: ignore[assignment]

    @property
    def num_inference_steps(self) -> int:
        return self.model.num_inference_steps

    def set_num_inference_steps(self, n: int) -> None:
        self.model.set_num_inference_steps(n)

    def reference_descriptors(self) -> Any:
        """`gendp_server.fields.references.ReferenceDescriptors` of this checkpoint, or None."""
        if self.references is None or self.config.references is None:
            return None
        from gendp_server.fields.references import FORMAT_VERSION, ReferenceDescriptors

        info = self.config.references
        meta = dict(info.metadata or {})
        meta.setdefault("format_version", FORMAT_VERSION)
        meta["names"] = list(self.reference_names)
        meta.setdefault("descriptor_space", info.descriptor_space)
        return ReferenceDescriptors.from_metadata(meta, self.references)

    def fields_config(self) -> Any:
        """`FieldsConfig` (when `gendp_server.fields` is importable) or the stored dict."""
        return validate_fields_config(self.config.fields)

    def predict(
        self,
        point_inputs: torch.Tensor | np.ndarray,
        generator: torch.Generator | None = None,
    ) -> np.ndarray:
        """``(B, To, K, 3+M)`` -> ``(B, H, D)`` float32 actions in data units."""
        x = torch.as_tensor(point_inputs, dtype=torch.float32).to(self.device)
        with torch.inference_mode():
            out = self.model.predict_actions(x, generator or self.generator)
        return out.float().cpu().numpy()

    def executed(self, chunk: np.ndarray) -> np.ndarray:
        """The executed part ``(..., n_action_steps, D)`` of a full chunk ``(..., H, D)``."""
        s = self.obs_horizon - 1
        return chunk[..., s : s + self.n_action_steps, :]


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
        raise CheckpointError(cfg_path, _format_validation(e)) from e


def _read_safetensors(path: Path, expect_sha256: str) -> tuple[dict[str, torch.Tensor], dict]:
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


def load_checkpoint(
    path: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    num_inference_steps: int | None = None,
    seed: int = 0,
    backend: Literal["torch", "onnx"] = "torch",
    onnx_dir: str | os.PathLike[str] | None = None,
) -> LoadedPolicy:
    """Load a checkpoint directory for inference (EMA weights, eval mode, on ``device``).

    ``backend="onnx"`` (CPU only) runs the denoiser (and the DP3 encoder) in ONNX Runtime,
    exported on first use into ``onnx_dir`` (default ``DIR/onnx``, or a per-user cache
    directory when the checkpoint is read-only) and reused while ``model_sha256`` matches.
    """
    d = Path(path)
    cfg = read_checkpoint_config(d)
    state, meta = _read_safetensors(d / MODEL_FILE, cfg.model_sha256)
    if meta.get("format") != FORMAT:
        raise CheckpointError(d / MODEL_FILE, f"metadata format={meta.get('format')!r}")
    try:
        normalizer = LinearNormalizer.from_dict(cfg.normalizer)
        model = DiffusionPolicy(cfg.policy, normalizer)
    except (ValueError, KeyError) as e:
        raise CheckpointError(d / CONFIG_FILE, f"normalizer/policy: {e}") from e
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    )
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")
        if wrong:
            parts.append(f"shape mismatch {wrong[:5]}")
        raise CheckpointError(
            d / MODEL_FILE,
            "weights do not match the architecture in config.json: " + "; ".join(parts),
        )
    model.load_state_dict(state, strict=True)
    refs = None
    if cfg.references is not None:
        ref_state, ref_meta = _read_safetensors(d / cfg.references.file, cfg.references.sha256)
        arr = ref_state.get("descriptors")
        if arr is None or tuple(arr.shape) != (len(cfg.references.names), cfg.references.dim):
            raise CheckpointError(
                d / cfg.references.file,
                f"descriptors shape {None if arr is None else tuple(arr.shape)} != "
                f"({len(cfg.references.names)}, {cfg.references.dim})",
            )
        refs = (list(cfg.references.names), arr.float().numpy())
    try:
        validate_fields_config(cfg.fields)
    except ValueError as e:
        raise CheckpointError(d / CONFIG_FILE, str(e)) from e
    dev = torch.device(device)
    model.to(dev).eval()
    if backend == "onnx":
        if dev.type != "cpu":
            raise ValueError(f"backend='onnx' runs on the CPU only, device={dev}")
        from gendp_server.policy.onnx_runtime import export_onnx, onnx_export_matches, use_onnx

        target = Path(onnx_dir) if onnx_dir is not None else d / "onnx"
        if onnx_dir is None and not os.access(d, os.W_OK):
            target = Path.home() / ".cache" / "gendp" / "onnx" / cfg.model_sha256[:16]
        if not onnx_export_matches(target, cfg.model_sha256):
            export_onnx(model, target, cfg.model_sha256)
        use_onnx(model, target, threads=torch.get_num_threads())
    elif backend != "torch":
        raise ValueError(f"backend: {backend!r} is not 'torch' or 'onnx'")
    if num_inference_steps is not None:
        try:
            model.set_num_inference_steps(num_inference_steps)
        except ValueError as e:
            raise ValueError(f"num_inference_steps: {e}") from e
    return LoadedPolicy(cfg, model, dev, refs, d, seed=seed)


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
    fields: Any = None,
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
        raise ValueError(_format_validation(e)) from e
    if action_limits is None:
        lo, hi = DEFAULT_ACTION_LIMITS[action_space]
        arms = config.num_arms
        action_limits = (np.array(lo * arms), np.array(hi * arms))
    normalizer = LinearNormalizer(*action_limits)
    torch.manual_seed(seed)
    model = DiffusionPolicy(config, normalizer)
    if fields is None:
        try:
            from gendp_server.fields.config import FieldsConfig

            fields = FieldsConfig(num_points=config.num_points)
        except ImportError:
            fields = None
    fields_dict = _fields_dict(fields)
    if references is None and m > 0:
        space = ((fields_dict or {}).get("backbone") or {}).get("kind", "random")
        dim = reference_dim or (3 if space == "rgb" else 384)
        gen = torch.Generator().manual_seed(seed)
        vecs = torch.randn(m, dim, generator=gen)
        vecs = (vecs / vecs.norm(dim=-1, keepdim=True)).numpy()
        names = [f"reference_{i}" for i in range(m)]
        try:
            from gendp_server.fields.references import ReferenceDescriptors

            references = ReferenceDescriptors(names=names, descriptors=vecs, descriptor_space=space)
        except ImportError:
            references = (names, vecs)
    return save_checkpoint(
        out_dir,
        model,
        cameras=cameras,
        image_size=image_size,
        fields=fields_dict,
        references=references,
        training={"random_weights": True, "preset": preset, "seed": seed},
    )
