"""Chunk -> end-effector trajectories, and a joint-space chunk through the logger."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gendp_protocols.messages import ActionChunk
from gendp_protocols.robot import vx300s
from gendp_protocols.synthetic import synthetic_observation
from gendp_view.sinks import Sink, open_recording
from gendp_view.trajectory import ee_positions
from gendp_view.view_logger import ViewLogger

from tests.viewer.rrd import read_rrd, times_ns


def _bases() -> np.ndarray:
    bases = np.stack([np.eye(4), np.eye(4)])
    bases[0, :3, 3] = [0.0, 0.45, 0.0]
    c, s = np.cos(np.pi), np.sin(np.pi)  # right arm faces the left one
    bases[1, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    bases[1, :3, 3] = [0.0, -0.45, 0.0]
    return bases


def test_ee_pose_reads_xyz_per_arm() -> None:
    actions = np.arange(3 * 20, dtype=np.float32).reshape(3, 20)
    xyz = ee_positions(actions, "ee_pose")
    assert xyz.shape == (2, 3, 3)
    np.testing.assert_array_equal(xyz[0], actions[:, 0:3])
    np.testing.assert_array_equal(xyz[1], actions[:, 10:13])


def test_joint_pos_goes_through_kinematics_and_base_poses() -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(-0.5, 0.5, size=(16, 14)).astype(np.float32)
    bases = _bases()
    xyz = ee_positions(q, "joint_pos", bases)
    assert xyz.shape == (2, 16, 3)
    for a in range(2):
        for h in (0, 7, 15):
            T = bases[a] @ vx300s.forward_kinematics(q[h, a * 7 : a * 7 + 6].astype(np.float64))
            np.testing.assert_allclose(xyz[a, h], T[:3, 3], atol=1e-5)
    # Same joints on both arms: the right arm's point is the left one's mirrored through z.
    same = np.tile(q[:, :7], (1, 2))
    both = ee_positions(same, "joint_pos", bases)
    reach = both[0] - bases[0, :3, 3]
    np.testing.assert_allclose(both[1] - bases[1, :3, 3], reach * [-1, -1, 1], atol=1e-5)
    # No base poses: both arms at the origin, identical.
    plain = ee_positions(same, "joint_pos")
    np.testing.assert_allclose(plain[0], plain[1])
    assert not np.allclose(plain[0, 0], 0)  # the gripper is away from the base


def test_bad_shapes_name_the_problem() -> None:
    with pytest.raises(ValueError, match="T_world_base"):
        ee_positions(np.zeros((4, 14), np.float32), "joint_pos", np.stack([np.eye(4)] * 3))
    with pytest.raises(ValueError, match="multiple of 10"):
        ee_positions(np.zeros((4, 14), np.float32), "ee_pose")


def test_joint_chunk_is_drawn_in_the_world(tmp_path: Path) -> None:
    rrd = tmp_path / "joint.rrd"
    rec = open_recording(Sink("save", str(rrd)), "joint chunk")
    logger = ViewLogger(rec)
    obs = synthetic_observation(n_cameras=1, height=24, width=32, seq=5, robot_id="r")
    proprio = obs.proprio.model_copy(update={"T_world_base": _bases(), "ee_pose": None})
    obs = obs.model_copy(update={"proprio": proprio})
    logger.log_observation(obs)
    q = np.random.default_rng(2).uniform(-0.4, 0.4, size=(16, 14)).astype(np.float32)
    chunk = ActionChunk(
        robot_id="r",
        obs_seq=5,
        obs_capture_time_ns=obs.capture_time_ns,
        start_time_ns=obs.capture_time_ns,
        dt=0.1,
        actions=q,
        action_space="joint_pos",
    )
    logger.log_chunk(chunk)
    rec.flush()
    rec.disconnect()
    e = read_rrd(rrd)
    want = ee_positions(q, "joint_pos", _bases())
    for a, arm in enumerate(["left", "right"]):
        strip = e[f"world/chunk/{arm}/trajectory"].column("LineStrips3D:strips").to_pylist()[0][0]
        np.testing.assert_allclose(np.array(strip), want[a], atol=1e-5)
        assert times_ns(e[f"world/chunk/{arm}/trajectory"]) == [obs.capture_time_ns]
        # proprio without ee_pose: the end effector comes from FK of the 14 joints
        ee = np.array(e[f"world/robot/{arm}/ee"].column("Points3D:positions").to_pylist()[0])
        fk = ee_positions(obs.proprio.joint_pos[None, :], "joint_pos", _bases())[a, 0]
        np.testing.assert_allclose(ee[0], fk, atol=1e-5)
