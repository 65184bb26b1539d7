"""6D rotation and ee_pose action conversions."""

from __future__ import annotations

import numpy as np
from gendp_protocols.rotations import (
    EE_DIM,
    ee_action_from_pose,
    matrix_from_rot6d,
    pose_from_ee_action,
    rot6d_from_matrix,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

quats = hnp.arrays(
    np.float64, (4,), elements=st.floats(-1, 1, allow_nan=False, allow_infinity=False)
).filter(lambda q: np.linalg.norm(q) > 1e-3)


def rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@settings(max_examples=60, deadline=None)
@given(q=quats)
def test_rot6d_round_trip(q: np.ndarray) -> None:
    R = rotation(q)
    r6 = rot6d_from_matrix(R)
    assert r6.shape == (6,)
    np.testing.assert_allclose(r6, [R[0, 0], R[1, 0], R[2, 0], R[0, 1], R[1, 1], R[2, 1]])
    np.testing.assert_allclose(matrix_from_rot6d(r6), R, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(q=quats, noise=hnp.arrays(np.float64, (6,), elements=st.floats(-0.05, 0.05)))
def test_noisy_6d_gives_a_proper_rotation(q: np.ndarray, noise: np.ndarray) -> None:
    R = matrix_from_rot6d(rot6d_from_matrix(rotation(q)) + noise)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(R), 1.0)
    assert np.abs(R - rotation(q)).max() < 0.2


def test_batched_shapes() -> None:
    R = np.stack([rotation(np.array([1.0, 0, 0, 0])), rotation(np.array([0.5, 0.5, 0.5, 0.5]))])
    r6 = rot6d_from_matrix(np.stack([R, R]))
    assert r6.shape == (2, 2, 6)
    assert matrix_from_rot6d(r6).shape == (2, 2, 3, 3)


@settings(max_examples=30, deadline=None)
@given(
    q1=quats,
    q2=quats,
    xyz=hnp.arrays(np.float64, (2, 3), elements=st.floats(-1, 1)),
    g=hnp.arrays(np.float64, (2,), elements=st.floats(0, 1)),
)
def test_ee_action_round_trip(
    q1: np.ndarray, q2: np.ndarray, xyz: np.ndarray, g: np.ndarray
) -> None:
    T = np.tile(np.eye(4), (2, 1, 1))
    T[0, :3, :3], T[1, :3, :3] = rotation(q1), rotation(q2)
    T[:, :3, 3] = xyz
    a = ee_action_from_pose(T, g)
    assert a.shape == (2 * EE_DIM,) and a.dtype == np.float32
    np.testing.assert_allclose(a[:3], xyz[0], atol=1e-6)
    np.testing.assert_allclose(a[EE_DIM + 9], g[1], atol=1e-6)
    T2, g2 = pose_from_ee_action(a)
    np.testing.assert_allclose(T2, T, atol=1e-5)
    np.testing.assert_allclose(g2, g, atol=1e-6)


def test_single_arm_action_accepts_a_single_pose() -> None:
    a = ee_action_from_pose(np.eye(4), np.array([0.5]))
    np.testing.assert_allclose(a, [0, 0, 0, 1, 0, 0, 0, 1, 0, 0.5])
