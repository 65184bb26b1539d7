"""The SAPIEN arm matches the shared vx300s model; drives track; gripper maps right."""

from __future__ import annotations

import numpy as np
import sapien
from gendp_protocols.robot import vx300s
from gendp_sim.scene import Workcell


def test_link_poses_match_forward_kinematics() -> None:
    cell = Workcell(n_arms=2, render=False)
    rng = np.random.default_rng(0)
    for arm in cell.arms:
        q = rng.uniform(vx300s.JOINT_LIMITS[:, 0] * 0.8, vx300s.JOINT_LIMITS[:, 1] * 0.8)
        arm.set_state(q, 0.5)
        links = {link.name.split("/", 1)[1]: link for link in arm.articulation.get_links()}
        frames = vx300s.link_frames(q)
        for name, T in zip(vx300s.LINK_NAMES[:-1], frames[:-1]):
            P = links[name].entity_pose.to_transformation_matrix()
            np.testing.assert_allclose(P, arm.T_world_base @ T, atol=1e-5, err_msg=name)
        left, right = vx300s.finger_link_frames(frames[6], 0.5)
        for name, T in (("left_finger_link", left), ("right_finger_link", right)):
            P = links[name].entity_pose.to_transformation_matrix()
            np.testing.assert_allclose(P, arm.T_world_base @ T, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(arm.ee_pose(), arm.T_world_base @ frames[-1], atol=1e-5)


def test_drives_reach_ee_pose_target_with_gravity_compensation() -> None:
    cell = Workcell(n_arms=1, render=False)
    arm = cell.arms[0]
    arm.set_state(np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0]), 1.0)
    target = np.eye(4)
    target[:3, :3] = [[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]]  # pointing down
    target[:3, 3] = [-0.1, 0.05, 0.12]
    from gendp_protocols.rotations import ee_action_from_pose

    action = ee_action_from_pose(target[None], np.array([0.0]))
    for _ in range(40):
        cell.step(action, "ee_pose")
    assert arm.last_ik_converged
    np.testing.assert_allclose(arm.ee_pose()[:3, 3], target[:3, 3], atol=3e-3)
    np.testing.assert_allclose(arm.ee_pose()[:3, :3], target[:3, :3], atol=2e-2)
    assert arm.gripper_opening() < 0.1


def test_joint_target_steps_are_rate_limited() -> None:
    cell = Workcell(n_arms=1, render=False)
    arm = cell.arms[0]
    arm.set_state(np.zeros(6), 1.0)
    cell.step(np.array([2.0, 0, 0, 0, 0, 0, 1.0]), "joint_pos")
    assert abs(arm.target[0]) <= 0.25 + 1e-9


def test_wrong_action_dimension_names_the_action() -> None:
    cell = Workcell(n_arms=1, render=False)
    try:
        cell.step(np.zeros(14), "joint_pos")
    except ValueError as e:
        assert "action" in str(e) and "7" in str(e)
    else:
        raise AssertionError("expected a ValueError")


def test_gripper_holds_finger_positions_of_the_model() -> None:
    cell = Workcell(n_arms=1, render=False)
    arm = cell.arms[0]
    arm.set_state(np.array([0.0, -0.5, 0.5, 0.0, 0.5, 0.0]), 0.6)
    cell.settle(100)
    q = arm.articulation.get_qpos()
    assert abs(q[6] - vx300s.finger_position(0.6)) < 1e-3
    assert abs(q[7] + vx300s.finger_position(0.6)) < 1e-3
    assert abs(arm.gripper_opening() - 0.6) < 0.03
    assert isinstance(arm.articulation, sapien.physx.PhysxArticulation)
