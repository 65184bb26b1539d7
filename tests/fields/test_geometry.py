"""Geometry pieces: back-projection, voxels, FPS (fpsample and the batched torch path), robot points."""

from __future__ import annotations

import fpsample
import numpy as np
import pytest
import torch
from gendp_protocols.messages import Proprio
from gendp_protocols.robot import vx300s
from gendp_server.fields import FieldsConfig, FieldsPipeline, geometry, robot_points


def _backproject_and_crop_per_pixel(depth_m, K, T, stride, lo, hi) -> np.ndarray:
    """The oracle: every stride-th pixel with a positive depth, one at a time, in the box."""
    out = []
    for v in range(0, depth_m.shape[0], stride):
        for u in range(0, depth_m.shape[1], stride):
            d = float(depth_m[v, u])
            if not (np.isfinite(d) and d > 0):
                continue
            cam = np.array([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d])
            p = T[:3, :3] @ cam + T[:3, 3]
            if np.all(p >= lo) and np.all(p <= hi):
                out.append(p)
    return np.array(out, dtype=np.float32).reshape(-1, 3)


def test_fast_backprojection_matches_the_reference(scene_obs) -> None:
    cam = scene_obs.cameras[1]
    lo, hi = np.array([-0.35, -0.3, 0.01], np.float32), np.array([0.35, 0.5, 0.5], np.float32)
    for stride in (3, 5):
        ref = _backproject_and_crop_per_pixel(
            cam.depth_m(), cam.K, cam.T_world_camera, stride, lo, hi
        )
        rays, origin = geometry.RayCache(torch.device("cpu")).rays(
            cam.K, cam.T_world_camera, 480, 640, stride
        )
        got = geometry.backproject_and_crop(
            torch.from_numpy(cam.depth_m()), rays, origin, lo, hi, stride
        )
        np.testing.assert_allclose(got.numpy(), ref, atol=1e-5)


def test_voxel_downsample_keeps_one_point_per_voxel() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 0.02, (5000, 3)).astype(np.float32)
    idx = geometry.voxel_downsample(pts, 0.005, np.zeros(3, np.float32))
    cells = np.floor(pts[idx] / 0.005).astype(int)
    assert (
        len(idx) == len(np.unique(cells, axis=0)) == len(np.unique(np.floor(pts / 0.005), axis=0))
    )


def test_torch_fps_is_exact_and_batched() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 3)).astype(np.float32)
    b = rng.normal(size=(300, 3)).astype(np.float32)
    padded = torch.zeros(2, 500, 3)
    padded[0] = torch.from_numpy(a)
    padded[1, :300] = torch.from_numpy(b)
    idx = geometry.farthest_point_sample_torch(padded, torch.tensor([500, 300]), 64)
    assert idx.shape == (2, 64)
    np.testing.assert_array_equal(idx[0].numpy(), fpsample.fps_sampling(a, 64, start_idx=0))
    np.testing.assert_array_equal(idx[1].numpy(), fpsample.fps_sampling(b, 64, start_idx=0))
    few = geometry.farthest_point_sample_torch(padded[1:], torch.tensor([10]), 25)
    assert set(few[0].tolist()) == set(range(10))
    assert len(geometry.farthest_point_sample(a[:10], 25)) == 25


def test_torch_fps_path_in_the_pipeline(small_obs, scene) -> None:
    out = FieldsPipeline(FieldsConfig(num_points=300, fps="torch")).compute([small_obs])[0]
    d, _ = scene.surface_distance(out.points.astype(np.float64))
    assert out.points.shape == (300, 3) and d.max() < 0.003
    assert len(np.unique(out.points, axis=0)) == 300


def _arm_proprio(q: np.ndarray, gripper: float = 1.0) -> Proprio:
    T_wb = np.eye(4)
    T_wb[:3, 3] = [-0.35, 0.0, 0.0]  # the left arm stands at the table's edge, reaching in
    T_wb2 = np.eye(4)
    T_wb2[:3, 3] = [5.0, 5.0, 0.0]  # the right arm far away
    joint = np.concatenate([q, [gripper], np.zeros(6), [gripper]])
    return Proprio(joint_pos=joint, T_world_base=np.stack([T_wb, T_wb2]))


def test_robot_points_removed_and_gripper_points_appended(scene) -> None:
    q = np.array([0.0, 0.3, 0.2, 0.0, 0.4, 0.0])
    proprio = _arm_proprio(q)
    obs = scene.observation(height=240, width=320, proprio=proprio)
    robot = robot_points.robot_surface_points_world(proprio)
    plain = FieldsPipeline(FieldsConfig(num_points=800, surface_threshold_m=None)).compute([obs])[0]
    # the scene has no robot in it, so put the arm where the objects are: all points near it go
    near_plain = robot_points.robot_points_mask(plain.points, robot, 0.02)
    assert near_plain.any(), "test setup: the arm must pass near some scene points"
    cfg = FieldsConfig(
        num_points=800,
        surface_threshold_m=None,
        remove_robot_radius_m=0.02,
        gripper_points_per_arm=50,
    )
    out = FieldsPipeline(cfg).compute([obs])[0]
    assert out.points.shape == (800, 3) and out.n_scene_points == 700
    scene_pts = out.points[: out.n_scene_points]
    assert not robot_points.robot_points_mask(scene_pts, robot, 0.02).any()
    grip = robot_points.gripper_points_world(proprio, 50)
    np.testing.assert_allclose(out.points[out.n_scene_points :], grip, atol=1e-6)
    # gripper points sit at the FK end-effector pose
    T_ee = proprio.T_world_base[0] @ vx300s.forward_kinematics(q)
    assert np.linalg.norm(grip[:50].mean(0) - T_ee[:3, 3]) < 0.12


def test_robot_options_need_the_base_pose(scene_obs) -> None:
    cfg = FieldsConfig(num_points=100, gripper_points_per_arm=10)
    with pytest.raises(ValueError, match="T_world_base"):
        FieldsPipeline(cfg).compute([scene_obs])
    bad = Proprio(joint_pos=np.zeros(5), T_world_base=np.stack([np.eye(4)]))
    with pytest.raises(ValueError, match="joint_pos"):
        robot_points.arm_states(bad)


def test_fpsample_path_on_clouds_smaller_than_its_buckets() -> None:
    # fpsample's kd-line buckets assert 2**h <= N; 60 points with the default h = 7 used to crash.
    pts = np.random.default_rng(1).normal(size=(60, 3)).astype(np.float32)
    idx = geometry.farthest_point_sample(pts, 20)
    assert idx.shape == (20,) and len(set(idx.tolist())) == 20
    assert idx.max() < 60


@pytest.mark.parametrize("seed", range(4))
def test_robot_mask_equals_brute_force(seed: int) -> None:
    """The k-d tree query is exact: same mask as comparing every pair of points (float64)."""
    rng = np.random.default_rng(seed)
    q = np.concatenate([rng.uniform(-0.8, 0.8, 6), [rng.uniform(0, 1)]])
    proprio = Proprio(joint_pos=q, T_world_base=np.eye(4)[None])
    robot = robot_points.robot_surface_points_world(proprio)
    cloud = np.concatenate(
        [
            rng.uniform(-0.6, 0.6, (20000, 3)),
            robot + rng.normal(0, 0.015, robot.shape),  # many points right at the threshold
        ]
    ).astype(np.float32)
    c64, r64 = cloud.astype(np.float64), robot.astype(np.float64)
    d2 = (c64**2).sum(1)[:, None] - 2 * c64 @ r64.T + (r64**2).sum(1)[None]
    brute = np.sqrt(np.maximum(d2, 0)).min(1) <= 0.02
    # the exact nearest distance where the expansion above is too close to call
    close = np.flatnonzero(np.abs(np.sqrt(np.maximum(d2, 0)).min(1) - 0.02) < 1e-6)
    for i in close:
        brute[i] = np.linalg.norm(r64 - c64[i], axis=1).min() <= 0.02
    got = robot_points.robot_points_mask(cloud, robot, 0.02)
    assert np.array_equal(got, brute)
