"""vx300s kinematics and point model (numpy only)."""

from __future__ import annotations

import numpy as np
import pytest
from gendp_protocols.robot import vx300s


def test_zero_pose_is_the_stretched_arm_from_the_mjcf() -> None:
    T = vx300s.forward_kinematics(np.zeros(6))
    reach = 0.05955 + 0.2 + 0.1 + 0.069744 + vx300s.EE_OFFSET_M
    np.testing.assert_allclose(T[:3, 3], [reach, 0.0, 0.079 + 0.04805 + 0.3], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_forward_kinematics_batches_like_single_calls() -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(vx300s.JOINT_LIMITS[:, 0], vx300s.JOINT_LIMITS[:, 1], size=(5, 3, 6))
    T = vx300s.forward_kinematics(q)
    assert T.shape == (5, 3, 4, 4)
    np.testing.assert_allclose(T[2, 1], vx300s.forward_kinematics(q[2, 1]), atol=1e-12)
    np.testing.assert_allclose(vx300s.link_frames(q[2, 1])[-1], T[2, 1], atol=1e-12)


def test_jacobian_matches_finite_differences() -> None:
    q = np.array([0.3, -0.5, 0.8, 0.2, -0.4, 0.6])
    J = vx300s.jacobian(q)
    eps = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        T1, T0 = vx300s.forward_kinematics(q + dq), vx300s.forward_kinematics(q - dq)
        np.testing.assert_allclose((T1[:3, 3] - T0[:3, 3]) / (2 * eps), J[:3, i], atol=1e-6)
        dR = (T1[:3, :3] - T0[:3, :3]) / (2 * eps) @ vx300s.forward_kinematics(q)[:3, :3].T
        w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
        np.testing.assert_allclose(w, J[3:, i], atol=1e-6)


@pytest.mark.parametrize("seed", range(10))
def test_inverse_kinematics_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    lo, hi = vx300s.JOINT_LIMITS.T
    q_true = rng.uniform(lo * 0.7, hi * 0.7)
    T = vx300s.forward_kinematics(q_true)
    q0 = np.clip(q_true + rng.normal(0, 0.3, 6), lo, hi)
    q, ok = vx300s.inverse_kinematics(T, q0)
    assert ok
    assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
    T_q = vx300s.forward_kinematics(q)
    assert np.linalg.norm(T_q[:3, 3] - T[:3, 3]) < 2e-4
    assert np.abs(T_q[:3, :3] - T[:3, :3]).max() < 2e-3


def test_inverse_kinematics_reports_unreachable_pose() -> None:
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.0, 0.3]
    q, ok = vx300s.inverse_kinematics(T, np.zeros(6))
    assert not ok
    assert np.all(q >= vx300s.JOINT_LIMITS[:, 0]) and np.all(q <= vx300s.JOINT_LIMITS[:, 1])


def test_gripper_normalization_round_trips_and_matches_aloha_constants() -> None:
    assert vx300s.normalize_gripper(vx300s.GRIPPER_OPEN_RAD) == pytest.approx(1.0)
    assert vx300s.normalize_gripper(vx300s.GRIPPER_CLOSED_RAD) == pytest.approx(0.0)
    x = np.linspace(0, 1, 7)
    np.testing.assert_allclose(vx300s.normalize_gripper(vx300s.unnormalize_gripper(x)), x)
    assert vx300s.finger_position(1.0) == pytest.approx(vx300s.FINGER_OPEN_M)
    assert vx300s.finger_position(0.0) == pytest.approx(vx300s.FINGER_CLOSED_M)
    assert vx300s.finger_gap(0.0) == 0.0 and 0.06 < vx300s.finger_gap(1.0) < 0.075


def test_surface_points_follow_the_links() -> None:
    q = np.array([0.4, -0.3, 0.5, 0.0, 0.6, 0.0])
    T_wb = np.eye(4)
    T_wb[:3, 3] = [-0.45, 0.1, 0.0]
    pts = vx300s.robot_surface_points(q, T_wb)
    assert pts.shape[1] == 3 and len(pts) > 5000
    # every point is within the arm's reach sphere around the shoulder, and near some link
    shoulder = T_wb[:3, 3] + [0, 0, 0.079]
    assert np.linalg.norm(pts - shoulder, axis=1).max() < 0.85
    frames = vx300s.link_frames(q)
    origins = frames[:, :3, 3] + T_wb[:3, 3]
    d = np.linalg.norm(pts[:, None, :] - origins[None], axis=2).min(1)
    assert d.max() < 0.25
    fewer = vx300s.robot_surface_points(q, T_wb, points_per_link=100)
    assert len(fewer) == 100 * 9


def test_gripper_points_open_wider_than_closed() -> None:
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    open_pts = vx300s.gripper_points(T, 1.0, n=400)
    closed_pts = vx300s.gripper_points(T, 0.0, n=400)
    assert open_pts.shape == (400, 3)
    tip = lambda p: p[np.abs(p[:, 0] - 0.1) < 0.02]  # noqa: E731  points near the ee plane
    assert np.ptp(tip(open_pts)[:, 1]) > np.ptp(tip(closed_pts)[:, 1]) + 0.05
    assert np.linalg.norm(tip(closed_pts) - T[:3, 3], axis=1).min() < 0.01


def test_closed_form_candidates_contain_the_true_joints() -> None:
    rng = np.random.default_rng(7)
    lo, hi = vx300s.JOINT_LIMITS.T
    for _ in range(50):
        q_true = rng.uniform(lo * 0.9, hi * 0.9)
        candidates = vx300s.analytic_ik_candidates(vx300s.forward_kinematics(q_true))
        assert min(np.abs(c - q_true).max() for c in candidates) < 1e-6
        for c in candidates:
            np.testing.assert_allclose(
                vx300s.forward_kinematics(c), vx300s.forward_kinematics(q_true), atol=1e-6
            )


def test_inverse_kinematics_follows_a_path_continuously() -> None:
    """Small target steps give small joint steps (no branch jumps)."""
    q = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
    T0 = vx300s.forward_kinematics(q)
    down = np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])  # gripper x pointing down
    for s in np.linspace(0, 1, 80)[1:]:
        T = np.eye(4)
        T[:3, 3] = (1 - s) * T0[:3, 3] + s * np.array([0.4, -0.1, 0.1])
        # interpolate the orientation about y
        a = s * np.pi / 2
        T[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        q_next, ok = vx300s.inverse_kinematics(T, q)
        assert ok
        assert np.abs(q_next - q).max() < 0.6  # a branch flip would move a joint by ~pi
        q = q_next
    np.testing.assert_allclose(vx300s.forward_kinematics(q)[:3, :3], down, atol=2e-3)
