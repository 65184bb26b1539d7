"""Reference descriptors: the M named descriptors the semantic fields compare against.

On disk a directory with ``descriptors.safetensors`` (tensor ``descriptors`` (M, C)
float32) and ``references.json`` (names, descriptor space, feature dim, the backbone
model, and for every reference the source images and pixels it was averaged over).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1
DESCRIPTORS_FILE = "descriptors.safetensors"
META_FILE = "references.json"


RETIRED_SPACES = {
    "rgb": (
        ". The 'rgb' space is retired: the rgb backbone's colour is centred on mid-grey "
        "since fields code version 3 ('rgb-centred'), so references and checkpoints made "
        "with the uncentred colour must be made (and trained) again"
    ),
}
"""Descriptor spaces no backbone produces any more, with what to tell the user."""


class ReferenceMismatch(ValueError):
    """References made in another descriptor space (backbone) or with another dimension."""


@dataclass(frozen=True)
class ReferenceSource:
    """Where a reference came from: an image and the (x, y) pixels picked on it."""

    image: str
    pixels: list[tuple[float, float]]
    image_sha256: str = ""


@dataclass
class ReferenceDescriptors:
    """names: M names; descriptors: (M, C) float32; descriptor_space: the backbone's."""

    names: list[str]
    descriptors: np.ndarray
    descriptor_space: str
    backbone_model: str = ""
    sources: dict[str, list[ReferenceSource]] = field(default_factory=dict)
    calibration: dict[str, Any] | None = None
    """Per-channel ``lo``/``hi`` measured on labelled train frames
    (:mod:`gendp_server.fields.calibration`); None: the clamped cosine as it is."""

    def __post_init__(self) -> None:
        self.descriptors = np.ascontiguousarray(self.descriptors, dtype=np.float32)
        if self.descriptors.ndim != 2:
            raise ValueError(f"descriptors: expected (M, C), got shape {self.descriptors.shape}")
        if len(self.names) != self.descriptors.shape[0]:
            raise ValueError(
                f"names: {len(self.names)} names for {self.descriptors.shape[0]} descriptors"
            )
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"names: duplicates in {self.names}")
        if not np.isfinite(self.descriptors).all():
            raise ValueError("descriptors: contain NaN or infinite values")
        if self.calibration:
            from gendp_server.fields.calibration import from_json

            from_json(self.calibration, self.names)  # raises on a bad or partial table
        else:
            self.calibration = None

    def calibration_range(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) float32 (M,) of the calibrated channels, or None (uncalibrated)."""
        if not self.calibration:
            return None
        from gendp_server.fields.calibration import from_json

        chans = from_json(self.calibration, self.names)
        lo = np.array([chans[n].lo for n in self.names], dtype=np.float32)
        hi = np.array([chans[n].hi for n in self.names], dtype=np.float32)
        return lo, hi

    @property
    def feature_dim(self) -> int:
        return int(self.descriptors.shape[1])

    def __len__(self) -> int:
        return len(self.names)

    def check_compatible(self, descriptor_space: str, feature_dim: int) -> None:
        """Raise :class:`ReferenceMismatch` unless made with that backbone and dimension."""
        if self.descriptor_space != descriptor_space:
            raise ReferenceMismatch(
                f"references.descriptor_space: made with {self.descriptor_space!r} "
                f"({self.backbone_model or 'unknown model'}), the backbone is "
                f"{descriptor_space!r}; make the references again with this backbone "
                "(gendp-fields make-references)" + RETIRED_SPACES.get(self.descriptor_space, "")
            )
        if self.feature_dim != feature_dim:
            raise ReferenceMismatch(
                f"references.feature_dim: {self.feature_dim}, the backbone gives {feature_dim}"
            )

    def metadata(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "names": list(self.names),
            "descriptor_space": self.descriptor_space,
            "feature_dim": self.feature_dim,
            "backbone_model": self.backbone_model,
            "sources": {
                n: [
                    {"image": s.image, "image_sha256": s.image_sha256, "pixels": s.pixels}
                    for s in srcs
                ]
                for n, srcs in self.sources.items()
            },
            **({"calibration": self.calibration} if self.calibration else {}),
        }

    def content_sha256(self) -> str:
        """Hash of names, descriptor space and descriptor values (what the fields use)."""
        h = hashlib.sha256()
        h.update(json.dumps([self.names, self.descriptor_space]).encode())
        h.update(str(self.descriptors.shape).encode())
        h.update(self.descriptors.tobytes())
        rng = self.calibration_range()
        if rng is not None:  # uncalibrated references keep the hash they always had
            h.update(b"calibration")
            h.update(rng[0].tobytes())
            h.update(rng[1].tobytes())
        return h.hexdigest()

    def save(self, directory: str | Path) -> Path:
        from safetensors.numpy import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        save_file({"descriptors": self.descriptors}, str(d / DESCRIPTORS_FILE))
        (d / META_FILE).write_text(json.dumps(self.metadata(), indent=2))
        return d

    @classmethod
    def load(
        cls,
        directory: str | Path,
        descriptor_space: str | None = None,
        feature_dim: int | None = None,
    ) -> ReferenceDescriptors:
        """Load a reference directory; with ``descriptor_space``/``feature_dim`` also check them."""
        from safetensors.numpy import load_file

        d = Path(directory)
        if not (d / META_FILE).is_file() or not (d / DESCRIPTORS_FILE).is_file():
            raise FileNotFoundError(
                f"references: {d} needs {META_FILE} and {DESCRIPTORS_FILE} "
                "(make them with gendp-fields make-references)"
            )
        meta = json.loads((d / META_FILE).read_text())
        tensors = load_file(str(d / DESCRIPTORS_FILE))
        if "descriptors" not in tensors:
            raise ValueError(f"references: {d / DESCRIPTORS_FILE} has no 'descriptors' tensor")
        refs = cls.from_metadata(meta, tensors["descriptors"])
        if int(meta.get("feature_dim", refs.feature_dim)) != refs.feature_dim:
            raise ReferenceMismatch(
                f"references.feature_dim: the JSON says {meta['feature_dim']}, the tensor has "
                f"{refs.feature_dim}"
            )
        if descriptor_space is not None or feature_dim is not None:
            refs.check_compatible(
                descriptor_space if descriptor_space is not None else refs.descriptor_space,
                feature_dim if feature_dim is not None else refs.feature_dim,
            )
        return refs

    @classmethod
    def from_metadata(cls, meta: dict[str, Any], descriptors: np.ndarray) -> ReferenceDescriptors:
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"references.format_version: {meta.get('format_version')!r} is not {FORMAT_VERSION}"
            )
        sources = {
            n: [
                ReferenceSource(
                    image=s["image"],
                    pixels=[tuple(p) for p in s["pixels"]],
                    image_sha256=s.get("image_sha256", ""),
                )
                for s in srcs
            ]
            for n, srcs in meta.get("sources", {}).items()
        }
        return cls(
            names=list(meta["names"]),
            descriptors=descriptors,
            descriptor_space=meta["descriptor_space"],
            backbone_model=meta.get("backbone_model", ""),
            sources=sources,
            calibration=meta.get("calibration"),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (descriptors as nested lists), for embedding in a checkpoint config."""
        return {**self.metadata(), "descriptors": self.descriptors.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReferenceDescriptors:
        return cls.from_metadata(d, np.asarray(d["descriptors"], dtype=np.float32))
