"""Feature backbones behind one interface: ``rgb`` (weight-free stand-in), ``dinov2``
(transformers), ``onnx``, ``learned`` (a small dense descriptor net trained on the
simulator's part labels, :mod:`gendp_server.fields.descriptor_net`).

A backbone turns a batch of RGB images (N, H, W, 3) uint8 into a dense feature map
(N, C, h, w) float32 on the pipeline's device. ``descriptor_space`` names the feature
space (reference descriptors must have been made in the same one) and ``feature_dim``
is C.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gendp_server.fields.config import BackboneConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_WEIGHT_SUFFIXES = (".safetensors", ".bin")


class BackboneUnavailable(RuntimeError):
    """The backbone's weights cannot be found or loaded; the message says how to get them."""


def sha256_files(paths: list[Path]) -> str:
    """sha256 over the contents of ``paths`` in the given order."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            while chunk := f.read(1 << 22):
                h.update(chunk)
    return h.hexdigest()


def sha256_state_dict(module: torch.nn.Module) -> str:
    """sha256 over a module's parameters and buffers (names, dtypes, shapes, bytes)."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


class Backbone(ABC):
    """Dense features from RGB images."""

    kind: str
    descriptor_space: str
    feature_dim: int
    weights_sha256: str | None
    sampling_prescale: float
    """Factor GenDP-mode sampling applies to pixel coordinates (see fusion.normalized_grid)."""

    @abstractmethod
    def extract(self, images: torch.Tensor) -> torch.Tensor:
        """images: (N, H, W, 3) uint8 (any device). Returns (N, C, h, w) float32 on the device."""


RGB_CENTRE = 0.5
"""The rgb backbone's feature is ``colour / 255 - RGB_CENTRE`` (mid-grey at the origin)."""
RGB_DESCRIPTOR_SPACE = "rgb-centred"
"""The rgb backbone's descriptor space. Until FIELDS_CODE_VERSION 2 the feature was the
uncentred colour in [0, 1] (space ``rgb``); references made there are refused."""


class RgbBackbone(Backbone):
    """The weight-free stand-in: the pixel colour centred on mid-grey as a 3-D feature.

    ``colour / 255 - 0.5`` in [-0.5, 0.5]^3 at full resolution, no weights, no download.
    Centred so that the cosine of two descriptors means something: it compares the
    directions of two colours away from grey (hue and light/dark), and opposite colours
    get 0 after the clamp. The uncentred colour lay in the positive octant, where the
    cosine of almost any two colours is close to 1, so every semantic channel was nearly
    constant (issue 24). It is *not* a semantic descriptor: it tells parts apart only by
    their colour, so on instances coloured differently from the references it carries
    little (``scripts/separation.py`` measures it).
    """

    kind = "rgb"
    descriptor_space = RGB_DESCRIPTOR_SPACE
    feature_dim = 3
    weights_sha256 = None
    sampling_prescale = 1.0
    centre = RGB_CENTRE

    def __init__(self, device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)

    def extract(self, images: torch.Tensor) -> torch.Tensor:
        x = images.to(self.device, non_blocking=True)
        return x.permute(0, 3, 1, 2).float().div_(255.0).sub_(self.centre)


def vit_pixel_values(
    images: torch.Tensor,
    input_hw: tuple[int, int],
    prescale: float,
    device: torch.device,
    dtype: torch.dtype,
) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, h, w) ImageNet-normalized, resized like GenDP.

    GenDP first resizes by ``prescale`` (0.5) and then to ``input_hw`` (336x448).
    """
    x = images.to(device, non_blocking=True).permute(0, 3, 1, 2).float().div_(255.0)
    H, W = x.shape[-2:]
    if prescale != 1.0:
        size = (round(H * prescale), round(W * prescale))
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
    if tuple(x.shape[-2:]) != tuple(input_hw):
        x = F.interpolate(x, size=input_hw, mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return ((x - mean) / std).to(dtype)


class Dinov2PatchFeatures(torch.nn.Module):
    """Wraps a ``Dinov2Model``: normalized patch tokens as a map (N, C, h, w).

    ``last_hidden_state`` is already layer-normed by ``Dinov2Model``; the CLS token (and
    any register tokens) are dropped.
    """

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model
        self.patch_size = int(model.config.patch_size)
        self.skip = 1 + int(getattr(model.config, "num_register_tokens", 0) or 0)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        N, _, H, W = pixel_values.shape
        h, w = H // self.patch_size, W // self.patch_size
        tokens = self.model(pixel_values=pixel_values).last_hidden_state[:, self.skip :]
        return tokens.reshape(N, h, w, -1).permute(0, 3, 1, 2)


def _resolve_local_dir(model: str) -> Path:
    p = Path(model).expanduser()
    if p.is_dir():
        return p
    if p.suffix or p.is_absolute() or model.startswith("."):
        raise BackboneUnavailable(
            f"backbone.model: directory {model!r} does not exist. Get DINOv2 weights with "
            f"`hf download facebook/dinov2-small --local-dir {model}` "
            "(or -base/-large/-giant) and point backbone.model at that directory"
        )
    from huggingface_hub import snapshot_download

    patterns = ["*.json", "*.safetensors"]
    try:
        return Path(snapshot_download(model, local_files_only=True, allow_patterns=patterns))
    except Exception:
        pass
    try:
        return Path(snapshot_download(model, allow_patterns=patterns))
    except Exception as e:
        raise BackboneUnavailable(
            f"backbone.model: cannot get the weights of {model!r} ({type(e).__name__}). "
            f"Download them where there is internet with `hf download {model} "
            "--local-dir DIR` and set backbone.model to DIR (or copy the Hugging Face cache)"
        ) from None


def _weight_files(local_dir: Path) -> list[Path]:
    files = sorted(p for p in local_dir.iterdir() if p.suffix in _WEIGHT_SUFFIXES)
    if not files:
        raise BackboneUnavailable(
            f"backbone.model: no *.safetensors weights in {local_dir}; download them with "
            "`hf download facebook/dinov2-small --local-dir DIR`"
        )
    return files


class Dinov2Backbone(Backbone):
    """DINOv2 through ``transformers`` (fp16 on CUDA by default)."""

    kind = "dinov2"

    def __init__(
        self,
        model: torch.nn.Module,
        weights_sha256: str,
        input_hw: tuple[int, int] = (336, 448),
        prescale: float = 0.5,
        device: str | torch.device = "cpu",
        dtype: str = "auto",
        name: str = "",
    ) -> None:
        self.device = torch.device(device)
        if dtype == "auto":
            self.dtype = torch.float16 if self.device.type == "cuda" else torch.float32
        else:
            self.dtype = getattr(torch, dtype)
        self.net = Dinov2PatchFeatures(model).to(self.device, self.dtype).eval()
        ps = self.net.patch_size
        if input_hw[0] % ps or input_hw[1] % ps:
            raise ValueError(
                f"backbone.input_hw: {tuple(input_hw)} is not a multiple of the patch size {ps}"
            )
        self.input_hw = tuple(input_hw)
        self.prescale = prescale
        self.sampling_prescale = prescale
        self.feature_dim = int(model.config.hidden_size)
        self.weights_sha256 = weights_sha256
        self.descriptor_space = f"dinov2@{weights_sha256[:16]}"
        self.name = name

    @classmethod
    def load(cls, cfg: BackboneConfig, device: str | torch.device = "cpu") -> Dinov2Backbone:
        """Load from a hub id or a local directory (``cfg.model``)."""
        from transformers import Dinov2Model

        local = _resolve_local_dir(cfg.model)
        sha = sha256_files(_weight_files(local))
        if cfg.weights_sha256 and cfg.weights_sha256 != sha:
            raise BackboneUnavailable(
                f"backbone.weights_sha256: {cfg.model} has weights {sha[:16]}..., the config "
                f"expects {cfg.weights_sha256[:16]}... (different DINOv2 weights)"
            )
        try:
            model = Dinov2Model.from_pretrained(str(local))
        except Exception as e:
            raise BackboneUnavailable(
                f"backbone.model: cannot load a Dinov2Model from {local}: {e}"
            ) from e
        return cls(model, sha, cfg.input_hw, cfg.prescale, device, cfg.dtype, name=cfg.model)

    @torch.inference_mode()
    def extract(self, images: torch.Tensor) -> torch.Tensor:
        x = vit_pixel_values(images, self.input_hw, self.prescale, self.device, self.dtype)
        return self.net(x).float()


class OnnxBackbone(Backbone):
    """An exported DINOv2 (see :func:`export_dinov2_onnx`) run with onnxruntime."""

    kind = "onnx"

    def __init__(self, path: str | Path, device: str | torch.device = "cpu") -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise BackboneUnavailable(
                f"backbone.model: ONNX file {str(path)!r} does not exist; make one with "
                "`gendp-fields export-onnx --model facebook/dinov2-small --out FILE.onnx`"
            )
        self.device = torch.device(device)
        providers = ["CPUExecutionProvider"]
        if self.device.type == "cuda" and "CUDAExecutionProvider" in ort.get_available_providers():
            providers.insert(0, "CUDAExecutionProvider")
        self.session = ort.InferenceSession(str(self.path), providers=providers)
        meta = self.session.get_modelmeta().custom_metadata_map
        try:
            info = json.loads(meta["gendp_backbone"])
        except (KeyError, json.JSONDecodeError):
            raise BackboneUnavailable(
                f"backbone.model: {path} has no gendp_backbone metadata; export it with "
                "`gendp-fields export-onnx`"
            ) from None
        self.input_hw = tuple(info["input_hw"])
        self.prescale = float(info["prescale"])
        self.sampling_prescale = self.prescale
        self.feature_dim = int(info["feature_dim"])
        self.descriptor_space = str(info["descriptor_space"])
        self.weights_sha256 = sha256_files([self.path])
        self.input_name = self.session.get_inputs()[0].name

    @classmethod
    def load(cls, cfg: BackboneConfig, device: str | torch.device = "cpu") -> OnnxBackbone:
        bb = cls(cfg.model, device)
        if tuple(cfg.input_hw) != bb.input_hw or cfg.prescale != bb.prescale:
            raise ValueError(
                f"backbone.input_hw/prescale: {tuple(cfg.input_hw)}/{cfg.prescale} differ from "
                f"the ONNX export's {bb.input_hw}/{bb.prescale}"
            )
        if cfg.weights_sha256 and cfg.weights_sha256 != bb.weights_sha256:
            raise BackboneUnavailable(
                f"backbone.weights_sha256: {cfg.model} is {bb.weights_sha256[:16]}..., the "
                f"config expects {cfg.weights_sha256[:16]}..."
            )
        return bb

    def extract(self, images: torch.Tensor) -> torch.Tensor:
        x = vit_pixel_values(
            images, self.input_hw, self.prescale, torch.device("cpu"), torch.float32
        )
        out = self.session.run(None, {self.input_name: x.numpy()})[0]
        return torch.from_numpy(np.ascontiguousarray(out)).to(self.device)


LEARNED_SPACE_PREFIX = "learned@"


def learned_weights_dir(model: str | Path) -> Path:
    """The directory of a learned backbone (``model`` is it or its weights file)."""
    from gendp_server.fields.descriptor_net import META_FILE, WEIGHTS_FILE

    p = Path(model).expanduser()
    if p.name in (WEIGHTS_FILE, META_FILE):
        p = p.parent
    return p


LEARNED_PIXELS_PER_PASS = 4 * 240 * 320
"""On CPU, the learned backbone runs at most this many pixels per pass (four 320x240 views
at once, 640x480 views one by one): the activations of a pass stay small enough to be
reused from the heap and cache. Measured on the 2-core box, one thread: 4 x 640x480 36 ms
median / 39 ms p90 one view at a time against 39 / 51 ms in one pass; at 320x240 one pass
is the faster (11 against 13 ms)."""


class LearnedBackbone(Backbone):
    """A :class:`~gendp_server.fields.descriptor_net.DenseDescriptorNet` on CPU torch.

    Runs at the camera's own resolution (fully convolutional, output stride 4), so
    ``input_hw`` and ``prescale`` of the config are not used. ``descriptor_space`` is
    ``learned@`` + the first 16 hex digits of the weights file's sha256: references made
    with another network (or another training run) are refused.
    """

    kind = "learned"
    sampling_prescale = 1.0

    def __init__(
        self,
        net: torch.nn.Module,
        meta,
        weights_sha256: str,
        path: Path,
        device: str | torch.device = "cpu",
    ) -> None:
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.meta = meta
        self.path = path
        self.feature_dim = int(meta.spec.descriptor_dim)
        self.weights_sha256 = weights_sha256
        self.descriptor_space = LEARNED_SPACE_PREFIX + weights_sha256[:16]

    @classmethod
    def from_dir(cls, model: str | Path, device: str | torch.device = "cpu") -> LearnedBackbone:
        from gendp_server.fields.descriptor_net import (
            META_FILE,
            WEIGHTS_FILE,
            load_descriptor_net,
        )

        d = learned_weights_dir(model)
        for name in (WEIGHTS_FILE, META_FILE):
            if not (d / name).is_file():
                raise BackboneUnavailable(
                    f"backbone.model: {d / name} does not exist; a learned backbone is a "
                    f"directory with {WEIGHTS_FILE} and {META_FILE} (train one with "
                    "`gendp-fields train-backbone --frames FRAMES.npz --out DIR`)"
                )
        try:
            net, meta = load_descriptor_net(d)
        except Exception as e:
            raise BackboneUnavailable(
                f"backbone.model: cannot load the learned backbone in {d} "
                f"({type(e).__name__}: {e}); the file is corrupt or not one "
                "`gendp-fields train-backbone` wrote"
            ) from None
        return cls(net, meta, sha256_files([d / WEIGHTS_FILE]), d, device)

    @classmethod
    def load(cls, cfg: BackboneConfig, device: str | torch.device = "cpu") -> LearnedBackbone:
        bb = cls.from_dir(cfg.model, device)
        if cfg.weights_sha256 and cfg.weights_sha256 != bb.weights_sha256:
            raise BackboneUnavailable(
                f"backbone.weights_sha256: {bb.path} is {bb.weights_sha256[:16]}..., the "
                f"config expects {cfg.weights_sha256[:16]}... (another training run)"
            )
        return bb

    @torch.inference_mode()
    def extract(self, images: torch.Tensor) -> torch.Tensor:
        images = images.to(self.device, non_blocking=True)
        n, h, w = images.shape[:3]
        per_pass = max(1, LEARNED_PIXELS_PER_PASS // (h * w))
        if self.device.type != "cpu" or per_pass >= n:
            return self.net.forward_uint8(images).float()
        parts = [self.net.forward_uint8(images[i : i + per_pass]) for i in range(0, n, per_pass)]
        return torch.cat(parts).float()


def load_backbone(cfg: BackboneConfig, device: str | torch.device = "cpu") -> Backbone:
    """The backbone a config names, loaded on ``device``."""
    if cfg.kind == "rgb":
        return RgbBackbone(device)
    if cfg.kind == "dinov2":
        return Dinov2Backbone.load(cfg, device)
    if cfg.kind == "onnx":
        return OnnxBackbone.load(cfg, device)
    if cfg.kind == "learned":
        return LearnedBackbone.load(cfg, device)
    raise ValueError(f"backbone.kind: unknown {cfg.kind!r} (rgb, dinov2, onnx, learned)")


def export_dinov2_onnx(backbone: Dinov2Backbone, out_path: str | Path, opset: int = 17) -> Path:
    """Export a DINOv2 backbone's patch-feature map to ONNX (dynamic batch, fixed size).

    The file carries the backbone's descriptor space, feature dim, input size and
    prescale as metadata, so references made with the torch model work with it.
    """
    import onnx

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    net = Dinov2PatchFeatures(backbone.net.model).to("cpu", torch.float32).eval()
    x = torch.zeros(1, 3, *backbone.input_hw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net,
            (x,),
            str(out_path),
            input_names=["pixel_values"],
            output_names=["features"],
            dynamic_axes={"pixel_values": {0: "batch"}, "features": {0: "batch"}},
            opset_version=opset,
            dynamo=False,
        )
    backbone.net.to(backbone.device, backbone.dtype)
    proto = onnx.load(str(out_path))
    info = {
        "descriptor_space": backbone.descriptor_space,
        "feature_dim": backbone.feature_dim,
        "input_hw": list(backbone.input_hw),
        "prescale": backbone.prescale,
        "source_model": backbone.name,
        "source_weights_sha256": backbone.weights_sha256,
    }
    entry = proto.metadata_props.add()
    entry.key, entry.value = "gendp_backbone", json.dumps(info)
    onnx.save(proto, str(out_path))
    return out_path
