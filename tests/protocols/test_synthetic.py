"""The synthetic scenes: cameras look where they are told, the table is where it is said."""

from __future__ import annotations

import numpy as np
import pytest
from gendp_protocols.synthetic import look_at, table_observation


def test_look_at_points_the_optical_axis_at_the_target() -> None:
    eye, target = np.array([0.6, -0.2, 0.5]), np.array([0.05, 0.1, 0.0])
    T = look_at(eye, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    axis = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(R[:, 2], axis, atol=1e-12)
    assert R[2, 1] < 0  # image y (down) points down in the world
    np.testing.assert_allclose(look_at(np.array([0, 0, 1.0]), np.zeros(3))[:3, 2], [0, 0, -1])


@pytest.mark.parametrize("table_z", [0.0, 0.05])
def test_table_observation_depth_back_projects_onto_the_table(table_z: float) -> None:
    obs = table_observation(["a", "b", "c"], 48, 64, seq=3, table_z=table_z)
    assert [c.name for c in obs.cameras] == ["a", "b", "c"]
    assert obs.proprio.joint_pos.shape == (14,) and obs.proprio.T_world_base.shape == (2, 4, 4)
    for cam in obs.cameras:
        d = cam.depth.astype(np.float64) / 1000
        valid = d > 0
        assert valid.mean() > 0.5, "the table fills most of the view"
        v, u = np.nonzero(valid)
        K, T = cam.K, cam.T_world_camera
        pts_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        pts_world = (pts_cam * d[valid][:, None]) @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(pts_world[:, 2], table_z, atol=3e-3)  # 1 mm steps
