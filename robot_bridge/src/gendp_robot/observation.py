"""Assemble protocol Observations from the newest camera frames and arm state."""

from __future__ import annotations

import numpy as np
from gendp_protocols.messages import ACTION_SPACES, CameraFrame, Observation, Proprio
from gendp_protocols.robot import vx300s

ARM_DIM = ACTION_SPACES["joint_pos"]


def proprio_from_joints(q: np.ndarray, T_world_base: np.ndarray) -> Proprio:
    """Joints (7A,) and bases (A, 4, 4) -> Proprio with ee poses (world) and grippers."""
    q = np.asarray(q, dtype=np.float64)
    per_arm = q.reshape(-1, ARM_DIM)
    T_base_ee = vx300s.forward_kinematics(per_arm[:, :6])
    return Proprio(
        joint_pos=q,
        ee_pose=np.einsum("aij,ajk->aik", T_world_base, T_base_ee),
        gripper=per_arm[:, 6].copy(),
        T_world_base=np.asarray(T_world_base, dtype=np.float64),
    )


def make_observation(
    robot_id: str,
    episode_id: str,
    seq: int,
    frames: list[CameraFrame],
    q: np.ndarray,
    T_world_base: np.ndarray,
    demo_action: np.ndarray | None = None,
) -> Observation:
    """The observation stands for the newest camera frame's capture time."""
    return Observation(
        robot_id=robot_id,
        episode_id=episode_id,
        seq=seq,
        capture_time_ns=max(f.capture_time_ns for f in frames),
        cameras=frames,
        proprio=proprio_from_joints(q, T_world_base),
        demo_action=None if demo_action is None else np.asarray(demo_action, dtype=np.float64),
        demo_action_space=None if demo_action is None else "joint_pos",
    )
