"""ONNX export of the encoder and denoiser, and ONNX Runtime modules that stand in for them.

On small CPUs ONNX Runtime runs the U-Net about 3x faster than eager torch at batch 1.
`export_onnx` writes ``encoder.onnx`` (DP3 encoder only: PointNet++'s sampling loop stays
in torch) and ``denoiser.onnx`` plus ``export.json``; `use_onnx` swaps the modules of a
`DiffusionPolicy` for ORT sessions, so the sampling loop is the same code for both backends.

Exports live in a cache (`attach_onnx`), never beside the checkpoint (which may be a
read-only mount): ``<cache>/onnx/<model sha256[:12]>-<key[:12]>/``, the key hashing
everything the graph depends on (`export_key`: the weights' sha256, the policy config, the
torch exporter, onnx and onnxruntime versions, the opset and this module's format). A
cached export is reused only when its ``export.json`` has the same key and its files the
sha256 recorded there; it is written into a temporary directory and renamed into place, so
two servers exporting at once never see half an export.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from gendp_server.policy.checkpoint import sha256_file
from gendp_server.policy.config import DP3EncoderConfig
from gendp_server.policy.diffusion import DiffusionPolicy

EXPORT_FILE = "export.json"
EXPORT_FORMAT = 2
"""Bumped whenever `export_onnx` changes what it writes (part of the cache key)."""
OPSET = 17


class _OrtModule(nn.Module):
    """An ONNX Runtime session called like the module it replaces (CPU tensors in and out)."""

    def __init__(self, path: Path, input_names: list[str], threads: int | None) -> None:
        super().__init__()
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        # The server interleaves torch (fields) and this session (policy) on the same cores:
        # ONNX Runtime's worker threads spin after each run by default and take the cores
        # torch's next stage needs. Measured on 2 cores, 2 threads, demo checkpoint: fields
        # 46 ms / policy 55 ms spinning, 20 / 25 ms not (bench/demo_serving.py).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.input_names = input_names

    def forward(self, *args: torch.Tensor | int) -> torch.Tensor:
        feeds = {}
        for name, a in zip(self.input_names, args):
            t = torch.as_tensor(a)
            if name == "timestep":
                t = t.reshape(-1).to(torch.int64)
            elif t.dtype != torch.float32:
                t = t.float()
            feeds[name] = t.detach().cpu().numpy()
        if "timestep" in feeds and "sample" in feeds:
            feeds["timestep"] = np.broadcast_to(
                feeds["timestep"], (feeds["sample"].shape[0],)
            ).copy()
        return torch.from_numpy(self.session.run(None, feeds)[0])


def export_onnx(
    model: DiffusionPolicy,
    out_dir: str | os.PathLike[str],
    model_sha256: str,
    key: dict[str, Any] | None = None,
) -> Path:
    """Write ``denoiser.onnx`` (and ``encoder.onnx`` for the DP3 encoder) into ``out_dir``,
    with ``export.json`` recording ``key`` (default: `export_key`) and the files' sha256."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = model.config
    model = model.cpu().eval()
    g = model.encoder.out_dim * cfg.obs_horizon
    sample = torch.zeros(1, cfg.horizon, cfg.action_dim)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model.denoiser,
            (sample, torch.zeros(1, dtype=torch.int64), torch.zeros(1, g)),
            str(out / "denoiser.onnx"),
            input_names=["sample", "timestep", "global_cond"],
            output_names=["out"],
            dynamic_axes={"sample": {0: "B"}, "timestep": {0: "B"}, "global_cond": {0: "B"}},
            opset_version=OPSET,
            dynamo=False,
        )
        has_encoder = isinstance(cfg.encoder, DP3EncoderConfig)
        if has_encoder:
            torch.onnx.export(
                model.encoder,
                (torch.zeros(2, cfg.num_points, cfg.in_channels),),
                str(out / "encoder.onnx"),
                input_names=["points"],
                output_names=["features"],
                dynamic_axes={"points": {0: "N", 1: "K"}},
                opset_version=OPSET,
                dynamo=False,
            )
    files = ["denoiser.onnx"] + (["encoder.onnx"] if has_encoder else [])
    meta = {
        "key": key if key is not None else export_key(model, model_sha256),
        "model_sha256": model_sha256,
        "encoder": has_encoder,
        "files": {f: sha256_file(out / f) for f in files},
    }
    (out / EXPORT_FILE).write_text(json.dumps(meta, indent=2))
    return out


def _version(module: str) -> str:
    try:
        return str(__import__(module).__version__)
    except Exception:  # noqa: BLE001 - a missing package is part of the key, not an error
        return "absent"


def export_key(model: DiffusionPolicy, model_sha256: str) -> dict[str, Any]:
    """Everything an export depends on; two loads share an export only when all agree."""
    policy = json.dumps(model.config.model_dump(mode="json"), sort_keys=True)
    return {
        "format": EXPORT_FORMAT,
        "model_sha256": model_sha256,
        "policy_config_sha256": hashlib.sha256(policy.encode()).hexdigest(),
        "torch": torch.__version__,
        "onnx": _version("onnx"),
        "onnxruntime": _version("onnxruntime"),
        "opset": OPSET,
    }


def onnx_export_matches(out_dir: Path, key: dict[str, Any]) -> bool:
    """``out_dir`` holds a complete export made with ``key`` (files checked by sha256)."""
    meta_path = out_dir / EXPORT_FILE
    if not meta_path.is_file():
        return False
    try:
        meta = json.loads(meta_path.read_text())
        files = meta["files"]
        return (
            meta.get("key") == key
            and "denoiser.onnx" in files
            and all(sha256_file(out_dir / f) == h for f, h in files.items())
        )
    except (OSError, ValueError, KeyError, TypeError):
        return False


def use_onnx(model: DiffusionPolicy, onnx_dir: Path, threads: int | None = None) -> DiffusionPolicy:
    """Replace ``model.denoiser`` (and the DP3 encoder) with ONNX Runtime sessions."""
    denoiser = _OrtModule(
        onnx_dir / "denoiser.onnx", ["sample", "timestep", "global_cond"], threads
    )
    encoder = None
    if (onnx_dir / "encoder.onnx").is_file() and isinstance(model.config.encoder, DP3EncoderConfig):
        encoder = _OrtModule(onnx_dir / "encoder.onnx", ["points"], threads)
        encoder.out_dim = model.encoder.out_dim
    model.denoiser = denoiser
    if encoder is not None:
        model.encoder = encoder
    return model


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/gendp`` (or ``~/.cache/gendp``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gendp"


def writable_cache_dir(preferred: str | os.PathLike[str] | None = None) -> Path:
    """``preferred`` (default `default_cache_dir`) when a file can be written there, else a
    per-user directory in the system's temporary directory; `OSError` when neither is."""
    candidates = [Path(preferred) if preferred is not None else default_cache_dir()]
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    candidates.append(Path(tempfile.gettempdir()) / f"gendp-cache-{uid}")
    errors = []
    for c in candidates:
        try:
            c.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=c, prefix=".probe-"):
                pass
            return c
        except OSError as e:
            errors.append(f"{c}: {e}")
    raise OSError("no writable cache directory: " + "; ".join(errors))


@dataclass(frozen=True)
class OnnxExport:
    """Where a model's export is and whether it was reused from the cache."""

    directory: Path
    reused: bool


def cached_export(
    model: DiffusionPolicy, model_sha256: str, cache_dir: str | os.PathLike[str] | None = None
) -> OnnxExport:
    """The export of ``model`` in the cache (`writable_cache_dir` of ``cache_dir``), made
    now unless an export with the same `export_key` is there."""
    key = export_key(model, model_sha256)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
    root = writable_cache_dir(cache_dir) / "onnx"
    target = root / f"{model_sha256[:12]}-{digest[:12]}"
    if onnx_export_matches(target, key):
        return OnnxExport(target, reused=True)
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=".export-"))
    try:
        export_onnx(model, tmp, model_sha256, key)
        if target.exists() and not onnx_export_matches(target, key):
            shutil.rmtree(target, ignore_errors=True)  # stale or broken: replaced
        try:
            tmp.rename(target)
        except OSError:
            if not onnx_export_matches(target, key):  # not another process's export
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return OnnxExport(target, reused=False)


def attach_onnx(
    model: DiffusionPolicy,
    model_sha256: str,
    cache_dir: str | os.PathLike[str] | None = None,
    onnx_dir: str | os.PathLike[str] | None = None,
) -> OnnxExport:
    """Run ``model``'s denoiser (and DP3 encoder) in ONNX Runtime on the CPU, from the
    cached export (`cached_export`) or, given ``onnx_dir``, from the export there (made
    when missing or made from other weights or versions)."""
    if onnx_dir is not None:
        target, key = Path(onnx_dir), export_key(model, model_sha256)
        reused = onnx_export_matches(target, key)
        if not reused:
            export_onnx(model, target, model_sha256, key)
        export = OnnxExport(target, reused)
    else:
        export = cached_export(model, model_sha256, cache_dir)
    use_onnx(model, export.directory, threads=torch.get_num_threads())
    return export
