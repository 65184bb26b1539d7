"""ONNX export of the encoder and denoiser, and ONNX Runtime modules that stand in for them.

On small CPUs ONNX Runtime runs the U-Net about 3x faster than eager torch at batch 1.
`export_onnx` writes ``encoder.onnx`` (DP3 encoder only: PointNet++'s sampling loop stays
in torch) and ``denoiser.onnx`` plus ``export.json`` naming the ``model_sha256`` they were
made from; `use_onnx` swaps the modules of a `DiffusionPolicy` for ORT sessions, so the
sampling loop (diffusers scheduler) is the same code for both backends.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from gendp_server.policy.config import DP3EncoderConfig
from gendp_server.policy.diffusion import DiffusionPolicy

EXPORT_FILE = "export.json"


class _OrtModule(nn.Module):
    """An ONNX Runtime session called like the module it replaces (CPU tensors in and out)."""

    def __init__(self, path: Path, input_names: list[str], threads: int | None) -> None:
        super().__init__()
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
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


def export_onnx(model: DiffusionPolicy, out_dir: str | os.PathLike[str], model_sha256: str) -> Path:
    """Write ``denoiser.onnx`` (and ``encoder.onnx`` for the DP3 encoder) into ``out_dir``."""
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
            opset_version=17,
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
                opset_version=17,
                dynamo=False,
            )
    (out / EXPORT_FILE).write_text(
        json.dumps({"model_sha256": model_sha256, "encoder": has_encoder}, indent=2)
    )
    return out


def onnx_export_matches(out_dir: Path, model_sha256: str) -> bool:
    meta = out_dir / EXPORT_FILE
    if not meta.is_file() or not (out_dir / "denoiser.onnx").is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("model_sha256") == model_sha256
    except json.JSONDecodeError:
        return False


def use_onnx(model: DiffusionPolicy, onnx_dir: Path, threads: int | None = None) -> DiffusionPolicy:
    """Replace ``model.denoiser`` (and the DP3 encoder) with ONNX Runtime sessions."""
    model.denoiser = _OrtModule(
        onnx_dir / "denoiser.onnx", ["sample", "timestep", "global_cond"], threads
    )
    if (onnx_dir / "encoder.onnx").is_file() and isinstance(model.config.encoder, DP3EncoderConfig):
        out_dim = model.encoder.out_dim
        model.encoder = _OrtModule(onnx_dir / "encoder.onnx", ["points"], threads)
        model.encoder.out_dim = out_dim
    return model


def attach_onnx(
    model: DiffusionPolicy,
    checkpoint_dir: Path,
    model_sha256: str,
    onnx_dir: str | os.PathLike[str] | None = None,
) -> DiffusionPolicy:
    """Run ``model``'s denoiser (and DP3 encoder) in ONNX Runtime on the CPU.

    The export is made on first use into ``onnx_dir`` (default ``checkpoint_dir/onnx``, or
    a per-user cache directory when the checkpoint is read-only) and reused while its
    ``model_sha256`` matches.
    """
    target = Path(onnx_dir) if onnx_dir is not None else checkpoint_dir / "onnx"
    if onnx_dir is None and not os.access(checkpoint_dir, os.W_OK):
        target = Path.home() / ".cache" / "gendp" / "onnx" / model_sha256[:16]
    if not onnx_export_matches(target, model_sha256):
        export_onnx(model, target, model_sha256)
    return use_onnx(model, target, threads=torch.get_num_threads())
