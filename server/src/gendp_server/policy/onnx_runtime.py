"""ONNX export of the encoder and denoiser, and ONNX Runtime modules that stand in for them.

On small CPUs ONNX Runtime runs the U-Net about 3x faster than eager torch at batch 1.
`export_onnx` writes ``encoder.onnx`` (DP3 encoder only: PointNet++'s sampling loop stays
in torch) and ``denoiser.onnx`` plus ``export.json``; `use_onnx` swaps the modules of a
`DiffusionPolicy` for ORT sessions, so the sampling loop is the same code for both backends.

RTC's guidance needs the denoiser's vector-Jacobian product, which ONNX Runtime cannot take
(no autograd). `export_denoiser_vjp` writes ``denoiser_vjp.onnx``: the forward and backward
pass traced into one graph of plain operators (``torch.func.vjp`` under ``make_fx``, the
input gradient of each convolution written as the transposed convolution, exported by
torch's dynamo exporter) and checked against torch's autograd before it is kept. It is
made only for a server whose prefix mode is ``rtc`` (``vjp=True``), in the same cache
directory. Measured on the demo checkpoint, one thread: 6.0 ms per denoising step against
24 ms for torch's forward and backward (a batch-dynamic trace of the same graph; the batch-1
trace was timed per chunk only: 66 ms against 163 ms, on a loaded box).

Exports live in a cache (`attach_onnx`), never beside the checkpoint (which may be a
read-only mount): ``<cache>/onnx/<model sha256[:12]>-<key[:12]>/``, the key hashing
everything the graph depends on (`export_key`: the weights' sha256, the policy config, the
torch exporter, onnx and onnxruntime versions, the opset and this module's format). A
cached export is reused only when its ``export.json`` has the same key and its files the
sha256 recorded there; it is written into a temporary directory and renamed into place, so
two servers exporting at once never see half an export.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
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
VJP_FILE = "denoiser_vjp.onnx"
VJP_OPSET = 18
VJP_INPUTS = ["sample", "timestep", "global_cond", "target", "weights", "c_x", "c_out"]
VJP_TOLERANCE = 1e-4
"""Largest |onnx - torch| of the exported VJP graph's outputs on the export check inputs."""


class _OrtModule(nn.Module):
    """An ONNX Runtime session called like the module it replaces (CPU tensors in and out)."""

    def __init__(self, path: Path, input_names: list[str], threads: int | None) -> None:
        super().__init__()
        from gendp_server.onnx_session import cpu_session

        self.session = cpu_session(path, threads)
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
    vjp: bool = False,
) -> Path:
    """Write ``denoiser.onnx`` (and ``encoder.onnx`` for the DP3 encoder; with ``vjp``,
    ``denoiser_vjp.onnx``) into ``out_dir``, with ``export.json`` recording ``key``
    (default: `export_key`) and the files' sha256."""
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
    if vjp:
        export_denoiser_vjp(model, out / VJP_FILE)
        files.append(VJP_FILE)
    meta = {
        "key": key if key is not None else export_key(model, model_sha256),
        "model_sha256": model_sha256,
        "encoder": has_encoder,
        "files": {f: sha256_file(out / f) for f in files},
    }
    (out / EXPORT_FILE).write_text(json.dumps(meta, indent=2))
    return out


class _OrtVjp:
    """``denoiser_vjp.onnx`` called as `DiffusionPolicy.denoiser_vjp`:
    ``(x, t, cond, y, w, c_x, c_out) -> (output, x0, (dx0/dx)^T (w (y - x0)))``."""

    def __init__(self, path: Path, threads: int | None) -> None:
        self.module = _OrtModule(path, VJP_INPUTS, threads)

    def __call__(
        self,
        x: torch.Tensor,
        t: torch.Tensor | int,
        cond: torch.Tensor,
        y: torch.Tensor,
        w: torch.Tensor,
        c_x: float,
        c_out: float,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b = x.shape[0]
        t = torch.as_tensor(t).reshape(-1).to(torch.int64).expand(b).numpy()
        inputs = [a.detach().float().cpu().numpy() for a in
                  (x, cond, y.expand_as(x), w.expand(b, x.shape[1], 1))]  # fmt: skip
        cx, co = np.array([c_x], np.float32), np.array([c_out], np.float32)
        rows = []
        for i in range(b):  # the graph is traced at batch 1
            xi, ci, yi, wi = (a[i : i + 1] for a in inputs)
            feeds = {"sample": xi, "timestep": t[i : i + 1].copy(), "global_cond": ci,
                     "target": yi, "weights": wi, "c_x": cx, "c_out": co}  # fmt: skip
            rows.append(self.module.session.run(None, feeds))
        out, x0, vjp = (torch.from_numpy(np.concatenate(r)) for r in zip(*rows))
        return out, x0, vjp


def _vjp_function(denoiser: nn.Module):  # noqa: ANN202 - a traced closure
    def guided(
        x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, y: torch.Tensor,
        w: torch.Tensor, c_x: torch.Tensor, c_out: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
        def x0_of(xx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            out = denoiser(xx, t, cond)
            return c_x * xx + c_out * out, out

        with torch.enable_grad():
            x0, pull, out = torch.func.vjp(x0_of, x, has_aux=True)
            (vjp,) = pull(w * (y - x0))
        return out, x0, vjp

    return guided


def _conv_input_grad(
    grad_out: torch.Tensor, inp: torch.Tensor, weight: torch.Tensor, bias_sizes: object,
    stride: list[int], padding: list[int], dilation: list[int], transposed: bool,
    output_padding: list[int], groups: int, mask: list[bool],
) -> tuple[torch.Tensor, None, None]:  # fmt: skip
    """``aten.convolution_backward`` for the input only, as the adjoint convolution (the
    exporters know no backward operators; weights and biases are constants here)."""
    if mask[1] or mask[2]:
        raise NotImplementedError("only the input gradient of a convolution is exported")
    aten = torch.ops.aten
    n = inp.dim() - 2
    if transposed:
        gi = aten.convolution.default(
            grad_out, weight, None, stride, padding, dilation, False, [0] * n, groups
        )
    else:
        extra = []
        for i in range(n):
            k = weight.shape[2 + i]
            size = (grad_out.shape[2 + i] - 1) * stride[i] - 2 * padding[i]
            extra.append(inp.shape[2 + i] - (size + dilation[i] * (k - 1) + 1))
        gi = aten.convolution.default(
            grad_out, weight, None, stride, padding, dilation, True, extra, groups
        )
    return gi, None, None


def export_denoiser_vjp(model: DiffusionPolicy, path: str | os.PathLike[str]) -> Path:
    """Write the denoiser's forward + VJP graph (`_OrtVjp`'s inputs and outputs) to
    ``path`` and check it against torch's autograd on seeded inputs (`ValueError` past
    `VJP_TOLERANCE`). Needs ``onnxscript`` (torch's dynamo exporter)."""
    from torch.fx.experimental.proxy_tensor import make_fx

    cfg = model.config
    model = model.cpu().eval()
    den = model.denoiser
    g = model.encoder.out_dim * cfg.obs_horizon
    gen = torch.Generator().manual_seed(0)

    def example(b: int) -> tuple[torch.Tensor, ...]:
        return (
            torch.randn(b, cfg.horizon, cfg.action_dim, generator=gen),
            torch.randint(0, cfg.noise.num_train_timesteps, (b,), generator=gen),
            torch.randn(b, g, generator=gen),
            torch.randn(b, cfg.horizon, cfg.action_dim, generator=gen),
            torch.rand(b, cfg.horizon, 1, generator=gen),
            torch.tensor([0.7]),
            torch.tensor([-0.4]),
        )

    fn = _vjp_function(den)
    # traced at batch 1 with real shapes (a symbolic batch made the export 3-4x slower:
    # measured 45 s against 13 s for the tiny preset); `_OrtVjp` runs a batch row by row
    args = example(1)
    table = {torch.ops.aten.convolution_backward.default: _conv_input_grad}
    graph = make_fx(fn, tracing_mode="real", decomposition_table=table)(*args)
    out = Path(path)
    quiet = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch.fx")]
    levels = [q.level for q in quiet]
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        for q in quiet:  # the exporter's progress lines and absent-torchvision notes
            q.setLevel(logging.ERROR)
        try:
            torch.onnx.export(
                graph, args, str(out), input_names=VJP_INPUTS,
                output_names=["out", "x0", "vjp"], opset_version=VJP_OPSET, dynamo=True,
                verbose=False, optimize=False,
            )  # fmt: skip
        finally:
            for q, level in zip(quiet, levels):
                q.setLevel(level)
    check = _OrtVjp(out, threads=1)
    for b in (1, 3):
        x, t, c, y, w, cx, co = example(b)
        want = [a.detach() for a in fn(x, t, c, y, w, cx, co)]
        got = check(x, t, c, y, w, float(cx), float(co))
        err = max(float((a - b_).abs().max()) for a, b_ in zip(got, want))
        if not err <= VJP_TOLERANCE:
            raise ValueError(
                f"the exported VJP graph differs from torch's autograd: {err:.2e} > "
                f"{VJP_TOLERANCE:.0e} (batch {b})"
            )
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


def onnx_export_matches(out_dir: Path, key: dict[str, Any], vjp: bool = False) -> bool:
    """``out_dir`` holds a complete export made with ``key`` (files checked by sha256),
    with the VJP graph when ``vjp``."""
    meta_path = out_dir / EXPORT_FILE
    if not meta_path.is_file():
        return False
    try:
        meta = json.loads(meta_path.read_text())
        files = meta["files"]
        return (
            meta.get("key") == key
            and "denoiser.onnx" in files
            and (not vjp or VJP_FILE in files)
            and all(sha256_file(out_dir / f) == h for f, h in files.items())
        )
    except (OSError, ValueError, KeyError, TypeError):
        return False


def use_onnx(model: DiffusionPolicy, onnx_dir: Path, threads: int | None = None) -> DiffusionPolicy:
    """Replace ``model.denoiser`` (and the DP3 encoder) with ONNX Runtime sessions, and
    give it ``denoiser_vjp`` when the export has the VJP graph."""
    denoiser = _OrtModule(
        onnx_dir / "denoiser.onnx", ["sample", "timestep", "global_cond"], threads
    )
    encoder = None
    if (onnx_dir / "encoder.onnx").is_file() and isinstance(model.config.encoder, DP3EncoderConfig):
        encoder = _OrtModule(onnx_dir / "encoder.onnx", ["points"], threads)
        encoder.out_dim = model.encoder.out_dim
    model.denoiser = denoiser
    model.denoiser_vjp = (
        _OrtVjp(onnx_dir / VJP_FILE, threads) if (onnx_dir / VJP_FILE).is_file() else None
    )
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
    model: DiffusionPolicy,
    model_sha256: str,
    cache_dir: str | os.PathLike[str] | None = None,
    vjp: bool = False,
) -> OnnxExport:
    """The export of ``model`` in the cache (`writable_cache_dir` of ``cache_dir``), made
    now unless an export with the same `export_key` (and the VJP graph, when ``vjp``) is
    there. An export without the VJP graph that now needs it is made again, whole."""
    key = export_key(model, model_sha256)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
    root = writable_cache_dir(cache_dir) / "onnx"
    target = root / f"{model_sha256[:12]}-{digest[:12]}"
    if onnx_export_matches(target, key, vjp):
        return OnnxExport(target, reused=True)
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=".export-"))
    try:
        export_onnx(model, tmp, model_sha256, key, vjp=vjp)
        if target.exists() and not onnx_export_matches(target, key, vjp):
            shutil.rmtree(target, ignore_errors=True)  # stale, broken or without the VJP
        try:
            tmp.rename(target)
        except OSError:
            if not onnx_export_matches(target, key, vjp):  # not another process's export
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return OnnxExport(target, reused=False)


def attach_onnx(
    model: DiffusionPolicy,
    model_sha256: str,
    cache_dir: str | os.PathLike[str] | None = None,
    onnx_dir: str | os.PathLike[str] | None = None,
    vjp: bool = False,
) -> OnnxExport:
    """Run ``model``'s denoiser (and DP3 encoder) in ONNX Runtime on the CPU, from the
    cached export (`cached_export`) or, given ``onnx_dir``, from the export there (made
    when missing or made from other weights or versions). ``vjp``: with the VJP graph
    that RTC's guidance runs (`export_denoiser_vjp`)."""
    if onnx_dir is not None:
        target, key = Path(onnx_dir), export_key(model, model_sha256)
        reused = onnx_export_matches(target, key, vjp)
        if not reused:
            export_onnx(model, target, model_sha256, key, vjp=vjp)
        export = OnnxExport(target, reused)
    else:
        export = cached_export(model, model_sha256, cache_dir, vjp)
    use_onnx(model, export.directory, threads=torch.get_num_threads())
    return export
