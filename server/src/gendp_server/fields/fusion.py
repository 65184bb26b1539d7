"""D3Fields descriptor fusion, vectorized over observations, views and points.

For point ``p`` and view ``v`` (GenDP/D3Fields):

- project ``p`` with ``K_v`` and ``T_camera_frame_v``; ``point_depth`` is its camera z;
- ``observed_depth`` is the view's depth at the projected pixel (nearest pixel; 0 outside
  the image, for NaN, or for no measurement);
- ``dr = observed_depth - point_depth``; the view is valid when ``observed_depth > 0``,
  ``point_depth > 0`` and ``dr > -mu``;
- weight ``exp(min(mu - |dr|, 0) / mu)``;
- fused feature ``sum_v valid * weight * feature_v(p)`` divided by the number of valid
  views (``count``, GenDP) or by the sum of valid weights (``weight_sum``); zero when no
  view is valid.

The fused depth difference (``dr`` clipped to ``[-mu, mu]``, averaged over valid views)
tells how far a point is from the observed surface (used to keep surface points).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

_EPS = 1e-6


@dataclass
class Projection:
    """Points seen from every view.

    uv: (B, V, K, 2) pixel coordinates (x right, y down; pixel centres at integers);
    point_depth: (B, V, K) camera z; observed_depth: (B, V, K) metres (0 = none);
    valid: (B, V, K) bool; weight: (B, V, K) float (0 where not valid).
    """

    uv: torch.Tensor
    point_depth: torch.Tensor
    observed_depth: torch.Tensor
    valid: torch.Tensor
    weight: torch.Tensor

    @property
    def depth_difference(self) -> torch.Tensor:
        """(B, V, K) ``dr = observed_depth - point_depth``."""
        return self.observed_depth - self.point_depth

    @property
    def n_valid(self) -> torch.Tensor:
        """(B, K) number of valid views per point."""
        return self.valid.sum(dim=1)


def project_and_weigh(
    points: torch.Tensor,
    intrinsics: torch.Tensor,
    T_camera_frame: torch.Tensor,
    depth: torch.Tensor,
    mu: float,
) -> Projection:
    """Project points into every view and compute validity and weights.

    points: (B, K, 3) in the frame; intrinsics: (B, V, 3, 3); T_camera_frame: (B, V, 4, 4)
    frame-to-camera; depth: (B, V, H, W) metres, 0 or NaN = no measurement.
    """
    B, V, H, W = depth.shape
    R = T_camera_frame[..., :3, :3]
    t = T_camera_frame[..., :3, 3]
    cam = torch.einsum("bvij,bkj->bvki", R, points) + t[:, :, None, :]  # (B, V, K, 3)
    z = cam[..., 2]
    safe_z = torch.where(z.abs() > _EPS, z, torch.full_like(z, _EPS))
    fx = intrinsics[..., 0, 0, None]
    fy = intrinsics[..., 1, 1, None]
    cx = intrinsics[..., 0, 2, None]
    cy = intrinsics[..., 1, 2, None]
    u = fx * cam[..., 0] / safe_z + cx
    v = fy * cam[..., 1] / safe_z + cy
    uv = torch.stack([u, v], dim=-1)

    # nearest-pixel depth lookup (what grid_sample(mode="nearest", align_corners=True) does
    # after normalizing by the image size), 0 outside the image
    ui = torch.round(u)
    vi = torch.round(v)
    inside = (ui >= 0) & (ui <= W - 1) & (vi >= 0) & (vi <= H - 1) & torch.isfinite(u + v)
    flat = (vi.clamp(0, H - 1) * W + ui.clamp(0, W - 1)).long()  # (B, V, K)
    observed = torch.gather(depth.reshape(B, V, H * W), 2, flat)
    observed = torch.nan_to_num(observed, nan=0.0, posinf=0.0, neginf=0.0)
    observed = torch.where(inside, observed, torch.zeros_like(observed))

    dr = observed - z
    valid = (observed > 0) & (z > 0) & (dr > -mu)
    weight = torch.exp(torch.clamp(mu - dr.abs(), max=0.0) / mu)
    weight = torch.where(valid, weight, torch.zeros_like(weight))
    return Projection(uv=uv, point_depth=z, observed_depth=observed, valid=valid, weight=weight)


def fused_depth_difference(proj: Projection, mu: float) -> torch.Tensor:
    """(B, K) mean over valid views of ``dr`` clipped to [-mu, mu]; ``mu`` with no valid view."""
    dr = proj.depth_difference.clamp(-mu, mu)
    n = proj.n_valid
    s = torch.where(proj.valid, dr, torch.zeros_like(dr)).sum(dim=1)
    return torch.where(n > 0, s / n.clamp(min=1), torch.full_like(s, mu))


def normalized_grid(
    uv: torch.Tensor,
    image_hw: tuple[int, int],
    prescale: float,
    mode: Literal["gendp", "geometric"],
) -> tuple[torch.Tensor, bool]:
    """Pixel coordinates (..., 2) of the full image -> grid_sample coordinates in [-1, 1].

    ``gendp``: the pixel is first scaled by ``prescale`` (GenDP resizes 640x480 to 320x240)
    and divided by (size - 1) of that image; sampled with ``align_corners=True``.
    ``geometric``: pixel centres map onto the feature map exactly (``align_corners=False``).
    Returns (grid, align_corners).
    """
    H, W = image_hw
    if mode == "gendp":
        w_s, h_s = round(W * prescale), round(H * prescale)
        gx = (uv[..., 0] * prescale) / (w_s - 1) * 2 - 1
        gy = (uv[..., 1] * prescale) / (h_s - 1) * 2 - 1
        return torch.stack([gx, gy], dim=-1), True
    gx = (uv[..., 0] + 0.5) / W * 2 - 1
    gy = (uv[..., 1] + 0.5) / H * 2 - 1
    return torch.stack([gx, gy], dim=-1), False


def sample_features(
    features: torch.Tensor,
    uv: torch.Tensor,
    image_hw: tuple[int, int],
    prescale: float = 1.0,
    mode: Literal["gendp", "geometric"] = "gendp",
) -> torch.Tensor:
    """Bilinear feature of every view at every projected pixel, zero outside.

    features: (B, V, C, h, w); uv: (B, V, K, 2) full-image pixels. Returns (B, V, K, C).
    """
    B, V, C, h, w = features.shape
    K = uv.shape[2]
    grid, align = normalized_grid(uv.to(features.dtype), image_hw, prescale, mode)
    grid = torch.nan_to_num(grid, nan=-2.0, posinf=-2.0, neginf=-2.0)
    out = F.grid_sample(
        features.reshape(B * V, C, h, w),
        grid.reshape(B * V, 1, K, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=align,
    )  # (B*V, C, 1, K)
    return out.reshape(B, V, C, K).transpose(2, 3)


def fuse_descriptors(
    proj: Projection,
    view_features: torch.Tensor,
    normalization: Literal["count", "weight_sum"] = "count",
) -> torch.Tensor:
    """Fused descriptor per point.

    view_features: (B, V, K, C) sampled per view. Returns (B, K, C) float32; zero for a
    point with no valid view.
    """
    w = proj.weight.to(view_features.dtype)  # (B, V, K), 0 where invalid
    summed = torch.einsum("bvk,bvkc->bkc", w, view_features)
    if normalization == "count":
        denom = proj.n_valid.to(summed.dtype)
    elif normalization == "weight_sum":
        denom = w.sum(dim=1)
    else:
        raise ValueError(f"normalization: unknown {normalization!r} (count or weight_sum)")
    out = summed / denom.clamp(min=_EPS)[..., None]
    return torch.where((proj.n_valid > 0)[..., None], out, torch.zeros_like(out)).float()
