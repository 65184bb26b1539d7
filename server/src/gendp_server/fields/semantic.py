"""Semantic fields: cosine similarity of fused descriptors with reference descriptors."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def semantic_fields(
    descriptors: torch.Tensor,
    references: torch.Tensor,
    calibration: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Cosine similarity clamped to [0, 1], then each channel's calibration if given.

    descriptors: (B, K, C); references: (M, C); calibration: (lo, hi), each (M,)
    (:mod:`gendp_server.fields.calibration`). Returns (B, K, M) float32; a zero
    descriptor (no valid view) gives 0.
    """
    d = F.normalize(descriptors.float(), dim=-1, eps=1e-8)
    r = F.normalize(references.to(d.device).float(), dim=-1, eps=1e-8)
    sim = torch.einsum("bkc,mc->bkm", d, r).clamp(0.0, 1.0)
    if calibration is None:
        return sim
    lo, hi = (torch.as_tensor(x, device=sim.device).float() for x in calibration)
    return ((sim - lo) / (hi - lo)).clamp(0.0, 1.0)
