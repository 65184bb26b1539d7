"""The chunk gate (GenDP 0.1 m), IK for ee_pose chunks and the per-step command limiter."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from gendp_protocols.messages import ActionChunk
from gendp_protocols.robot import vx300s
from gendp_protocols.rotations import ee_action_from_pose
from gendp_robot.calibration import default_arm_bases
from gendp_robot.config import SafetyConfig
from gendp_robot.hardware import FAKE_START_RAD
from gendp_robot.safety import ChunkGate, CommandLimiter, RefusalLog, ee_positions_from_joints

BASES = np.stack(list(default_arm_bases(["left", "right"]).values()))
Q0 = np.tile(np.append(FAKE_START_RAD, 0.5), 2)


def chunk(actions: np.ndarray, space: str = "joint_pos") -> ActionChunk:
    now = time.time_ns()
    return ActionChunk(
        robot_id="r",
        obs_seq=3,
        obs_capture_time_ns=now,
        start_time_ns=now,
        dt=0.1,
        actions=actions.astype(np.float32),
        action_space=space,
    )


def small_steps(n: int = 8, step: float = 0.01) -> np.ndarray:
    a = np.tile(Q0, (n, 1))
    a[:, 0] += step * np.arange(1, n + 1)
    return a


def test_small_chunk_admitted_unchanged() -> None:
    gate = ChunkGate(SafetyConfig(), BASES, RefusalLog())
    out = gate.admit(chunk(small_steps()), Q0)
    assert out is not None and out.action_space == "joint_pos"
    assert np.allclose(out.actions, small_steps(), atol=1e-6)


@pytest.mark.parametrize("where", ["first", "middle"])
def test_ee_jump_refused_logged_and_counted(where: str, caplog: pytest.LogCaptureFixture) -> None:
    refusals = RefusalLog()
    gate = ChunkGate(SafetyConfig(max_ee_jump_m=0.1), BASES, refusals)
    a = small_steps()
    k = 0 if where == "first" else 4
    a[k:, 1] += 0.6  # shoulder: the gripper moves ~0.3 m in one step
    jump = np.linalg.norm(
        np.diff(ee_positions_from_joints(np.vstack([Q0, a]), BASES), axis=0), axis=-1
    )
    assert jump.max() > 0.1
    with caplog.at_level(logging.WARNING, logger="gendp_robot.safety"):
        assert gate.admit(chunk(a), Q0) is None
    assert refusals.snapshot() == {"ee_jump": 1}
    text = caplog.text
    assert "ee_jump" in text and "obs_seq 3" in text and "limit 0.1 m" in text
    assert ("from the present pose" in text) == (where == "first")


def test_ee_pose_chunk_converted_by_ik() -> None:
    gate = ChunkGate(SafetyConfig(), BASES, RefusalLog())
    q_path = small_steps(step=0.02)
    T_base_ee = vx300s.forward_kinematics(q_path.reshape(8, 2, 7)[..., :6])  # (8, 2, 4, 4)
    T_world_ee = np.einsum("aij,hajk->haik", BASES, T_base_ee)
    grip = q_path.reshape(8, 2, 7)[..., 6]
    ee = np.stack([ee_action_from_pose(T_world_ee[h], grip[h]) for h in range(8)])
    out = gate.admit(chunk(ee, "ee_pose"), Q0)
    assert out is not None and out.actions.shape == (8, 14)
    got = ee_positions_from_joints(out.actions.astype(np.float64), BASES)
    want = T_world_ee[..., :3, 3]
    assert np.abs(got - want).max() < 1e-3


def test_unreachable_ee_pose_refused() -> None:
    refusals = RefusalLog()
    gate = ChunkGate(SafetyConfig(), BASES, refusals)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, 3] = BASES[:, :3, 3] + [0, 0, 2.0]  # 2 m above the bases: out of reach
    a = np.tile(ee_action_from_pose(T, np.array([0.5, 0.5])), (4, 1))
    assert gate.admit(chunk(a, "ee_pose"), Q0) is None
    assert refusals.snapshot().get("ik_failed") == 1


def test_wrong_dimension_refused() -> None:
    refusals = RefusalLog()
    gate = ChunkGate(SafetyConfig(), BASES, refusals)
    assert gate.admit(chunk(np.zeros((4, 7))), Q0) is None
    assert refusals.snapshot() == {"wrong_dimension": 1}


def test_limiter_clamps_joint_limits_and_step() -> None:
    lim = CommandLimiter(SafetyConfig(max_joint_step_rad=0.05, max_gripper_step=0.1), arms=2)
    target = Q0.copy()
    target[1] = -3.0  # past the shoulder limit, and far
    target[6] = 1.7  # gripper past fully open
    r = lim.limit(target, Q0)
    assert set(r.clamped) == {"joint_limit", "max_joint_step"}
    assert r.command[1] == pytest.approx(Q0[1] - 0.05)
    assert r.command[6] == pytest.approx(Q0[6] + 0.1)
    prev = r.command
    for _ in range(200):
        prev = lim.limit(target, prev).command
    assert prev[1] == pytest.approx(vx300s.JOINT_LIMITS[1, 0] + 0.02)
    assert prev[6] == pytest.approx(1.0)
    ok = lim.limit(Q0 + 0.01, Q0)
    assert ok.clamped == [] and np.allclose(ok.command, Q0 + 0.01)


def test_every_clamp_counted_but_logged_at_most_once_per_interval(caplog) -> None:
    refusals = RefusalLog(clamp_log_interval_s=60.0)
    with caplog.at_level(logging.INFO, logger="gendp_robot.safety"):
        for k in range(100):
            refusals.clamp("max_joint_step", f"tick {k}")
        refusals.hold("stale")
        refusals.hold("stale")
    assert refusals.snapshot() == {"max_joint_step": 100, "hold_stale": 2}
    assert caplog.text.count("clamped (max_joint_step)") == 1
    assert caplog.text.count("holding the arm: stale") == 1
