"""A straightforward per-view loop implementation of the D3Fields/GenDP fusion (numpy).

Kept as the baseline for ``bench/fields.py`` (and as a second reading of the formula):
for every view, project the points, read the nearest depth, test validity, weigh, sample
the feature map bilinearly (GenDP normalization, ``align_corners=True``), accumulate.
"""

from __future__ import annotations

import numpy as np


def bilinear_align_corners(fmap: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """fmap (C, h, w); grid coordinates in [-1, 1] (align_corners=True), zeros outside.

    Returns (K, C).
    """
    C, h, w = fmap.shape
    x = (gx + 1) / 2 * (w - 1)
    y = (gy + 1) / 2 * (h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    out = np.zeros((len(x), C), dtype=np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - np.abs(x - xi)) * (1 - np.abs(y - yi))
            ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            out[ok] += wgt[ok, None] * fmap[:, yi[ok], xi[ok]].T
    return out


def naive_fuse(
    points: np.ndarray,
    intrinsics: np.ndarray,
    T_camera_frame: np.ndarray,
    depths: np.ndarray,
    features: np.ndarray,
    mu: float = 0.02,
    prescale: float = 1.0,
) -> np.ndarray:
    """points (K, 3); intrinsics (V, 3, 3); T_camera_frame (V, 4, 4); depths (V, H, W)
    metres; features (V, C, h, w). Returns (K, C) fused descriptors (divide by count)."""
    V, H, W = depths.shape
    K = len(points)
    acc = np.zeros((K, features.shape[1]), dtype=np.float32)
    count = np.zeros(K, dtype=np.float32)
    for v in range(V):
        cam = points @ T_camera_frame[v, :3, :3].T + T_camera_frame[v, :3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intrinsics[v, 0, 0] * cam[:, 0] / z + intrinsics[v, 0, 2]
            vv = intrinsics[v, 1, 1] * cam[:, 1] / z + intrinsics[v, 1, 2]
        ui, vi = np.round(u), np.round(vv)
        inside = (ui >= 0) & (ui <= W - 1) & (vi >= 0) & (vi <= H - 1)
        observed = np.zeros(K, dtype=np.float32)
        observed[inside] = depths[v][vi[inside].astype(int), ui[inside].astype(int)]
        observed = np.nan_to_num(observed)
        dr = observed - z
        valid = (observed > 0) & (z > 0) & (dr > -mu)
        weight = np.exp(np.minimum(mu - np.abs(dr), 0) / mu) * valid
        ws, hs = round(W * prescale), round(H * prescale)
        gx = u * prescale / (ws - 1) * 2 - 1
        gy = vv * prescale / (hs - 1) * 2 - 1
        f = bilinear_align_corners(
            features[v], np.nan_to_num(gx, nan=-2), np.nan_to_num(gy, nan=-2)
        )
        acc += weight[:, None] * f
        count += valid
    out = acc / np.maximum(count, 1e-6)[:, None]
    out[count == 0] = 0
    return out
