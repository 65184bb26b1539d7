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


# ---- the fast path: one weighted gather-sum over the stacked feature table ----------------


@dataclass
class Taps:
    """Bilinear taps of every (observation, point) into the stacked (B*V*h*w, C) table.

    index: (B*K, V*4) int64 rows of the table; weight: (B*K, V*4) float32, the bilinear
    weight times the view's fusion weight divided by the normalization (0 for taps outside
    the map and for views that are not valid). The fused descriptor of row ``r`` is
    ``sum_j weight[r, j] * table[index[r, j]]``.
    """

    index: torch.Tensor
    weight: torch.Tensor


def bilinear_taps(
    uv: torch.Tensor,
    image_hw: tuple[int, int],
    feature_hw: tuple[int, int],
    prescale: float,
    mode: Literal["gendp", "geometric"],
) -> tuple[torch.Tensor, torch.Tensor]:
    """The four taps ``grid_sample(mode="bilinear", padding_mode="zeros")`` reads.

    uv: (..., 2) full-image pixels. Returns flat indices into an (h*w) map (..., 4) int64
    (0 for taps outside, whose weight is 0) and weights (..., 4) float32.
    """
    h, w = feature_hw
    # normalized_grid's arithmetic on separate contiguous planes (the same roundings),
    # then grid_sample's unnormalization; elementwise work on contiguous float planes
    # only (int64 and broadcasting kernels are many times slower on the CPU)
    H, W = image_hw
    u, v = uv.float().unbind(-1)
    if mode == "gendp":
        w_s, h_s = round(W * prescale), round(H * prescale)
        gx = (u * prescale) / (w_s - 1) * 2 - 1
        gy = (v * prescale) / (h_s - 1) * 2 - 1
    else:
        gx = (u + 0.5) / W * 2 - 1
        gy = (v + 0.5) / H * 2 - 1
    gx = torch.nan_to_num_(gx, nan=-2.0, posinf=-2.0, neginf=-2.0)
    gy = torch.nan_to_num_(gy, nan=-2.0, posinf=-2.0, neginf=-2.0)
    if mode == "gendp":  # align_corners=True
        x = (gx + 1) * (0.5 * (w - 1))
        y = (gy + 1) * (0.5 * (h - 1))
    else:
        x = ((gx + 1) * w - 1) * 0.5
        y = ((gy + 1) * h - 1) * 0.5
    # far-off points (next to a camera's plane) must not overflow the integer cast
    x = x.clamp_(-2.0, w + 1.0)
    y = y.clamp_(-2.0, h + 1.0)
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    x1, y1 = x0 + 1, y0 + 1
    in_x0 = ((x0 >= 0) & (x0 <= w - 1)).float()
    in_x1 = ((x1 >= 0) & (x1 <= w - 1)).float()
    in_y0 = ((y0 >= 0) & (y0 <= h - 1)).float()
    in_y1 = ((y1 >= 0) & (y1 <= h - 1)).float()
    wx0, wx1 = (1 - fx) * in_x0, fx * in_x1
    wy0, wy1 = (1 - fy) * in_y0, fy * in_y1
    # taps in the order (x0, y0), (x1, y0), (x0, y1), (x1, y1); a tap outside reads row 0
    # with weight 0 (row numbers are exact in float32 up to 2**24)
    xc0, xc1 = x0 * in_x0, x1 * in_x1
    r0, r1 = y0 * in_y0 * w, y1 * in_y1 * w
    weight = torch.stack([wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1], dim=-1)
    index = torch.stack([r0 + xc0, r0 + xc1, r1 + xc0, r1 + xc1], dim=-1)
    index = torch.where(weight > 0, index, torch.zeros_like(index)).long()
    return index, weight


def view_weights(
    proj: Projection, normalization: Literal["count", "weight_sum"] = "count"
) -> torch.Tensor:
    """(B, V, K) float32 ``valid * weight / denominator``; zero for a point with no valid view."""
    w = proj.weight.float()
    if normalization == "count":
        denom = proj.n_valid.float()
    elif normalization == "weight_sum":
        denom = w.sum(dim=1)
    else:
        raise ValueError(f"normalization: unknown {normalization!r} (count or weight_sum)")
    scale = torch.where(
        proj.n_valid > 0, 1.0 / denom.clamp(min=_EPS), torch.zeros_like(denom)
    )  # (B, K)
    return w * scale[:, None, :]


def fusion_taps(
    proj: Projection,
    image_hw: tuple[int, int],
    feature_hw: tuple[int, int],
    prescale: float = 1.0,
    mode: Literal["gendp", "geometric"] = "gendp",
    normalization: Literal["count", "weight_sum"] = "count",
) -> Taps:
    """Per point, the V*4 table rows and weights whose weighted sum is its fused descriptor."""
    B, V, K = proj.weight.shape
    h, w = feature_hw
    index, bil = bilinear_taps(proj.uv, image_hw, feature_hw, prescale, mode)  # (B, V, K, 4)
    weight = bil * view_weights(proj, normalization)[..., None]
    base = torch.arange(B * V, device=index.device).reshape(B, V, 1, 1) * (h * w)
    index = (index + base).permute(0, 2, 1, 3).reshape(B * K, V * 4)
    weight = weight.permute(0, 2, 1, 3).reshape(B * K, V * 4)
    return Taps(index=index, weight=weight)


def gather_sum(table: torch.Tensor, taps: Taps) -> torch.Tensor:
    """(R, C) rows ``sum_j taps.weight[r, j] * table[taps.index[r, j]]`` as float32.

    table: (N, C) float (one ``embedding_bag`` call, nothing of size (R, V*4, C) is built)
    or any dtype with a few channels (uint8 colours: gathered, then weighed in float32).
    """
    if table.is_floating_point():
        w = taps.weight.to(table.dtype)
        return F.embedding_bag(taps.index, table, per_sample_weights=w, mode="sum").float()
    rows = table[taps.index].float()  # (R, V*4, C), C tiny
    return torch.einsum("rj,rjc->rc", taps.weight, rows)


def fuse_features(
    proj: Projection,
    features: torch.Tensor,
    image_hw: tuple[int, int],
    prescale: float = 1.0,
    mode: Literal["gendp", "geometric"] = "gendp",
    normalization: Literal["count", "weight_sum"] = "count",
) -> torch.Tensor:
    """``fuse_descriptors(proj, sample_features(features, proj.uv, ...))`` in one gather-sum.

    features: (B, V, C, h, w); channels-last memory (what the ViT and the rgb backbone
    produce) makes the (B*V*h*w, C) table a free view. Returns (B, K, C) float32.
    """
    B, V, C, h, w = features.shape
    K = proj.weight.shape[2]
    table = features.permute(0, 1, 3, 4, 2).reshape(B * V * h * w, C)
    taps = fusion_taps(proj, image_hw, (h, w), prescale, mode, normalization)
    return gather_sum(table, taps).reshape(B, K, C)


def fuse_colors(
    proj: Projection,
    images: torch.Tensor,
    normalization: Literal["count", "weight_sum"] = "count",
    mode: Literal["gendp", "geometric"] = "gendp",
    centre: float = 0.0,
) -> torch.Tensor:
    """Fused pixel colour ``colour / 255 - centre``, sampled at full resolution (prescale 1).

    images: (B, V, H, W, 3) uint8, read where the taps fall (no float copy of the images).
    Returns (B, K, 3) float32; equals ``fuse_descriptors`` of ``sample_features`` of the
    images divided by 255 minus ``centre`` (the rgb backbone's features with its centre;
    0 gives the colour in [0, 1]). The centre is subtracted once per unit of tap weight, so
    taps outside the image (zero padding) and points with no valid view match the
    reference path exactly.
    """
    B, V, H, W, _ = images.shape
    K = proj.weight.shape[2]
    taps = fusion_taps(proj, (H, W), (H, W), 1.0, mode, normalization)
    fused = gather_sum(images.reshape(B * V * H * W, 3), taps) / 255.0
    if centre:
        fused = fused - centre * taps.weight.sum(dim=1, keepdim=True)
    return fused.reshape(B, K, 3)


def surface_distance(
    points: torch.Tensor,
    intrinsics: torch.Tensor,
    T_camera_frame: torch.Tensor,
    depth: torch.Tensor,
    mu: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``fused_depth_difference`` and ``n_valid`` of one observation's points, lean.

    The same numbers as ``project_and_weigh`` + ``fused_depth_difference`` without the
    weights, pixel coordinates and (B, V, K, 3) layouts the surface filter does not need.
    points: (N, 3); intrinsics: (V, 3, 3); T_camera_frame: (V, 4, 4); depth: (V, H, W)
    metres, 0 or NaN = none. Returns dist (N,) and n_valid (N,) int64.
    """
    V, H, W = depth.shape
    R = T_camera_frame[:, :3, :3]
    t = T_camera_frame[:, :3, 3]
    cam = torch.einsum("vij,kj->vik", R, points) + t[:, :, None]  # (V, 3, N)
    x, y, z = cam.unbind(1)
    safe_z = torch.where(z.abs() > _EPS, z, torch.full_like(z, _EPS))
    u = intrinsics[:, 0, 0, None] * x / safe_z + intrinsics[:, 0, 2, None]
    v = intrinsics[:, 1, 1, None] * y / safe_z + intrinsics[:, 1, 2, None]
    ui = torch.round(u)
    vi = torch.round(v)
    inside = (ui >= 0) & (ui <= W - 1) & (vi >= 0) & (vi <= H - 1)  # False for NaN
    flat = (vi.clamp(0, H - 1) * W + ui.clamp(0, W - 1)).long()
    observed = torch.gather(depth.reshape(V, H * W), 1, flat)
    dr = observed - z
    # observed > 0 is False for NaN depth
    valid = inside & (observed > 0) & (z > 0) & (dr > -mu)
    n = valid.sum(dim=0)
    s = torch.where(valid, dr.clamp(-mu, mu), torch.zeros_like(dr)).sum(dim=0)
    return torch.where(n > 0, s / n.clamp(min=1), torch.full_like(s, mu)), n
