"""The per-frame geometry's fast paths against the plain versions they replaced.

Exact: interval back-projection + crop, sort-based voxel downsample, lean surface
distance. Equivalent within a stated tolerance: the surface filter over strided subsets
and the coarse pixel grid (``surface_filter_oversample``) - every point it keeps is one
the exact filter keeps, and FPS over them covers the exact filter's surface points about
as well as FPS over all.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gendp_server.fields import FieldsConfig, FieldsPipeline, geometry
from gendp_server.fields.fusion import fused_depth_difference, project_and_weigh, surface_distance

from tests.fields.test_fusion_gather import random_views


def voxel_downsample_unique(points: np.ndarray, voxel_size: float, origin: np.ndarray):
    """The previous implementation (np.unique with return_index), the oracle."""
    q = np.floor((points - origin) / np.float32(voxel_size)).astype(np.int64)
    q -= q.min(axis=0)
    dims = q.max(axis=0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    _, first = np.unique(key, return_index=True)
    first.sort()
    return first


@pytest.mark.parametrize("n", [1, 2, 7, 1000, 60000])
@pytest.mark.parametrize("voxel", [0.0005, 0.002, 0.05])
def test_voxel_downsample_equals_the_unique_version(n: int, voxel: float) -> None:
    rng = np.random.default_rng(n)
    origin = np.array([-0.35, -0.3, 0.01], np.float32)
    pts = rng.uniform(origin, origin + [0.7, 0.8, 0.49], (n, 3)).astype(np.float32)
    pts = np.concatenate([pts, pts[: n // 2] + 1e-5, pts[: n // 3]])  # shared voxels
    got = geometry.voxel_downsample(pts, voxel, origin)
    np.testing.assert_array_equal(got, voxel_downsample_unique(pts, voxel, origin))
    assert got.dtype == np.int64


def test_interval_backprojection_equals_the_plain_crop(scene_obs) -> None:
    lo = np.array([-0.35, -0.3, 0.01], np.float32)
    hi = np.array([0.35, 0.5, 0.5], np.float32)
    cache = geometry.RayCache(torch.device("cpu"))
    boxes = [(lo, hi), (np.array([-5.0, -5, -5], np.float32), np.array([5.0, 5, 5], np.float32))]
    boxes.append((np.array([0.0, 0.0, 0.2], np.float32), np.array([0.05, 0.05, 0.25], np.float32)))
    n_points = 0
    for cam in scene_obs.cameras:
        depth = torch.from_numpy(cam.depth_m())
        depth[::7, ::5] = 0.0  # holes
        for low, high in boxes:  # the second box holds the cameras themselves
            for stride in (1, 3):
                rays, origin, d_min, d_max = cache.box_depths(
                    cam.K, cam.T_world_camera, 480, 640, stride, low, high
                )
                ref = geometry.backproject_and_crop(depth, rays, origin, low, high, stride)
                got = geometry.backproject_and_crop_interval(
                    depth, rays, origin, d_min, d_max, low, high, stride
                )
                torch.testing.assert_close(got, ref, atol=0, rtol=0)
                n_points += len(ref)
    assert n_points > 10000


def test_surface_distance_equals_the_fusion_projection() -> None:
    for seed in range(4):
        pts, intr, T, depth = random_views(seed, B=1)
        proj = project_and_weigh(pts, intr, T, depth, 0.02)
        dist, n_valid = surface_distance(pts[0], intr[0], T[0], depth[0], 0.02)
        assert torch.equal(n_valid, proj.n_valid[0])
        torch.testing.assert_close(dist, fused_depth_difference(proj, 0.02)[0], atol=1e-7, rtol=0)


def old_scene_points(pipe: FieldsPipeline, obs) -> np.ndarray:
    """The previous scene_points: plain crop, unique voxels, surface filter on every point."""
    cfg = pipe.config
    views = pipe._views(obs, np.eye(4))
    clouds = []
    for v, cam in enumerate(obs.cameras):
        rays, origin = pipe._rays.rays(cam.K, cam.T_world_camera, *cam.image_size, 1)
        clouds.append(
            geometry.backproject_and_crop(views.depth[v], rays, origin, pipe._lo, pipe._hi)
        )
    pts = torch.cat(clouds).numpy()
    pts = pts[voxel_downsample_unique(pts, cfg.voxel_size_m, pipe._lo)]
    proj = project_and_weigh(
        torch.from_numpy(pts)[None],
        views.intrinsics[None],
        views.T_camera_frame[None],
        views.depth[None],
        cfg.mu_m,
    )
    dist = fused_depth_difference(proj, cfg.mu_m)[0]
    keep = (dist.abs() <= cfg.surface_threshold_m) & (proj.n_valid[0] > 0)
    return pts[keep.numpy()]


def coverage_radius(cloud: np.ndarray, sample: np.ndarray) -> float:
    """max over the cloud of the distance to the nearest sampled point (k-center cost)."""
    s = torch.from_numpy(sample)
    worst = 0.0
    for c in torch.from_numpy(cloud).split(20000):
        worst = max(worst, float(torch.cdist(c, s).min(dim=1).values.max()))
    return worst


def surface_points_of_every_pixel(k: int, obs) -> np.ndarray:
    """Every cropped pixel's point that the exact surface filter keeps, no voxel step, in
    back-projection order (the set any coarse grid's kept points come from)."""
    pipe = FieldsPipeline(
        FieldsConfig(num_points=k, surface_filter_oversample=None, voxel_size_m=0.0)
    )
    return pipe.scene_points(obs, pipe._views(obs, np.eye(4)), np.eye(4), k)


@pytest.mark.parametrize(("k", "skip"), [(64, 2), (300, 1)])
def test_strided_surface_filter_is_equivalent_to_filtering_every_point(scene_obs, k, skip) -> None:
    exact = FieldsPipeline(FieldsConfig(num_points=k, surface_filter_oversample=None))
    fast = FieldsPipeline(FieldsConfig(num_points=k))  # default oversampling: 16
    assert fast.config.surface_filter_oversample == 16
    views = exact._views(scene_obs, np.eye(4))
    ref_cloud = old_scene_points(exact, scene_obs)
    # no oversampling: the very points (and order) of the previous code
    np.testing.assert_array_equal(exact.scene_points(scene_obs, views, np.eye(4), k), ref_cloud)
    cams = [c.T_world_camera for c in scene_obs.cameras]
    assert fast._pixel_skip(scene_obs, views, cams, 16 * k) == skip, "test setup: the grid"
    sub = fast.scene_points(scene_obs, views, np.eye(4), k)
    assert len(ref_cloud) > 2 * 16 * k, "test setup: the subsets must be used"
    assert 16 * k <= len(sub) < len(ref_cloud)
    # every kept point is a surface point the exact filter keeps, in the same order: one
    # of the voxelized set on the full grid, one of every pixel's points on a coarse grid
    pool = ref_cloud if skip == 1 else surface_points_of_every_pixel(k, scene_obs)
    ref_index = {p.tobytes(): i for i, p in enumerate(pool)}
    order = [ref_index.get(p.tobytes(), -1) for p in sub]
    assert min(order) >= 0 and order == sorted(order)
    # FPS over the subsample covers every exact surface point within 1.5x (+ 1 mm) of
    # what FPS over all of them achieves
    ref_out = exact.compute([scene_obs])[0].points
    out = fast.compute([scene_obs])[0].points
    r_ref, r_new = coverage_radius(ref_cloud, ref_out), coverage_radius(ref_cloud, out)
    assert r_new <= 1.5 * r_ref + 1e-3, (r_new, r_ref)
    # the subsample is spread like the full set (a uniform subsample, not one corner)
    np.testing.assert_allclose(sub.mean(0), ref_cloud.mean(0), atol=5e-3)


def test_coarse_pixel_grid_refines_when_the_filter_keeps_too_few() -> None:
    """The coarse grid holds enough depth in the box but the surface filter keeps too few
    of it (depth maps that disagree): the finer grid its rate calls for is used, and what
    comes back still holds the target, each point an exact surface point of every pixel."""
    from gendp_protocols.synthetic import synthetic_observation

    obs = synthetic_observation(4, 480, 640, seed=3)  # random depth: few surface points
    fast = FieldsPipeline(FieldsConfig(num_points=64))
    views = fast._views(obs, np.eye(4))
    cams = [c.T_world_camera for c in obs.cameras]
    skip = fast._pixel_skip(obs, views, cams, 16 * 64)
    assert skip == 8, "test setup: the coarsest grid is chosen"
    coarse = fast._filtered_points(obs, views, np.eye(4), cams, skip, 16 * 64)
    assert len(coarse) < 16 * 64, "test setup: the coarse grid keeps too few"
    got = fast.scene_points(obs, views, np.eye(4), 64)
    assert len(got) >= 16 * 64
    pool = surface_points_of_every_pixel(64, obs)
    ref_index = {p.tobytes(): i for i, p in enumerate(pool)}
    order = [ref_index.get(p.tobytes(), -1) for p in got]
    assert min(order) >= 0 and order == sorted(order)
    full = fast._filtered_points(obs, views, np.eye(4), cams, 1, 16 * 64)
    assert len(got) < len(full) or not np.array_equal(got, full), "a finer grid, not every pixel"


def test_coarse_pixel_grid_falls_back_to_every_pixel() -> None:
    """The next finer grid is every pixel: the full grid's result comes back."""
    from gendp_protocols.synthetic import synthetic_observation

    obs = synthetic_observation(4, 240, 320, seed=3)
    target = 50 * 64
    fast = FieldsPipeline(FieldsConfig(num_points=64, surface_filter_oversample=50))
    views = fast._views(obs, np.eye(4))
    cams = [c.T_world_camera for c in obs.cameras]
    assert fast._pixel_skip(obs, views, cams, target) == 2, "test setup: a coarse grid"
    half = fast._filtered_points(obs, views, np.eye(4), cams, 2, target)
    assert len(half) < target, "test setup: it keeps too few"
    full = fast._filtered_points(obs, views, np.eye(4), cams, 1, target)
    np.testing.assert_array_equal(fast.scene_points(obs, views, np.eye(4), 64), full)


def test_strided_surface_filter_falls_back_to_every_point() -> None:
    """Fewer surface points than the target: all subsets run, the exact set comes back."""
    from gendp_protocols.synthetic import synthetic_observation

    obs = synthetic_observation(4, 240, 320, seed=3)  # random depth: few surface points
    exact = FieldsPipeline(FieldsConfig(num_points=64, surface_filter_oversample=None))
    fast = FieldsPipeline(FieldsConfig(num_points=64, surface_filter_oversample=200))
    views = exact._views(obs, np.eye(4))
    ref_cloud = old_scene_points(exact, obs)
    n_voxels = len(
        FieldsPipeline(FieldsConfig(surface_threshold_m=None)).scene_points(obs, views, np.eye(4))
    )
    assert len(ref_cloud) < 200 * 64 < n_voxels // 2, "test setup: subsets, then fallback"
    np.testing.assert_array_equal(fast.scene_points(obs, views, np.eye(4), 64), ref_cloud)
