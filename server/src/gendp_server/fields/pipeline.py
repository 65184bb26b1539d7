"""FieldsPipeline: observations -> point cloud + semantic fields (the policy's input).

Per batch of observations: geometry per observation on the CPU (back-projection, crop,
voxel, robot removal, surface filter, FPS, gripper points), the observations of a batch
side by side in a thread pool on machines with more than 3 CPUs (torch, numpy's sorts and
fpsample release the GIL, so a batch of several robots can use several cores even with one
torch thread; on 2 cores it runs one observation after the other), then **one** backbone
call over every image of the batch, **one** fusion call and one semantic-field call.
"""

from __future__ import annotations

import os
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal, TypeVar

import numpy as np
import torch
from gendp_protocols.messages import Observation

from gendp_server.fields import geometry, robot_points
from gendp_server.fields.backbones import Backbone, RgbBackbone, load_backbone
from gendp_server.fields.config import FieldsConfig
from gendp_server.fields.fusion import (
    fuse_colors,
    fuse_descriptors,
    fuse_features,
    project_and_weigh,
    sample_features,
    surface_distance,
)
from gendp_server.fields.references import ReferenceDescriptors
from gendp_server.fields.semantic import semantic_fields

GATHER_MIN_CHANNELS = 16
"""``fusion="auto"`` fuses descriptors this wide or wider with the gather-sum
(bench/fields.py on 2 CPU cores: C = 3 at 640x480 is faster with grid_sample, C = 384
is 8x faster with the gather-sum)."""


MAX_PIXEL_SKIP = 8
"""The coarsest extra pixel stride the surface-filter oversampling may back-project at."""
PIXEL_SKIP_MARGIN = 4
"""The coarse grid must hold this many times the surface filter's target in the box (room
for voxel merges, robot points and off-surface points; below it, the next finer grid)."""

_T = TypeVar("_T")


def default_geometry_threads() -> int:
    """Threads for the per-observation geometry of a batch: half the CPUs this process may
    use, at most 8 (on 2 cores: 1, one observation after the other; bench/serve.py there,
    with the second core busy with other work, measured no gain from 2 threads)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(8, n // 2))


class EmptyPointCloud(ValueError):
    """No depth point of an observation survived the workspace crop and filters."""


@dataclass
class FieldsOutput:
    """Fields of one observation.

    points: (K, 3) float32 in the configured frame; semantic: (K, M) float32 in [0, 1];
    channels: the M reference names; n_scene_points: how many of the K points are scene
    points (the rest, at the end, are gripper points); timings: milliseconds per stage
    (batched stages report the time of the whole batch); colors: (K, 3) uint8 fused pixel
    colour, when asked for; descriptors: (K, C) fused descriptors, when asked for.
    """

    points: np.ndarray
    semantic: np.ndarray
    channels: list[str]
    n_scene_points: int
    timings: dict[str, float] = field(default_factory=dict)
    colors: np.ndarray | None = None
    descriptors: np.ndarray | None = None


@dataclass
class _Views:
    """Camera data of one observation in the output frame, as tensors on the device.

    depth: (V, H, W) metres; intrinsics: (V, 3, 3); T_camera_frame: (V, 4, 4).
    """

    depth: torch.Tensor
    intrinsics: torch.Tensor
    T_camera_frame: torch.Tensor
    images: np.ndarray  # (V, H, W, 3) uint8


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class FieldsPipeline:
    """Computes semantic fields for batches of observations.

    ``backbone`` lets a caller pass an already built backbone (benchmarks, tests with
    random weights); by default it is loaded from ``config.backbone``. ``self.config`` is
    the resolved config (weights hash filled in): save it, not the one passed in.
    ``fusion``: ``gather`` fuses descriptors and colours in one weighted gather-sum over
    the stacked feature table (:func:`fusion.fuse_features`); ``auto`` (default) does so
    for descriptors of at least ``GATHER_MIN_CHANNELS`` channels (and for colours) and
    uses the reference for narrower maps; with the rgb backbone both ``auto`` and
    ``gather`` gather the colour straight from the uint8 images (no backbone call);
    ``reference`` samples every view then sums (``sample_features`` +
    ``fuse_descriptors``), the oracle it is tested against (equal within 1e-5).
    ``geometry_threads``: observations of one batch whose geometry (and CPU FPS) runs side
    by side (default :func:`default_geometry_threads`; 1 = one after the other); the
    result is the same either way.
    """

    def __init__(
        self,
        config: FieldsConfig,
        references: ReferenceDescriptors | None = None,
        device: str | torch.device = "cpu",
        backbone: Backbone | None = None,
        fusion: Literal["auto", "gather", "reference"] = "auto",
        geometry_threads: int | None = None,
    ) -> None:
        if fusion not in ("auto", "gather", "reference"):
            raise ValueError(f"fusion: unknown {fusion!r} (auto, gather or reference)")
        self.geometry_threads = (
            default_geometry_threads() if geometry_threads is None else geometry_threads
        )
        if self.geometry_threads < 1:
            raise ValueError(f"geometry_threads: {self.geometry_threads} (at least 1)")
        self._pool: ThreadPoolExecutor | None = None
        self.fusion = fusion
        self.device = torch.device(device)
        self.backbone = backbone if backbone is not None else load_backbone(config.backbone, device)
        if backbone is not None and backbone.kind != config.backbone.kind:
            raise ValueError(
                f"backbone.kind: config says {config.backbone.kind!r}, the given backbone is "
                f"{backbone.kind!r}"
            )
        bb_cfg = config.backbone
        if bb_cfg.weights_sha256 and bb_cfg.weights_sha256 != self.backbone.weights_sha256:
            raise ValueError(
                f"backbone.weights_sha256: config expects {bb_cfg.weights_sha256[:16]}..., the "
                f"backbone has {str(self.backbone.weights_sha256)[:16]}..."
            )
        self.config = config.model_copy(
            update={
                "backbone": bb_cfg.model_copy(
                    update={"weights_sha256": self.backbone.weights_sha256}
                )
            }
        )
        if references is not None:
            references.check_compatible(self.backbone.descriptor_space, self.backbone.feature_dim)
        self.references = references
        self._refs = (
            None
            if references is None
            else torch.from_numpy(references.descriptors.copy()).to(self.device)
        )
        rng = None if references is None else references.calibration_range()
        self._calibration = (
            None if rng is None else tuple(torch.from_numpy(a).to(self.device) for a in rng)
        )
        cfg = self.config
        lo, hi = cfg.workspace.bounds()
        self._lo = np.asarray(lo, dtype=np.float32)
        self._hi = np.asarray(hi, dtype=np.float32)
        use_torch_fps = cfg.fps == "torch" or (cfg.fps == "auto" and self.device.type == "cuda")
        self._fps_torch = use_torch_fps
        self._rays = geometry.RayCache(self.device)
        self._rays_lock = threading.Lock()  # the cache is shared by the geometry threads

    @property
    def channels(self) -> list[str]:
        return [] if self.references is None else list(self.references.names)

    def cache_key(self) -> str:
        """sha256 of the resolved config, references and code version."""
        return self.config.cache_key(self.references)

    @staticmethod
    def policy_input(out: FieldsOutput) -> np.ndarray:
        """(K, 3 + M) float32: ``[xyz, sim_1..sim_M]`` (no further normalization)."""
        return np.concatenate([out.points, out.semantic], axis=1).astype(np.float32)

    # ---- geometry -------------------------------------------------------------------
    def frame_from_world(self, obs: Observation) -> np.ndarray:
        """(4, 4) T_frame_world of the configured output frame."""
        if self.config.frame == "world":
            return np.eye(4)
        bases = obs.proprio.T_world_base
        if bases is None or bases.shape[0] <= self.config.base_arm:
            raise ValueError(
                f"proprio.T_world_base: frame='base' needs arm {self.config.base_arm}'s base pose"
            )
        return np.linalg.inv(bases[self.config.base_arm].astype(np.float64))

    def _views(self, obs: Observation, T_frame_world: np.ndarray) -> _Views:
        depth = np.stack([c.depth_m() for c in obs.cameras])
        Ks = np.stack([c.K for c in obs.cameras]).astype(np.float32)
        T_cf = np.stack(
            [
                np.linalg.inv(T_frame_world @ c.T_world_camera.astype(np.float64))
                for c in obs.cameras
            ]
        ).astype(np.float32)
        return _Views(
            depth=torch.from_numpy(depth).to(self.device),
            intrinsics=torch.from_numpy(Ks).to(self.device),
            T_camera_frame=torch.from_numpy(T_cf).to(self.device),
            images=np.stack([c.color for c in obs.cameras]),
        )

    def scene_points(
        self,
        obs: Observation,
        views: _Views,
        T_frame_world: np.ndarray,
        needed: int | None = None,
    ) -> np.ndarray:
        """Back-project, crop, voxel-downsample, drop robot points, keep surface points.

        ``needed``: how many points FPS will pick (the surface filter's oversampling is
        relative to it; None filters every point). With a target (``needed`` x
        ``surface_filter_oversample``) the points come from the coarsest pixel grid that
        still holds enough of them (:meth:`_pixel_skip`); when the filter keeps fewer than
        the target there, a finer grid is used (down to every pixel, the exact path). Returns
        (N, 3) float32 in the output frame (before FPS).
        """
        cfg = self.config
        over = cfg.surface_filter_oversample
        target = (
            None
            if cfg.surface_threshold_m is None or over is None or needed is None
            else over * needed
        )
        cams = [T_frame_world @ cam.T_world_camera.astype(np.float64) for cam in obs.cameras]
        skip = self._pixel_skip(obs, views, cams, target)
        pts = self._filtered_points(obs, views, T_frame_world, cams, skip, target)
        while skip > 1 and len(pts) < (target or 0):
            # the filter kept fewer than planned (views that disagree, robot points): the
            # finer grid that the rate seen here says is enough (2x margin), at last every pixel
            finer = skip // 2
            while finer > 1 and len(pts) * (skip // finer) ** 2 < 2 * (target or 0):
                finer //= 2
            skip = finer
            pts = self._filtered_points(obs, views, T_frame_world, cams, skip, target)
        if len(pts) == 0:
            raise EmptyPointCloud(
                f"workspace: no depth point of observation {obs.robot_id}/{obs.seq} is inside "
                f"the workspace box {cfg.workspace.model_dump()} after the filters; check "
                "the camera poses (T_world_camera), depth units and FieldsConfig.workspace"
            )
        return pts

    def _box_depths(self, cam, T_fc: np.ndarray, stride: int):
        H, W = cam.image_size
        with self._rays_lock:
            return self._rays.box_depths(cam.K, T_fc, H, W, stride, self._lo, self._hi)

    def _pixel_skip(
        self, obs: Observation, views: _Views, cams: list[np.ndarray], target: int | None
    ) -> int:
        """The coarsest pixel grid (every s-th pixel on top of ``pixel_stride``, s in 8, 4,
        2, 1) on which the workspace box still holds :data:`PIXEL_SKIP_MARGIN` x ``target``
        depth points, counted on the 8-times coarser grid (two comparisons per 64 pixels).
        1 without a target (the exact path)."""
        if target is None:
            return 1
        stride = self.config.pixel_stride * MAX_PIXEL_SKIP
        n8 = 0
        for v, (cam, T_fc) in enumerate(zip(obs.cameras, cams)):
            _, _, d_min, d_max = self._box_depths(cam, T_fc, stride)
            d = views.depth[v][::stride, ::stride]
            n8 += int(((d >= d_min) & (d <= d_max)).sum())
        skip = MAX_PIXEL_SKIP
        while skip > 1 and n8 * (MAX_PIXEL_SKIP // skip) ** 2 < PIXEL_SKIP_MARGIN * target:
            skip //= 2
        return skip

    def _filtered_points(
        self,
        obs: Observation,
        views: _Views,
        T_frame_world: np.ndarray,
        cams: list[np.ndarray],
        skip: int,
        target: int | None,
    ) -> np.ndarray:
        """Back-project every ``pixel_stride * skip``-th pixel, crop, voxel-downsample,
        drop robot points, keep surface points (``target``: see :meth:`_surface_points`)."""
        cfg = self.config
        stride = cfg.pixel_stride * skip
        clouds = []
        for v, (cam, T_fc) in enumerate(zip(obs.cameras, cams)):
            rays, origin, d_min, d_max = self._box_depths(cam, T_fc, stride)
            clouds.append(
                geometry.backproject_and_crop_interval(
                    views.depth[v], rays, origin, d_min, d_max, self._lo, self._hi, stride
                )
            )
        pts = torch.cat(clouds).cpu().numpy()
        pts = pts[geometry.voxel_downsample(pts, cfg.voxel_size_m, self._lo)]
        if cfg.remove_robot_radius_m is not None and len(pts):
            rob = robot_points.robot_surface_points_world(obs.proprio)
            rob = rob @ T_frame_world[:3, :3].T.astype(np.float32) + T_frame_world[:3, 3].astype(
                np.float32
            )
            pts = pts[~robot_points.robot_points_mask(pts, rob, cfg.remove_robot_radius_m)]
        if cfg.surface_threshold_m is not None and len(pts):
            pts = pts[self._surface_points(pts, views, target)]
        return pts

    def _surface_points(self, pts: np.ndarray, views: _Views, target: int | None) -> np.ndarray:
        """Sorted indices of the points within ``surface_threshold_m`` of the surface.

        With a ``target``, the filter runs over interleaved strided subsets of ``pts``
        (``pts[j::S]``, each a uniform subsample) until ``target`` points are kept, then
        stops: the result is a uniform subsample of every surface point. It falls back to
        all subsets (the exact set) when the cloud holds fewer surface points than that.
        """
        cfg = self.config
        thr = float(cfg.surface_threshold_m)  # type: ignore[arg-type]
        p_all = torch.from_numpy(pts).to(self.device)

        def kept(idx: np.ndarray | None) -> np.ndarray:
            p = p_all if idx is None else p_all[torch.from_numpy(idx).to(self.device)]
            dist, n_valid = surface_distance(
                p, views.intrinsics, views.T_camera_frame, views.depth, cfg.mu_m
            )
            k = ((dist.abs() <= thr) & (n_valid > 0)).cpu().numpy()
            return np.flatnonzero(k) if idx is None else idx[k]

        n = len(pts)
        if target is None or n <= 2 * target:
            return kept(None)
        n_subsets = n // target
        parts: list[np.ndarray] = []
        n_kept = n_done = done = 0
        take = 1
        while done < n_subsets:
            idx = np.concatenate(
                [np.arange(j, n, n_subsets) for j in range(done, min(done + take, n_subsets))]
            )
            parts.append(kept(idx))
            done += take
            n_kept += len(parts[-1])
            n_done += len(idx)
            if n_kept >= target:
                break
            # enough further subsets for the target at the rate seen so far (+10 %)
            rate = n_kept / n_done
            take = (
                n_subsets
                if rate == 0
                else int(np.ceil(1.1 * (target - n_kept) / (rate * n / n_subsets)))
            )
        return np.sort(np.concatenate(parts))

    def _each(self, fn: Callable[[int], _T], n: int) -> list[_T]:
        """``[fn(0), ..., fn(n - 1)]``, side by side in the geometry pool when n > 1 (in
        inference mode there too: it is per thread); the first exception is raised."""
        if n <= 1 or self.geometry_threads <= 1:
            return [fn(i) for i in range(n)]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(
                self.geometry_threads, thread_name_prefix="gendp-geometry"
            )

        def run(i: int) -> _T:
            with torch.inference_mode():
                return fn(i)

        return list(self._pool.map(run, range(n)))

    # ---- main entry -----------------------------------------------------------------
    @torch.inference_mode()
    def compute(
        self,
        observations: list[Observation],
        with_colors: bool = False,
        with_descriptors: bool = False,
    ) -> list[FieldsOutput]:
        """Fields for every observation (batched over observations with the same cameras)."""
        groups: dict[tuple, list[int]] = defaultdict(list)
        for i, obs in enumerate(observations):
            key = tuple(c.image_size for c in obs.cameras)
            groups[key].append(i)
        results: list[FieldsOutput | None] = [None] * len(observations)
        for idx in groups.values():
            outs = self._compute_batch(
                [observations[i] for i in idx], with_colors, with_descriptors
            )
            for i, o in zip(idx, outs):
                results[i] = o
        return [r for r in results if r is not None]

    def _compute_batch(
        self, observations: list[Observation], with_colors: bool, with_descriptors: bool
    ) -> list[FieldsOutput]:
        cfg = self.config
        t_all = time.perf_counter()
        timings: dict[str, float] = {}

        t0 = time.perf_counter()
        frames = [self.frame_from_world(o) for o in observations]

        def geometry_of(i: int) -> tuple[_Views, np.ndarray]:
            v = self._views(observations[i], frames[i])
            return v, self.scene_points(observations[i], v, frames[i], cfg.num_points)

        per_obs = self._each(geometry_of, len(observations))
        views = [v for v, _ in per_obs]
        clouds = [c for _, c in per_obs]
        timings["geometry"] = _ms(t0)

        t0 = time.perf_counter()
        n_grip = 0
        grips: list[np.ndarray] = []
        if cfg.gripper_points_per_arm > 0:
            for o, T in zip(observations, frames):
                g = robot_points.gripper_points_world(o.proprio, cfg.gripper_points_per_arm)
                g = g @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
                grips.append(g.astype(np.float32))
            n_grip = len(grips[0])
            if n_grip >= cfg.num_points:
                raise ValueError(
                    f"gripper_points_per_arm: {n_grip} gripper points leave no room in "
                    f"num_points={cfg.num_points}"
                )
        n_scene = cfg.num_points - n_grip
        sampled = self._farthest_points(clouds, n_scene)
        points_np = [np.concatenate([s, grips[i]]) if grips else s for i, s in enumerate(sampled)]
        points = torch.from_numpy(np.stack(points_np)).to(self.device)  # (B, K, 3)
        timings["fps"] = _ms(t0)

        t0 = time.perf_counter()
        B, V = len(observations), views[0].depth.shape[0]
        images = torch.from_numpy(np.concatenate([v.images for v in views]))  # (B*V, H, W, 3)
        # the rgb backbone's feature is colour / 255 - centre: the gather reads it straight
        # from the uint8 images, so no float copy of every image is made
        rgb_direct = self.fusion != "reference" and isinstance(self.backbone, RgbBackbone)
        feats = None if rgb_direct else self.backbone.extract(images)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        timings["backbone"] = _ms(t0)

        t0 = time.perf_counter()
        depth = torch.stack([v.depth for v in views])
        intr = torch.stack([v.intrinsics for v in views])
        T_cf = torch.stack([v.T_camera_frame for v in views])
        proj = project_and_weigh(points, intr, T_cf, depth, cfg.mu_m)
        image_hw = tuple(depth.shape[-2:])
        prescale = self.backbone.sampling_prescale
        if feats is None:
            rgb_u8 = images.to(self.device).reshape(B, V, *images.shape[1:])
            descriptors = fuse_colors(
                proj, rgb_u8, cfg.normalization, cfg.feature_sampling, self.backbone.centre
            )
        elif self.fusion == "gather" or (
            self.fusion == "auto" and feats.shape[1] >= GATHER_MIN_CHANNELS
        ):
            feats = feats.reshape(B, V, *feats.shape[1:])
            descriptors = fuse_features(
                proj, feats, image_hw, prescale, cfg.feature_sampling, cfg.normalization
            )
        else:
            feats = feats.reshape(B, V, *feats.shape[1:])
            per_view = sample_features(feats, proj.uv, image_hw, prescale, cfg.feature_sampling)
            descriptors = fuse_descriptors(proj, per_view, cfg.normalization)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        timings["fusion"] = _ms(t0)

        t0 = time.perf_counter()
        if self._refs is not None:
            sem = semantic_fields(descriptors, self._refs, self._calibration).cpu().numpy()
        else:
            sem = np.zeros((B, cfg.num_points, 0), dtype=np.float32)
        timings["semantic"] = _ms(t0)

        colors = None
        if with_colors:
            rgb = torch.from_numpy(np.stack([v.images for v in views])).to(self.device)
            if self.fusion != "reference":
                c = fuse_colors(proj, rgb, cfg.normalization)
            else:
                rgb = rgb.permute(0, 1, 4, 2, 3).float() / 255.0  # (B, V, 3, H, W)
                c = fuse_descriptors(
                    proj, sample_features(rgb, proj.uv, image_hw, 1.0, "gendp"), cfg.normalization
                )
            colors = (c.clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
        timings["total"] = _ms(t_all)
        timings["batch_size"] = float(B)
        desc_np = descriptors.cpu().numpy() if with_descriptors else None
        return [
            FieldsOutput(
                points=points_np[i].astype(np.float32),
                semantic=np.ascontiguousarray(sem[i], dtype=np.float32),
                channels=self.channels,
                n_scene_points=n_scene,
                timings=dict(timings),
                colors=None if colors is None else colors[i],
                descriptors=None if desc_np is None else desc_np[i],
            )
            for i in range(B)
        ]

    def _farthest_points(self, clouds: list[np.ndarray], n: int) -> list[np.ndarray]:
        """FPS of every cloud to n points: fpsample per cloud, or one batched torch call."""
        if not self._fps_torch:
            h = self.config.fps_bucket_height
            return self._each(
                lambda i: clouds[i][geometry.farthest_point_sample(clouds[i], n, h)], len(clouds)
            )
        size = max(len(c) for c in clouds)
        padded = torch.zeros(len(clouds), size, 3, device=self.device)
        for i, c in enumerate(clouds):
            padded[i, : len(c)] = torch.from_numpy(c).to(self.device)
        counts = torch.tensor([len(c) for c in clouds], device=self.device)
        idx = geometry.farthest_point_sample_torch(padded, counts, n)
        rows = torch.arange(len(clouds), device=self.device)[:, None]
        return list(padded[rows, idx].cpu().numpy())
