"""The robot in the cloud: removing arm points, appending gripper points.

Uses the shared robot description :mod:`gendp_protocols.robot.vx300s` and the ALOHA
14-D joint layout (per arm 6 joints then the normalized gripper; left arm first).
"""

from __future__ import annotations

import numpy as np
import torch
from gendp_protocols.messages import ACTION_SPACES, ARM_JOINTS, Proprio
from gendp_protocols.robot import vx300s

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


def robot_points_mask(
    points: np.ndarray,
    robot_points: np.ndarray,
    radius: float,
    chunk: int = 8192,
    cell_m: float = 0.12,
) -> np.ndarray:
    """Boolean mask (N,) of cloud points within ``radius`` of any robot point.

    points: (N, 3); robot_points: (P, 3), same frame. Exact: the robot points are grouped
    into ``cell_m`` cubes and each group is compared only with the cloud points inside
    its own bounding box grown by ``radius`` (an arm is long and thin, so one box around
    all of it would hold most of the workspace).
    """
    mask = np.zeros(len(points), dtype=bool)
    if len(points) == 0 or len(robot_points) == 0:
        return mask
    robot_points = np.asarray(robot_points, dtype=np.float32)
    lo = robot_points.min(axis=0) - radius
    hi = robot_points.max(axis=0) + radius
    near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    if len(near) == 0:
        return mask
    cand_np = np.ascontiguousarray(points[near], dtype=np.float32)
    cand = torch.from_numpy(cand_np)
    hit = np.zeros(len(near), dtype=bool)
    cells = np.floor((robot_points - lo) / cell_m).astype(np.int64)
    _, group = np.unique(cells, axis=0, return_inverse=True)
    order = np.argsort(group.reshape(-1), kind="stable")
    bounds = np.flatnonzero(np.diff(group.reshape(-1)[order])) + 1
    for members in np.split(order, bounds):
        rob_np = robot_points[members]
        g_lo, g_hi = rob_np.min(axis=0) - radius, rob_np.max(axis=0) + radius
        inside = np.flatnonzero(np.all((cand_np >= g_lo) & (cand_np <= g_hi), axis=1))
        inside = inside[~hit[inside]]
        if len(inside) == 0:
            continue
        rob = torch.from_numpy(rob_np)
        sub = cand[torch.from_numpy(inside)]
        for s in range(0, len(inside), chunk):
            d = torch.cdist(sub[s : s + chunk], rob)
            hit[inside[s : s + chunk]] |= (d.min(dim=1).values <= radius).numpy()
    mask[near[hit]] = True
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
