"""Small SE(3) helpers: building poses, rotation log/exp and pose interpolation."""

from __future__ import annotations

import numpy as np


def pose(R: np.ndarray | None = None, p: np.ndarray | tuple | None = None) -> np.ndarray:
    """(4, 4) from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def log_rot(R: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) -> axis-angle vector (3,)."""
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-7:
        return 0.5 * v
    if np.pi - angle < 1e-5:
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0))
        i = int(np.argmax(axis))
        axis = R[:, i] + np.eye(3)[i]
        return angle * axis / np.linalg.norm(axis)
    return angle * v / (2 * np.sin(angle))


def exp_rot(w: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) -> rotation (3, 3)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(w) / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def interpolate_pose(A: np.ndarray, B: np.ndarray, s: float) -> np.ndarray:
    """Pose (4, 4) a fraction s in [0, 1] from A to B: linear in position, geodesic in rotation."""
    R = A[:3, :3] @ exp_rot(s * log_rot(A[:3, :3].T @ B[:3, :3]))
    return pose(R, (1 - s) * A[:3, 3] + s * B[:3, 3])
