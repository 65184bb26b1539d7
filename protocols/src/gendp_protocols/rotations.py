"""Rotation and action-vector conversions shared by the server and both bridges.

The "ee_pose" action of one arm is 10-D: xyz (m, world frame), the 6D rotation
representation (the first two columns of R, column-major: r11 r21 r31 r12 r22 r32),
and the normalized gripper opening (0 closed, 1 open).
"""

from __future__ import annotations

import numpy as np

EE_DIM = 10


def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 6)."""
    R = np.asarray(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (Zhou et al. 2019); tolerant of noise."""
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., 0:3], r6[..., 3:6]
    x = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-9)
    b = b - (x * b).sum(-1, keepdims=True) * x
    y = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-9)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def ee_action_from_pose(T: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """Poses (A, 4, 4) and gripper openings (A,) -> flat action (A * 10,) float32."""
    T = np.asarray(T).reshape(-1, 4, 4)
    g = np.asarray(gripper, dtype=np.float64).reshape(-1, 1)
    per_arm = np.concatenate([T[:, :3, 3], rot6d_from_matrix(T[:, :3, :3]), g], axis=-1)
    return per_arm.reshape(-1).astype(np.float32)


def pose_from_ee_action(action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat action (A * 10,) -> poses (A, 4, 4) float64 and gripper openings (A,)."""
    a = np.asarray(action, dtype=np.float64).reshape(-1, EE_DIM)
    T = np.tile(np.eye(4), (a.shape[0], 1, 1))
    T[:, :3, 3] = a[:, 0:3]
    T[:, :3, :3] = matrix_from_rot6d(a[:, 3:9])
    return T, a[:, 9].copy()
