"""Per-dimension limits normalizer (Diffusion Policy's ``LinearNormalizer``, mode "limits")."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

RANGE_EPS = 1e-4
"""A dimension whose range is below this is constant: it maps to 0 (and back to its value)."""


class LinearNormalizer(nn.Module):
    """Maps ``[min, max]`` per dimension to ``[-1, 1]``; constant dimensions map to 0.

    ``normalize(x (..., D)) -> (..., D)`` and ``unnormalize`` are exact inverses for
    non-constant dimensions. The statistics are buffers that are not saved in the
    state dict: checkpoints keep them in ``config.json`` (`to_dict` / `from_dict`).
    """

    def __init__(self, input_min: np.ndarray, input_max: np.ndarray) -> None:
        super().__init__()
        lo = np.asarray(input_min, dtype=np.float64).reshape(-1)
        hi = np.asarray(input_max, dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape:
            raise ValueError(f"normalizer: min {lo.shape} and max {hi.shape} differ in shape")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError("normalizer: min/max contain NaN or infinite values")
        if (hi < lo).any():
            raise ValueError(f"normalizer: max < min in dims {np.nonzero(hi < lo)[0].tolist()}")
        self.input_min = lo
        self.input_max = hi
        span = hi - lo
        constant = span < RANGE_EPS
        scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span))
        offset = np.where(constant, -lo, -1.0 - scale * lo)
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float32), persistent=False)
        self.register_buffer("offset", torch.tensor(offset, dtype=torch.float32), persistent=False)

    @property
    def dim(self) -> int:
        return int(self.input_min.shape[0])

    @classmethod
    def fit(cls, data: np.ndarray) -> LinearNormalizer:
        """Fit on ``data (N, D)`` (or ``(..., D)``)."""
        data = np.asarray(data, dtype=np.float64)
        if data.ndim < 1 or data.size == 0:
            raise ValueError("normalizer: cannot fit on empty data")
        flat = data.reshape(-1, data.shape[-1])
        return cls(flat.min(axis=0), flat.max(axis=0))

    @classmethod
    def identity(cls, dim: int) -> LinearNormalizer:
        """Maps [-1, 1] to itself."""
        return cls(-np.ones(dim), np.ones(dim))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``x (..., D)`` in data units -> normalized."""
        return x * self.scale.to(x.dtype) + self.offset.to(x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """``x (..., D)`` normalized -> data units."""
        return (x - self.offset.to(x.dtype)) / self.scale.to(x.dtype)

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": "limits",
            "input_min": self.input_min.tolist(),
            "input_max": self.input_max.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LinearNormalizer:
        if d.get("mode", "limits") != "limits":
            raise ValueError(f"normalizer.mode: unsupported {d.get('mode')!r}")
        return cls(np.asarray(d["input_min"]), np.asarray(d["input_max"]))
