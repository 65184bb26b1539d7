"""Point-cloud geometry: back-projection, workspace crop, voxel downsampling, FPS.

Cameras follow the OpenCV convention (x right, y down, z forward); ``T_frame_camera``
maps camera coordinates to the frame the cloud is built in.
"""

from __future__ import annotations

import fpsample
import numpy as np
import torch


def pixel_rays(K: np.ndarray, height: int, width: int, stride: int = 1) -> np.ndarray:
    """Camera-frame ray directions with z = 1 for every ``stride``-th pixel.

    Returns (h, w, 3) float32 with ``h = ceil(height / stride)``.
    """
    v, u = np.mgrid[0:height:stride, 0:width:stride].astype(np.float32)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)


class RayCache:
    """Per-camera ray directions in the output frame, cached (cameras rarely move).

    ``rays(K, T_frame_camera, H, W, stride)`` returns (3, h, w) float32 planes (x, y, z of
    the direction whose camera z is 1) and the camera origin (3,), on ``device``.
    """

    def __init__(self, device: torch.device, max_entries: int = 32) -> None:
        self.device = device
        self.max_entries = max_entries
        self._cache: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}
        self._boxes: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}

    def rays(
        self, K: np.ndarray, T_frame_camera: np.ndarray, height: int, width: int, stride: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        T32 = np.asarray(T_frame_camera, dtype=np.float32)
        key = (
            np.asarray(K, dtype=np.float64).tobytes()
            + T32.tobytes()
            + np.array([height, width, stride]).tobytes()
        )
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        rays_cam = pixel_rays(K, height, width, stride)  # (h, w, 3)
        planes = np.ascontiguousarray(np.moveaxis(rays_cam @ T32[:3, :3].T, -1, 0))
        value = (
            torch.from_numpy(planes).to(self.device),
            torch.from_numpy(T32[:3, 3].copy()).to(self.device),
        )
        if len(self._cache) >= self.max_entries:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = value
        return value

    def box_depths(
        self,
        K: np.ndarray,
        T_frame_camera: np.ndarray,
        height: int,
        width: int,
        stride: int,
        low: np.ndarray,
        high: np.ndarray,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``rays(...)`` plus :func:`ray_box_depths` of the box [low, high], cached."""
        rays, origin = self.rays(K, T_frame_camera, height, width, stride)
        key = (
            np.asarray(K, dtype=np.float64).tobytes()
            + np.asarray(T_frame_camera, dtype=np.float32).tobytes()
            + np.array([height, width, stride]).tobytes()
            + np.asarray([low, high], dtype=np.float64).tobytes()
        )
        hit = self._boxes.get(key)
        if hit is None:
            hit = ray_box_depths(rays, origin, low, high)
            if len(self._boxes) >= self.max_entries:
                self._boxes.pop(next(iter(self._boxes)))
            self._boxes[key] = hit
        return rays, origin, hit[0], hit[1]


def backproject_and_crop(
    depth_m: torch.Tensor,
    rays: torch.Tensor,
    origin: torch.Tensor,
    low: np.ndarray,
    high: np.ndarray,
    stride: int = 1,
) -> torch.Tensor:
    """Back-project one depth map and keep the points inside [low, high].

    depth_m: (H, W) metres, 0 = none (NaN must already be 0); rays: (3, h, w) from
    :class:`RayCache`; origin: (3,). Returns (N, 3) float32 on the depth's device.
    """
    d = depth_m[::stride, ::stride]
    x = torch.addcmul(origin[0], d, rays[0])
    y = torch.addcmul(origin[1], d, rays[1])
    z = torch.addcmul(origin[2], d, rays[2])
    m = d > 0
    for c, lo, hi in ((x, low[0], high[0]), (y, low[1], high[1]), (z, low[2], high[2])):
        m &= c >= float(lo)
        m &= c <= float(hi)
    return torch.stack([x[m], y[m], z[m]], dim=-1)


def ray_box_depths(
    rays: torch.Tensor, origin: torch.Tensor, low: np.ndarray, high: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pixel, the depth interval in which ``origin + depth * ray`` is inside the box.

    rays: (3, h, w), origin: (3,) as from :class:`RayCache` (ray z = 1 in the camera, so
    the ray parameter is the depth). Returns (d_min, d_max) (h, w) float32, widened by a
    relative 1e-4 + 1 mm so that it never drops a point the exact box test keeps; d_min
    is > 0, and d_min > d_max for rays that miss the box.
    """
    r = rays.double().cpu().numpy().reshape(3, -1)
    o = origin.double().cpu().numpy()
    t_lo = np.zeros(r.shape[1])
    t_hi = np.full(r.shape[1], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            t1 = (float(low[a]) - o[a]) / r[a]
            t2 = (float(high[a]) - o[a]) / r[a]
            parallel = r[a] == 0
            inside = float(low[a]) <= o[a] <= float(high[a])
            near = np.where(parallel, -np.inf if inside else np.inf, np.minimum(t1, t2))
            far = np.where(parallel, np.inf if inside else -np.inf, np.maximum(t1, t2))
            t_lo = np.maximum(t_lo, near)
            t_hi = np.minimum(t_hi, far)
    d_min = np.maximum(t_lo * (1 - 1e-4) - 1e-3, 1e-9)
    d_max = t_hi * (1 + 1e-4) + 1e-3
    d_max = np.where(t_hi >= t_lo, d_max, 0.0)  # missed: empty interval
    shape = rays.shape[1:]
    return (
        torch.from_numpy(d_min.reshape(shape).astype(np.float32)).to(rays.device),
        torch.from_numpy(np.minimum(d_max, 1e30).reshape(shape).astype(np.float32)).to(rays.device),
    )


def backproject_and_crop_interval(
    depth_m: torch.Tensor,
    rays: torch.Tensor,
    origin: torch.Tensor,
    d_min: torch.Tensor,
    d_max: torch.Tensor,
    low: np.ndarray,
    high: np.ndarray,
    stride: int = 1,
) -> torch.Tensor:
    """:func:`backproject_and_crop` that back-projects only the pixels whose depth lies in
    the ray's box interval (:func:`ray_box_depths`), then applies the exact box test to
    those few: the same points, in the same order, for a fraction of the work.
    """
    d = depth_m[::stride, ::stride].reshape(-1)
    idx = ((d >= d_min.reshape(-1)) & (d <= d_max.reshape(-1))).nonzero().squeeze(1)
    dd = d[idx]
    pts = torch.addcmul(origin[:, None], rays.reshape(3, -1).index_select(1, idx), dd)  # (3, n)
    lo = torch.as_tensor(np.asarray(low, dtype=np.float32), device=pts.device)[:, None]
    hi = torch.as_tensor(np.asarray(high, dtype=np.float32), device=pts.device)[:, None]
    keep = (dd > 0) & ((pts >= lo) & (pts <= hi)).all(dim=0)
    return pts.index_select(1, keep.nonzero().squeeze(1)).T.contiguous()


def voxel_downsample(points: np.ndarray, voxel_size: float, origin: np.ndarray) -> np.ndarray:
    """Indices of one point per occupied voxel (the first in input order), sorted.

    points: (N, 3) inside a box starting at ``origin``. Returns (M,) int64.
    """
    if voxel_size <= 0 or len(points) == 0:
        return np.arange(len(points))
    # coordinate planes (3, N): every step below runs on contiguous rows (numpy's axis-0
    # work on an (N, 3) array is several times slower)
    planes = np.ascontiguousarray(np.asarray(points).T)
    o = np.asarray(origin).reshape(3, 1)
    qf = np.floor((planes - o) / np.float32(voxel_size))  # (3, N) whole numbers
    q = [row - row.min() for row in qf]
    dims = np.array([int(c.max()) + 1 for c in q], dtype=np.int64)
    key = (q[0].astype(np.int64) * dims[1] + q[1].astype(np.int64)) * dims[2] + q[2].astype(
        np.int64
    )
    # np.unique(key, return_index=True) needs a stable argsort; sorting key * N + index
    # (an unstable, SIMD sort of plain integers) orders the same way and is several
    # times faster. The voxel count times N stays far below 2**63 for any real cloud.
    n = len(points)
    if float(np.prod(dims.astype(np.float64))) * n >= 2.0**62:
        _, first = np.unique(key, return_index=True)
        first.sort()
        return first
    order = np.sort(key * n + np.arange(n))
    sorted_key = order // n
    start = np.empty(n, dtype=bool)
    start[0] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=start[1:])
    keep = np.zeros(n, dtype=bool)
    keep[order[start] - sorted_key[start] * n] = True
    return np.flatnonzero(keep)  # sorted, without a second sort


def farthest_point_sample(
    points: np.ndarray, n: int, bucket_height: int = 7, start_idx: int = 0
) -> np.ndarray:
    """Indices (n,) of a farthest-point sample of ``points`` (N, 3) with fpsample (CPU).

    Deterministic (starts at ``start_idx``). With fewer than ``n`` points every point is
    kept and the rest repeat earlier picks.
    """
    N = len(points)
    if N == 0:
        raise ValueError("farthest_point_sample: no points to sample from")
    if N <= n:
        return np.resize(np.arange(N), n)
    # the kd-line buckets need 2**h <= N: small clouds get a shallower tree.
    h = max(1, min(bucket_height, int(np.log2(N))))
    idx = fpsample.bucket_fps_kdline_sampling(
        np.ascontiguousarray(points, dtype=np.float32), n, h=h, start_idx=start_idx
    )
    return np.asarray(idx, dtype=np.int64)


def farthest_point_sample_torch(points: torch.Tensor, counts: torch.Tensor, n: int) -> torch.Tensor:
    """Batched exact FPS in torch (the CUDA path).

    points: (B, N, 3) padded; counts: (B,) number of real points per row (>= 1).
    Returns (B, n) int64 indices, starting at index 0; rows with fewer than ``n`` real
    points repeat earlier picks.
    """
    B, N, _ = points.shape
    device = points.device
    real = torch.arange(N, device=device)[None, :] < counts[:, None]
    dist = torch.where(real, torch.full((B, N), float("inf"), device=device), -1.0)
    out = torch.zeros(B, n, dtype=torch.long, device=device)
    last = torch.zeros(B, dtype=torch.long, device=device)
    rows = torch.arange(B, device=device)
    for i in range(1, n):
        p = points[rows, last]  # (B, 3)
        d = ((points - p[:, None, :]) ** 2).sum(-1)
        dist = torch.where(real, torch.minimum(dist, d), dist)
        last = dist.argmax(dim=1)
        out[:, i] = last
    # rows that ran out of points: the argmax hits 0-distance points again; replace with cycling
    few = counts < n
    if bool(few.any()):
        cyc = torch.arange(n, device=device)[None, :] % counts[:, None]
        out = torch.where(few[:, None], cyc, out)
    return out
