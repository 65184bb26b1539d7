"""DP3's LayerNorm PointNet encoder."""

from __future__ import annotations

import torch
from torch import nn


class DP3PointNet(nn.Module):
    """``points (B, K, C) -> (B, out_dim)``: per-point Linear+LayerNorm+ReLU, max-pool, Linear+LayerNorm."""

    def __init__(self, in_channels: int, hidden_dims: list[int], out_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for h in hidden_dims:
            layers += [nn.Linear(c, h), nn.LayerNorm(h), nn.ReLU()]
            c = h
        self.mlp = nn.Sequential(*layers)
        self.final_projection = nn.Sequential(nn.Linear(c, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.final_projection(self.mlp(points).amax(dim=1))
