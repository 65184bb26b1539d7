"""The robot in the cloud: removing arm points, appending gripper points.

Uses the shared robot description :mod:`gendp_protocols.robot.vx300s` and the ALOHA
14-D joint layout (per arm 6 joints then the normalized gripper; left arm first).
"""

from __future__ import annotations

import numpy as np
from gendp_protocols.messages import ACTION_SPACES, ARM_JOINTS, Proprio
from gendp_protocols.robot import vx300s
from scipy.spatial import cKDTree

_JOINTS_PER_ARM = ACTION_SPACES["joint_pos"]


def arm_states(proprio: Proprio) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Per arm (q (6,), gripper opening 0..1, T_world_base (4, 4)) from the proprio."""
    if proprio.T_world_base is None:
        raise ValueError(
            "proprio.T_world_base: needed for robot-point removal, gripper points or the base "
            "frame (FieldsConfig.remove_robot_radius_m / gripper_points_per_arm / frame)"
        )
    n_arms = proprio.T_world_base.shape[0]
    q = proprio.joint_pos
    if q.shape[0] != _JOINTS_PER_ARM * n_arms:
        raise ValueError(
            f"proprio.joint_pos: {q.shape[0]} values for {n_arms} arms; expected "
            f"{_JOINTS_PER_ARM * n_arms} (per arm 6 joints + normalized gripper)"
        )
    out = []
    for a in range(n_arms):
        qa = q[_JOINTS_PER_ARM * a : _JOINTS_PER_ARM * a + ARM_JOINTS].astype(np.float64)
        g = float(np.clip(q[_JOINTS_PER_ARM * a + ARM_JOINTS], 0.0, 1.0))
        out.append((qa, g, proprio.T_world_base[a].astype(np.float64)))
    return out


def robot_points_mask(points: np.ndarray, robot_points: np.ndarray, radius: float) -> np.ndarray:
    """Boolean mask (N,) of cloud points within ``radius`` of any robot point.

    points: (N, 3); robot_points: (P, 3), same frame. Exact (float64 distances): the cloud
    points inside the robot's bounding box grown by ``radius`` ask a k-d tree of the robot
    points for their nearest one, pruned at ``radius``. At the demo's scale (3-4 k cloud
    points, 3.6 k robot points) that is ~2.5 ms, against ~12 ms for cdist per 12 cm cell
    of robot points, the previous way.
    """
    mask = np.zeros(len(points), dtype=bool)
    if len(points) == 0 or len(robot_points) == 0:
        return mask
    robot_points = np.asarray(robot_points, dtype=np.float64)
    lo = robot_points.min(axis=0) - radius
    hi = robot_points.max(axis=0) + radius
    near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    if len(near) == 0:
        return mask
    dist, _ = cKDTree(robot_points).query(
        np.asarray(points[near], dtype=np.float64),
        k=1,
        distance_upper_bound=float(np.nextafter(radius, np.inf)),
    )
    mask[near[dist <= radius]] = True
    return mask


def robot_surface_points_world(proprio: Proprio, points_per_link: int = 400) -> np.ndarray:
    """(P, 3) points on every arm's links and fingers in the world frame."""
    parts = [
        vx300s.robot_surface_points(q, T_wb, gripper=g, points_per_link=points_per_link)
        for q, g, T_wb in arm_states(proprio)
    ]
    return np.concatenate(parts).astype(np.float32)


def gripper_points_world(proprio: Proprio, n_per_arm: int) -> np.ndarray:
    """(A * n_per_arm, 3) points on each gripper model at its current pose, world frame."""
    parts = []
    for q, g, T_wb in arm_states(proprio):
        T_world_ee = T_wb @ vx300s.forward_kinematics(q)
        parts.append(vx300s.gripper_points(T_world_ee, g, n_per_arm))
    return np.concatenate(parts).astype(np.float32)
