"""Semantic fields: cosine similarity of fused descriptors with reference descriptors."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def semantic_fields(descriptors: torch.Tensor, references: torch.Tensor) -> torch.Tensor:
    """Cosine similarity clamped to [0, 1].

    descriptors: (B, K, C); references: (M, C). Returns (B, K, M) float32; a zero
    descriptor (no valid view) gives 0.
    """
    d = F.normalize(descriptors.float(), dim=-1, eps=1e-8)
    r = F.normalize(references.to(d.device).float(), dim=-1, eps=1e-8)
    return torch.einsum("bkc,mc->bkm", d, r).clamp(0.0, 1.0)
