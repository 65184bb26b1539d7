"""End-effector trajectories of action chunks, in the world frame."""

from __future__ import annotations

import numpy as np
from gendp_protocols.messages import ACTION_SPACES, ActionChunk


def arm_names(n_arms: int) -> list[str]:
    """ALOHA order (left arm first); ``arm0..`` for other robots."""
    if n_arms == 2:
        return ["left", "right"]
    if n_arms == 1:
        return ["arm"]
    return [f"arm{i}" for i in range(n_arms)]


def n_arms_of(action_space: str, action_dim: int) -> int:
    per_arm = ACTION_SPACES[action_space]
    if action_dim % per_arm:
        raise ValueError(
            f"action dimension {action_dim} is not a multiple of {per_arm} ({action_space})"
        )
    return action_dim // per_arm


def ee_positions(
    actions: np.ndarray, action_space: str, T_world_base: np.ndarray | None = None
) -> np.ndarray:
    """End-effector positions of an action sequence, per arm.

    actions: (H, D) in ``action_space``. ``ee_pose``: xyz is read directly (world frame).
    ``joint_pos``: each arm's 6 joints go through ``vx300s.forward_kinematics`` and then
    the arm's base pose ``T_world_base`` (A, 4, 4) (identity for every arm when None).
    Returns (A, H, 3) float32.
    """
    actions = np.asarray(actions)
    if actions.ndim != 2:
        raise ValueError(f"actions: expected (H, D), got shape {actions.shape}")
    n_arms = n_arms_of(action_space, actions.shape[1])
    per_arm = ACTION_SPACES[action_space]
    arms = actions.reshape(actions.shape[0], n_arms, per_arm).transpose(1, 0, 2)  # (A, H, P)
    if action_space == "ee_pose":
        return np.ascontiguousarray(arms[..., :3], dtype=np.float32)
    if action_space == "joint_pos":
        from gendp_protocols.robot import vx300s

        if T_world_base is None:
            T_world_base = np.broadcast_to(np.eye(4), (n_arms, 4, 4))
        elif T_world_base.shape != (n_arms, 4, 4):
            raise ValueError(
                f"proprio.T_world_base: shape {T_world_base.shape} does not match "
                f"{n_arms} arms of the chunk"
            )
        T_base_ee = vx300s.forward_kinematics(arms[..., :6].astype(np.float64))  # (A, H, 4, 4)
        T_world_ee = np.einsum("aij,ahjk->ahik", T_world_base, T_base_ee)
        return np.ascontiguousarray(T_world_ee[..., :3, 3], dtype=np.float32)
    raise ValueError(f"action space {action_space!r} has no end-effector trajectory")


def chunk_ee_positions(chunk: ActionChunk, T_world_base: np.ndarray | None = None) -> np.ndarray:
    """(A, H, 3) end-effector positions of every action in ``chunk``."""
    return ee_positions(chunk.actions, chunk.action_space, T_world_base)
