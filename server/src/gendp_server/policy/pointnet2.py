"""GenDP's PointNet++ encoder: single-scale grouping, no BatchNorm.

Sampling and grouping are written in torch: batched farthest-point sampling for the
centres, ball query, and gathering of neighbourhoods.
"""

from __future__ import annotations

import torch
from torch import nn

from gendp_server.policy.config import PointNet2EncoderConfig


def farthest_point_sample(xyz: torch.Tensor, num_centres: int) -> torch.Tensor:
    """``xyz (B, N, 3) -> indices (B, S)`` by iterative farthest-point sampling from index 0."""
    b, n, _ = xyz.shape
    if num_centres >= n:
        return torch.arange(n, device=xyz.device).expand(b, n).clone()
    idx = torch.zeros(b, num_centres, dtype=torch.long, device=xyz.device)
    dist = torch.full((b, n), float("inf"), device=xyz.device, dtype=xyz.dtype)
    farthest = torch.zeros(b, dtype=torch.long, device=xyz.device)
    batch = torch.arange(b, device=xyz.device)
    for i in range(num_centres):
        idx[:, i] = farthest
        centre = xyz[batch, farthest][:, None, :]
        dist = torch.minimum(dist, ((xyz - centre) ** 2).sum(-1))
        farthest = dist.argmax(dim=-1)
    return idx


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``points (B, N, C)``, ``idx (B, ...)`` -> ``(B, ..., C)``."""
    b = points.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, points.shape[-1]))
    return out.reshape(*idx.shape, points.shape[-1])


def ball_query(
    xyz: torch.Tensor, centres: torch.Tensor, radius: float, num_samples: int
) -> torch.Tensor:
    """Indices ``(B, S, num_samples)`` of the first points of ``xyz (B, N, 3)`` within
    ``radius`` of each of ``centres (B, S, 3)``; short neighbourhoods repeat their first
    member (a centre taken from ``xyz`` always has itself)."""
    n = xyz.shape[1]
    d2 = torch.cdist(centres, xyz).square()
    order = torch.arange(n, device=xyz.device).expand_as(d2)
    idx = torch.where(d2 <= radius * radius, order, torch.full_like(order, n))
    k = min(num_samples, n)
    idx = idx.topk(k, dim=-1, largest=False, sorted=True).values
    first = idx[..., :1]
    first = torch.where(first == n, torch.zeros_like(first), first)
    idx = torch.where(idx == n, first.expand_as(idx), idx)
    if k < num_samples:
        idx = torch.cat([idx, first.expand(*idx.shape[:2], num_samples - k)], dim=-1)
    return idx


class SetAbstraction(nn.Module):
    """``xyz (B, N, 3), features (B, N, C) -> xyz (B, S, 3), features (B, S, mlp[-1])``."""

    def __init__(
        self,
        in_channels: int,
        mlp: list[int],
        num_centres: int | None,
        radius: float | None,
        num_samples: int | None,
    ) -> None:
        super().__init__()
        self.num_centres, self.radius, self.num_samples = num_centres, radius, num_samples
        layers: list[nn.Module] = []
        c = in_channels + 3
        for h in mlp:
            layers += [nn.Conv2d(c, h, 1), nn.ReLU()]
            c = h
        self.mlp = nn.Sequential(*layers)

    def forward(
        self, xyz: torch.Tensor, features: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.num_centres is None:
            new_xyz = xyz.new_zeros(xyz.shape[0], 1, 3)
            grouped = xyz[:, None]  # (B, 1, N, 3): absolute coordinates
            if features is not None:
                grouped = torch.cat([grouped, features[:, None]], dim=-1)
        else:
            centre_idx = farthest_point_sample(xyz.detach(), self.num_centres)
            new_xyz = gather_points(xyz, centre_idx)
            nbr = ball_query(xyz.detach(), new_xyz.detach(), self.radius, self.num_samples)
            grouped = gather_points(xyz, nbr) - new_xyz[:, :, None]  # (B, S, ns, 3)
            if features is not None:
                grouped = torch.cat([grouped, gather_points(features, nbr)], dim=-1)
        out = self.mlp(grouped.permute(0, 3, 1, 2))  # (B, C', S, ns)
        return new_xyz, out.amax(dim=-1).transpose(1, 2)


class PointNet2Encoder(nn.Module):
    """``points (B, K, 3 + M) -> (B, fc_dims[-1])``; xyz groups, the M channels are features."""

    def __init__(self, in_channels: int, config: PointNet2EncoderConfig) -> None:
        super().__init__()
        self.num_features = in_channels - 3
        c = self.num_features
        sas = []
        for sa in config.set_abstractions:
            sas.append(SetAbstraction(c, sa.mlp, sa.num_centres, sa.radius, sa.num_samples))
            c = sa.mlp[-1]
        self.set_abstractions = nn.ModuleList(sas)
        fc: list[nn.Module] = []
        for i, h in enumerate(config.fc_dims):
            fc.append(nn.Linear(c, h))
            if i < len(config.fc_dims) - 1:
                fc += [nn.ReLU(), nn.Dropout(config.dropout)]
            c = h
        self.fc = nn.Sequential(*fc)
        self.out_dim = c

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xyz = points[..., :3].contiguous()
        features = points[..., 3:].contiguous() if self.num_features > 0 else None
        for sa in self.set_abstractions:
            xyz, features = sa(xyz, features)
        return self.fc(features.reshape(features.shape[0], -1))
