"""The learned backbone on ONNX Runtime: export, load, check against torch, choose.

The learned student (:class:`~gendp_server.fields.backbones.LearnedBackbone`) is a small
fully convolutional net; on the CPU, ONNX Runtime runs it 1.4-2.6x faster than torch on one
thread (``bench/learned_backbone.py --runtime both``). An export is one ``.onnx`` file:
uint8 (N, H, W, 3) images with H and W multiples of 16 (the caller pads) in,
(N, D, H/4, W/4) descriptors out, dynamic in N, H and W. Its metadata
(``gendp_backbone``) names the weights file it was made from (sha256), so an export of
other weights is refused; the descriptor space is the torch backbone's (``learned@`` + that
sha256), so references made with either runtime work with both.

`choose_learned_runtime` is what the server does at load (``fields_backend``): ``auto``
runs ONNX Runtime on the CPU when, on fixed seeded images, its descriptors match torch's
(`check_agreement`: per-pixel cosine at least `MIN_COSINE`, and the largest difference at
most `MAX_ABS_RELATIVE` of the largest descriptor value); otherwise torch stays, with the
reason. ONNX Runtime's float32 kernels differ from torch by ~5e-7 on the demo's student
(descriptor values of order 1); a wrong export differs by orders of magnitude more.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from gendp_server.fields.backbones import (
    LEARNED_PIXELS_PER_PASS,
    Backbone,
    BackboneUnavailable,
    LearnedBackbone,
)
from gendp_server.fields.descriptor_net import INPUT_MULTIPLE, OUTPUT_STRIDE
from gendp_server.onnx_session import cpu_session

EXPORT_FORMAT = 1
"""Bumped whenever `export_learned_onnx` changes what it writes (part of the cache key)."""
OPSET = 17
ONNX_FILE = "descriptor.onnx"
META_KEY = "gendp_backbone"
MIN_COSINE = 0.9999
MAX_ABS_RELATIVE = 1e-4
CHECK_SEED = 20251
CHECK_SHAPES = ((2, 240, 320), (1, 250, 330))
"""The check's images: the demo's size, and one that needs padding to a multiple of 16."""

FieldsBackend = Literal["auto", "torch", "onnx"]
FIELDS_BACKENDS: tuple[str, ...] = ("auto", "torch", "onnx")


class _Uint8Net(torch.nn.Module):
    """The student from uint8 NHWC images (sizes already multiples of 16)."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images.permute(0, 3, 1, 2).float() / 255.0 - 0.5)


def export_key(backbone: LearnedBackbone) -> dict[str, str | int]:
    """Everything an export depends on; a cached export is reused only when all agree."""
    import onnxruntime

    return {
        "format": EXPORT_FORMAT,
        "weights_sha256": backbone.weights_sha256,
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "opset": OPSET,
    }


def export_learned_onnx(backbone: LearnedBackbone, out_path: str | Path) -> Path:
    """Write ``backbone``'s net to ``out_path`` (replaced atomically) with its metadata."""
    import onnx

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    net = _Uint8Net(backbone.net).to("cpu").eval()
    example = torch.zeros(1, 2 * INPUT_MULTIPLE, 2 * INPUT_MULTIPLE, 3, dtype=torch.uint8)
    fd, tmp = tempfile.mkstemp(dir=out_path.parent, prefix=".export-", suffix=".onnx")
    os.close(fd)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                net,
                (example,),
                tmp,
                input_names=["images"],
                output_names=["descriptors"],
                dynamic_axes={
                    "images": {0: "batch", 1: "height", 2: "width"},
                    "descriptors": {0: "batch", 2: "height_4", 3: "width_4"},
                },
                opset_version=OPSET,
                dynamo=False,
            )
        proto = onnx.load(tmp)
        info = {
            "kind": "learned",
            "descriptor_space": backbone.descriptor_space,
            "feature_dim": backbone.feature_dim,
            "source_weights_sha256": backbone.weights_sha256,
            "output_stride": OUTPUT_STRIDE,
            "input_multiple": INPUT_MULTIPLE,
            "key": export_key(backbone),
        }
        entry = proto.metadata_props.add()
        entry.key, entry.value = META_KEY, json.dumps(info)
        onnx.save(proto, tmp)
        os.replace(tmp, out_path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out_path


class LearnedOnnxBackbone(Backbone):
    """A learned backbone's export (`export_learned_onnx`) run with ONNX Runtime on the CPU.

    Same ``kind``, ``descriptor_space``, ``weights_sha256`` and output as the torch
    :class:`LearnedBackbone` it was exported from; 640x480 views go one per pass, like torch.
    """

    kind = "learned"
    sampling_prescale = 1.0
    runtime = "onnxruntime"

    def __init__(
        self,
        path: str | Path,
        weights_sha256: str | None = None,
        device: str | torch.device = "cpu",
        threads: int | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise BackboneUnavailable(
                f"backbone.model: ONNX export {self.path} does not exist (the server makes one "
                "in its cache at load, `fields_backend: auto`)"
            )
        try:
            self.session = cpu_session(self.path, threads)
            info = json.loads(self.session.get_modelmeta().custom_metadata_map[META_KEY])
            self.feature_dim = int(info["feature_dim"])
            self.descriptor_space = str(info["descriptor_space"])
            self.weights_sha256 = str(info["source_weights_sha256"])
            self.key = dict(info.get("key", {}))
        except Exception as e:  # noqa: BLE001 - any unreadable file is the same error
            raise BackboneUnavailable(
                f"backbone.model: cannot load the ONNX export {self.path} "
                f"({type(e).__name__}: {str(e)[:200]}); it is corrupt or not one "
                "export_learned_onnx wrote"
            ) from None
        if info.get("kind") != "learned":
            raise BackboneUnavailable(
                f"backbone.model: {self.path} is a {info.get('kind')!r} export, not a learned one"
            )
        if weights_sha256 is not None and weights_sha256 != self.weights_sha256:
            raise BackboneUnavailable(
                f"backbone.model: {self.path} was exported from weights "
                f"{self.weights_sha256[:16]}..., the backbone's are {weights_sha256[:16]}... "
                "(export it again)"
            )
        self.device = torch.device(device)

    def extract(self, images: torch.Tensor) -> torch.Tensor:
        x = images.detach().cpu().numpy()
        n, h, w = x.shape[:3]
        ph, pw = (-h) % INPUT_MULTIPLE, (-w) % INPUT_MULTIPLE
        if ph or pw:
            x = np.pad(x, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")
        x = np.ascontiguousarray(x)
        per_pass = max(1, LEARNED_PIXELS_PER_PASS // (h * w))
        outs = [
            self.session.run(None, {"images": x[i : i + per_pass]})[0]
            for i in range(0, n, per_pass)
        ]
        out = outs[0] if len(outs) == 1 else np.concatenate(outs)
        h4, w4 = -(-h // OUTPUT_STRIDE), -(-w // OUTPUT_STRIDE)
        return torch.from_numpy(np.ascontiguousarray(out[..., :h4, :w4])).to(self.device)


def check_agreement(reference: Backbone, candidate: Backbone) -> tuple[float, float]:
    """(largest |difference| / largest |reference value|, smallest per-pixel cosine) of two
    backbones' descriptors on the fixed seeded images of `CHECK_SHAPES`."""
    rng = np.random.default_rng(CHECK_SEED)
    worst_abs, worst_cos = 0.0, 1.0
    for shape in CHECK_SHAPES:
        images = torch.from_numpy(rng.integers(0, 256, (*shape, 3), dtype=np.uint8))
        ref = reference.extract(images).float().cpu()
        got = candidate.extract(images).float().cpu()
        if ref.shape != got.shape:
            return float("inf"), -1.0
        scale = float(ref.abs().max()) or 1.0
        worst_abs = max(worst_abs, float((ref - got).abs().max()) / scale)
        cos = torch.nn.functional.cosine_similarity(ref, got, dim=1, eps=1e-12)
        worst_cos = min(worst_cos, float(cos.min()))
    return worst_abs, worst_cos


def agrees(max_abs_relative: float, min_cosine: float) -> bool:
    """`check_agreement`'s figures are within `MAX_ABS_RELATIVE` and `MIN_COSINE`."""
    return max_abs_relative <= MAX_ABS_RELATIVE and min_cosine >= MIN_COSINE


@dataclass(frozen=True)
class FieldsBackendChoice:
    """The runtime the learned backbone runs on and why (logged at load)."""

    requested: str
    backend: Literal["torch", "onnx"]
    code: Literal["requested", "matched", "kind", "device", "export_failed", "mismatch"]
    reason: str
    max_abs_relative: float | None = None
    min_cosine: float | None = None
    export_path: str | None = None
    export_reused: bool | None = None
    seconds: float = 0.0

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def export_path_in(cache_root: Path, backbone: LearnedBackbone) -> Path:
    """``<cache_root>/onnx-fields/<weights sha[:12]>-<key digest[:12]>/descriptor.onnx``."""
    digest = hashlib.sha256(json.dumps(export_key(backbone), sort_keys=True).encode())
    return (
        cache_root
        / "onnx-fields"
        / f"{backbone.weights_sha256[:12]}-{digest.hexdigest()[:12]}"
        / ONNX_FILE
    )


def _cached_onnx(backbone: LearnedBackbone, path: Path) -> tuple[LearnedOnnxBackbone, bool]:
    """The export at ``path``, made (again) unless one with the same key is there."""
    threads = torch.get_num_threads()
    if path.is_file():
        try:
            bb = LearnedOnnxBackbone(path, backbone.weights_sha256, backbone.device, threads)
            if bb.key == export_key(backbone):
                return bb, True
        except BackboneUnavailable:
            pass  # broken or stale: made again below
    export_learned_onnx(backbone, path)
    return LearnedOnnxBackbone(path, backbone.weights_sha256, backbone.device, threads), False


def choose_learned_runtime(
    backbone: Backbone, requested: FieldsBackend, cache_root: Path | None
) -> tuple[Backbone, FieldsBackendChoice]:
    """The backbone to serve and why. ``torch`` keeps ``backbone``; ``onnx`` exports (or
    reuses the cached export) and uses it unchecked; ``auto`` uses it on the CPU when
    `check_agreement` passes. Only a torch :class:`LearnedBackbone` on the CPU has an
    ONNX Runtime twin; any other keeps its own runtime."""
    if requested not in FIELDS_BACKENDS:
        raise ValueError(f"fields_backend: unknown {requested!r} ({', '.join(FIELDS_BACKENDS)})")
    t = time.perf_counter()

    def keep(code, reason, **kw) -> tuple[Backbone, FieldsBackendChoice]:
        s = round(time.perf_counter() - t, 3)
        return backbone, FieldsBackendChoice(requested, "torch", code, reason, seconds=s, **kw)

    if requested == "torch":
        return keep("requested", "torch requested")
    if not isinstance(backbone, LearnedBackbone):
        return keep("kind", f"the {backbone.kind} backbone has no ONNX Runtime twin here")
    if backbone.device.type != "cpu":
        return keep("device", f"on {backbone.device.type}, torch runs the learned backbone")
    if cache_root is None:
        return keep("export_failed", "no writable cache directory for the export")
    path = export_path_in(cache_root, backbone)
    try:
        onnx_bb, reused = _cached_onnx(backbone, path)
    except Exception as e:  # noqa: BLE001 - any failure leaves torch serving
        return keep("export_failed", f"export or session failed: {type(e).__name__}: {e}"[:300])
    done = {"export_path": str(path), "export_reused": reused}
    if requested == "onnx":
        s = round(time.perf_counter() - t, 3)
        choice = FieldsBackendChoice(requested, "onnx", "requested", "onnx requested",
                                     seconds=s, **done)  # fmt: skip
        return onnx_bb, choice
    try:
        max_abs, min_cos = check_agreement(backbone, onnx_bb)
    except Exception as e:  # noqa: BLE001 - a session that cannot run leaves torch serving
        return keep("export_failed", f"ONNX Runtime failed the check: {type(e).__name__}: {e}"[:300],
                    **done)  # fmt: skip
    measured = {"max_abs_relative": max_abs, "min_cosine": min_cos, **done}
    if not agrees(max_abs, min_cos):
        return keep(
            "mismatch",
            f"ONNX Runtime's descriptors differ from torch's (max |diff| {max_abs:.1e} of "
            f"the largest value, min cosine {min_cos:.6f}; limits {MAX_ABS_RELATIVE:g}, "
            f"{MIN_COSINE})",
            **measured,
        )
    s = round(time.perf_counter() - t, 3)
    reason = f"matched torch (max |diff| {max_abs:.1e} relative, min cosine {min_cos:.6f})"
    return onnx_bb, FieldsBackendChoice(requested, "onnx", "matched", reason, seconds=s, **measured)
