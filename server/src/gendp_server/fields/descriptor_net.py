"""The ``learned`` backbone's network: a small fully convolutional dense descriptor net.

:class:`DenseDescriptorNet` maps RGB images (N, 3, H, W) to descriptors (N, D, H/4, W/4)
(output stride 4, any input size divisible by 16). It is an encoder at strides 2-16 with
a decoder that adds the stride-8 features and concatenates the stride-4 ones (a small
U-Net), so each descriptor sees ~100 px of context (enough to tell a pencil tip from its
body whatever its colour) while the map stays at stride 4.

On disk (one directory, :func:`save_descriptor_net` / :func:`load_descriptor_net`):
``descriptor.safetensors`` (the weights, the only tensors) and ``descriptor.json``
(architecture, D, the training image size, the training-data hash, the part names and
the training settings). The descriptor space is named from the weights file's sha256.
Training lives in :mod:`gendp_server.training.descriptors`; this module is what the
server needs to run one.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

ARCHITECTURE = "dense-unet-s4"
FORMAT_VERSION = 1
WEIGHTS_FILE = "descriptor.safetensors"
META_FILE = "descriptor.json"
OUTPUT_STRIDE = 4
INPUT_MULTIPLE = 16
"""The encoder's coarsest stride: inputs are padded up to a multiple of it."""


@dataclass(frozen=True)
class DescriptorNetSpec:
    """Architecture settings (all in the JSON): D and the encoder widths at strides 2-16."""

    descriptor_dim: int = 16
    widths: tuple[int, int, int, int] = (8, 16, 32, 32)
    architecture: str = ARCHITECTURE

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DescriptorNetSpec:
        if d.get("architecture", ARCHITECTURE) != ARCHITECTURE:
            raise ValueError(f"architecture: {d.get('architecture')!r} is not {ARCHITECTURE!r}")
        return cls(int(d["descriptor_dim"]), tuple(int(w) for w in d["widths"]), ARCHITECTURE)


def _conv(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 3, stride, padding=dilation, dilation=dilation)


class DenseDescriptorNet(nn.Module):
    """(N, 3, H, W) float in [-0.5, 0.5] -> (N, D, ceil(H/4), ceil(W/4)) descriptors.

    ``forward_uint8`` takes (N, H, W, 3) uint8 images. The descriptors are not
    normalized (the semantic fields use cosine similarity).
    """

    def __init__(self, spec: DescriptorNetSpec = DescriptorNetSpec()) -> None:
        super().__init__()
        self.spec = spec
        w2, w4, w8, w16 = spec.widths
        self.enc2 = _conv(3, w2, 2)
        self.enc4 = _conv(w2, w4, 2)
        self.enc8 = _conv(w4, w8, 2)
        self.enc16 = _conv(w8, w16, 2)
        self.ctx1 = _conv(w16, w16)
        self.ctx2 = _conv(w16, w16, dilation=2)
        self.up8 = nn.Conv2d(w16, w8, 1)
        self.mix8 = nn.Conv2d(w8, w8, 1)
        self.head = nn.Conv2d(w8 + w4, spec.descriptor_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        H, W = x.shape[-2:]
        ph, pw = (-H) % INPUT_MULTIPLE, (-W) % INPUT_MULTIPLE
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        f4 = F.relu(self.enc4(F.relu(self.enc2(x))))
        f8 = F.relu(self.enc8(f4))
        f16 = F.relu(self.enc16(f8))
        f16 = F.relu(self.ctx2(F.relu(self.ctx1(f16)))) + f16
        f8 = F.relu(self.mix8(F.relu(f8 + F.interpolate(self.up8(f16), scale_factor=2.0))))
        f4 = torch.cat([F.interpolate(f8, scale_factor=2.0, mode="bilinear"), f4], dim=1)
        out = self.head(f4)
        h, w = -(-H // OUTPUT_STRIDE), -(-W // OUTPUT_STRIDE)
        return out[..., :h, :w]

    def forward_uint8(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)
        return self(x)


@dataclass
class DescriptorNetMeta:
    """What ``descriptor.json`` holds beside the architecture."""

    spec: DescriptorNetSpec
    train_image_hw: tuple[int, int]
    training_data_sha256: str
    part_names: list[str] = field(default_factory=list)
    training: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "architecture": asdict(self.spec),
            "descriptor_dim": self.spec.descriptor_dim,
            "output_stride": OUTPUT_STRIDE,
            "input": "RGB uint8 / 255 - 0.5, any size (padded to a multiple of 16)",
            "train_image_hw": list(self.train_image_hw),
            "training_data_sha256": self.training_data_sha256,
            "part_names": list(self.part_names),
            "training": self.training,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> DescriptorNetMeta:
        if d.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"format_version: {d.get('format_version')!r} is not {FORMAT_VERSION}")
        return cls(
            spec=DescriptorNetSpec.from_dict(d["architecture"]),
            train_image_hw=tuple(d["train_image_hw"]),
            training_data_sha256=str(d["training_data_sha256"]),
            part_names=list(d.get("part_names", [])),
            training=dict(d.get("training", {})),
        )


def save_descriptor_net(net: DenseDescriptorNet, meta: DescriptorNetMeta, out: str | Path) -> Path:
    """Write ``descriptor.safetensors`` + ``descriptor.json`` to the directory ``out``."""
    from safetensors.torch import save_file

    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    save_file(state, str(d / WEIGHTS_FILE))
    (d / META_FILE).write_text(json.dumps(meta.to_json(), indent=2))
    return d


def load_descriptor_net(directory: str | Path) -> tuple[DenseDescriptorNet, DescriptorNetMeta]:
    """Load a saved net (eval mode, CPU). Raises ``FileNotFoundError`` / ``ValueError``
    (the backbone turns them into ``BackboneUnavailable``)."""
    from safetensors.torch import load_file

    d = Path(directory)
    meta = DescriptorNetMeta.from_json(json.loads((d / META_FILE).read_text()))
    net = DenseDescriptorNet(meta.spec)
    net.load_state_dict(load_file(str(d / WEIGHTS_FILE)), strict=True)
    return net.eval(), meta
