"""Making reference descriptors from picked pixels, and their preview heatmaps.

A reference is the mean of the backbone's features at every picked pixel over every
image it was picked on (GenDP averages over a few images). Features are sampled with
the same rule as the fusion (``FieldsConfig.feature_sampling``).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from gendp_server.fields.backbones import Backbone
from gendp_server.fields.fusion import normalized_grid, sample_features
from gendp_server.fields.references import ReferenceDescriptors, ReferenceSource

Picks = dict[str, dict[int, list[tuple[float, float]]]]
"""reference name -> image index -> (x, y) pixels picked on that image."""


@torch.inference_mode()
def image_features(backbone: Backbone, images: list[np.ndarray]) -> torch.Tensor:
    """(N, C, h, w) features of N equally sized (H, W, 3) uint8 images."""
    sizes = {im.shape for im in images}
    if len(sizes) != 1:
        raise ValueError(f"images: all images must have the same size, got {sorted(sizes)}")
    return backbone.extract(torch.from_numpy(np.stack(images)))


@torch.inference_mode()
def make_references(
    backbone: Backbone,
    images: list[np.ndarray],
    picks: Picks,
    image_names: list[str] | None = None,
    feature_sampling: Literal["gendp", "geometric"] = "gendp",
    backbone_model: str = "",
    features: torch.Tensor | None = None,
) -> ReferenceDescriptors:
    """Average the features at the picked pixels into one descriptor per reference.

    images: N (H, W, 3) uint8; picks: see :data:`Picks` (pixels outside an image are an
    error). ``features`` may pass precomputed :func:`image_features`.
    """
    if not picks:
        raise ValueError("picks: no reference to make")
    names = image_names or [f"image{i}" for i in range(len(images))]
    feats = image_features(backbone, images) if features is None else features
    H, W = images[0].shape[:2]
    descriptors = []
    sources: dict[str, list[ReferenceSource]] = {}
    for ref_name, per_image in picks.items():
        samples = []
        sources[ref_name] = []
        for i, pixels in per_image.items():
            if not 0 <= i < len(images):
                raise ValueError(f"picks[{ref_name!r}]: image index {i} out of range")
            if not pixels:
                continue
            uv = torch.tensor(pixels, dtype=torch.float32, device=feats.device)
            if (
                (uv[:, 0] < 0).any()
                or (uv[:, 0] > W - 1).any()
                or (uv[:, 1] < 0).any()
                or (uv[:, 1] > H - 1).any()
            ):
                raise ValueError(
                    f"picks[{ref_name!r}][{names[i]}]: pixel outside the {W}x{H} image: {pixels}"
                )
            f = sample_features(
                feats[i][None, None],
                uv[None, None],
                (H, W),
                backbone.sampling_prescale,
                feature_sampling,
            )[0, 0]  # (P, C)
            samples.append(f)
            sources[ref_name].append(
                ReferenceSource(
                    image=names[i],
                    pixels=[(float(x), float(y)) for x, y in pixels],
                    image_sha256=hashlib.sha256(
                        np.ascontiguousarray(images[i]).tobytes()
                    ).hexdigest(),
                )
            )
        if not samples:
            raise ValueError(f"picks[{ref_name!r}]: no pixel picked")
        descriptors.append(torch.cat(samples).float().mean(dim=0))
    return ReferenceDescriptors(
        names=list(picks),
        descriptors=torch.stack(descriptors).cpu().numpy(),
        descriptor_space=backbone.descriptor_space,
        backbone_model=backbone_model,
        sources=sources,
    )


@torch.inference_mode()
def similarity_maps(
    features: torch.Tensor,
    reference: np.ndarray,
    image_hw: tuple[int, int],
    sampling_prescale: float,
    feature_sampling: Literal["gendp", "geometric"] = "gendp",
) -> np.ndarray:
    """Cosine similarity (clamped to [0, 1]) of every pixel with one reference.

    features: (N, C, h, w); reference: (C,). Returns (N, H, W) float32; the similarity
    is computed on the feature grid and sampled at every pixel like the fusion does.
    """
    f = F.normalize(features.float(), dim=1)
    r = F.normalize(torch.as_tensor(reference, device=f.device).float(), dim=0)
    sim = torch.einsum("nchw,c->nhw", f, r)[:, None]  # (N, 1, h, w)
    H, W = image_hw
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij"
    )
    uv = torch.stack([u, v], dim=-1).to(f.device)
    grid, align = normalized_grid(uv, image_hw, sampling_prescale, feature_sampling)
    grid = grid[None].expand(sim.shape[0], H, W, 2)
    out = F.grid_sample(sim, grid, mode="bilinear", padding_mode="border", align_corners=align)
    return out[:, 0].clamp(0, 1).cpu().numpy()


def write_previews(
    out_dir: str | Path,
    references: ReferenceDescriptors,
    images: list[np.ndarray],
    features: torch.Tensor,
    sampling_prescale: float,
    image_names: list[str] | None = None,
    feature_sampling: Literal["gendp", "geometric"] = "gendp",
) -> list[Path]:
    """One PNG per reference: every image with its similarity heatmap and the picked pixels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = image_names or [f"image{i}" for i in range(len(images))]
    paths = []
    for m, ref_name in enumerate(references.names):
        sims = similarity_maps(
            features,
            references.descriptors[m],
            images[0].shape[:2],
            sampling_prescale,
            feature_sampling,
        )
        n = len(images)
        fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 5.0), squeeze=False)
        picked = {s.image: s.pixels for s in references.sources.get(ref_name, [])}
        for i in range(n):
            axes[0, i].imshow(images[i])
            axes[1, i].imshow(images[i])
            axes[1, i].imshow(sims[i], cmap="inferno", vmin=0, vmax=1, alpha=0.7)
            for x, y in picked.get(names[i], []):
                for ax in axes[:, i]:
                    ax.plot(x, y, "c+", markersize=10, markeredgewidth=2)
            axes[0, i].set_title(Path(names[i]).name, fontsize=8)
            for ax in axes[:, i]:
                ax.axis("off")
        fig.suptitle(f"reference {ref_name!r}: similarity ({references.descriptor_space})")
        fig.tight_layout()
        path = out_dir / f"preview_{_safe(ref_name)}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
