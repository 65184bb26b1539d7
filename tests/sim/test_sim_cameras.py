"""Back-projected depth from every camera lands on the known surfaces (within 5 mm)."""

from __future__ import annotations

import numpy as np
import sapien
from gendp_sim.scene import Workcell

BOX_CENTER = np.array([-0.08, 0.02, 0.04])
BOX_HALF = np.array([0.05, 0.04, 0.04])


def back_project(depth_m: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) world points (OpenCV pinhole, camera-to-world pose)."""
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (u - K[0, 2]) / K[0, 0] * depth_m
    y = (v - K[1, 2]) / K[1, 1] * depth_m
    pts = np.stack([x, y, depth_m], axis=-1)
    return pts @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]


def box_distance(p: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) of points (N, 3) to the box surface."""
    d = np.abs(p - BOX_CENTER) - BOX_HALF
    outside = np.linalg.norm(np.maximum(d, 0), axis=1)
    inside = np.minimum(d.max(axis=1), 0)
    return np.abs(outside + inside)


def test_depth_intrinsics_and_extrinsics_agree_with_the_scene() -> None:
    cell = Workcell(n_arms=1, width=160, height=120)
    cell.arms[0].set_state(np.array([0.0, -1.2, 0.6, 0.0, 0.6, 0.0]), 1.0)  # arm out of the way
    b = cell.scene.create_actor_builder()
    b.add_box_visual(half_size=BOX_HALF.tolist())
    b.add_box_collision(half_size=BOX_HALF.tolist())
    box = b.build_static(name="box")
    box.set_pose(sapien.Pose(BOX_CENTER.tolist()))
    frames = cell.rig.capture()
    assert len(frames) == 4
    box_id = box.per_scene_id
    for frame, cam in zip(frames, cell.rig.cameras):
        assert frame.depth.dtype == np.uint16 and frame.color.dtype == np.uint8
        seg = cam.get_picture("Segmentation")[..., 1]
        pts = back_project(frame.depth_m(), frame.K, frame.T_world_camera)
        valid = frame.depth > 0
        on_box = valid & (seg == box_id)
        assert on_box.sum() > 100, f"{frame.name}: box not seen"
        assert np.percentile(box_distance(pts[on_box]), 99) < 0.005, frame.name
        on_table = valid & (seg == cell.ground.per_scene_id)
        assert on_table.sum() > 100, f"{frame.name}: table not seen"
        assert np.abs(pts[on_table][:, 2]).max() < 0.005, frame.name
        # the camera looks at the workspace: optical axis (OpenCV z) points down and inwards
        assert frame.T_world_camera[2, 2] < -0.3


def test_camera_specs_by_count_by_the_servers_names_or_all() -> None:
    import pytest
    from gendp_sim.cameras import camera_specs, default_rig

    rig = default_rig()
    assert camera_specs() == rig
    assert camera_specs(2) == rig[:2]
    assert [c.name for c in camera_specs(None, ["camera_2", "camera_0"])] == [
        "camera_2",
        "camera_0",
    ]
    assert camera_specs(3, ["camera_0"]) == rig[:3]  # an explicit count wins
    with pytest.raises(ValueError, match="cam_high"):
        camera_specs(None, ["camera_0", "cam_high"])
    with pytest.raises(ValueError, match="1..4"):
        camera_specs(5)
