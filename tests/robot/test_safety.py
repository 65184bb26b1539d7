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


TABLE = SafetyConfig().workspace_min_m[2]


@pytest.mark.parametrize("arm", [0, 1])
@pytest.mark.parametrize("joint", range(6))
def test_limiter_joint_limits_on_every_arm_and_joint(arm: int, joint: int) -> None:
    safety = SafetyConfig()
    lim = CommandLimiter(safety, arms=2)
    lo, hi = vx300s.JOINT_LIMITS[joint]
    for beyond, edge in (
        (hi + 1.0, hi - safety.joint_limit_margin_rad),
        (lo - 1.0, lo + safety.joint_limit_margin_rad),
    ):
        cmd = Q0.copy()
        target = Q0.copy()
        target[arm * 7 + joint] = beyond
        for _ in range(400):
            cmd = lim.limit(target, cmd).command
        assert cmd[arm * 7 + joint] == pytest.approx(edge)
        others = np.delete(np.arange(14), arm * 7 + joint)
        assert np.array_equal(cmd[others], Q0[others])


@pytest.mark.parametrize("arm", [0, 1])
@pytest.mark.parametrize("joint", [1, 2])  # shoulder, elbow tip the gripper down
def test_limiter_stops_each_arm_at_the_table(arm: int, joint: int) -> None:
    lim = CommandLimiter(SafetyConfig(), arms=2, T_world_base=BASES)
    target = Q0.copy()
    target[arm * 7 + joint] = vx300s.JOINT_LIMITS[joint, 1] - 0.05
    z_target = ee_positions_from_joints(target, BASES)[arm, 2]
    assert z_target < TABLE  # unlimited, this command would drive the gripper into the table
    cmd, clamped = Q0.copy(), set()
    for _ in range(300):
        result = lim.limit(target, cmd)
        cmd = result.command
        clamped.update(result.clamped)
        assert ee_positions_from_joints(cmd, BASES)[arm, 2] >= TABLE - 1e-9
    assert "workspace" in clamped
    assert ee_positions_from_joints(cmd, BASES)[arm, 2] < TABLE + 0.03  # stopped just above
    other = 1 - arm
    assert np.array_equal(cmd[other * 7 : other * 7 + 7], Q0[other * 7 : other * 7 + 7])
    # Moving back up is allowed at once.
    up = lim.limit(Q0, cmd)
    assert "workspace" not in up.clamped


def test_limiter_lets_an_arm_outside_the_box_come_back() -> None:
    lim = CommandLimiter(SafetyConfig(workspace_max_m=(0.8, 1.0, 0.25)), arms=2, T_world_base=BASES)
    assert ee_positions_from_joints(Q0, BASES)[0, 2] > 0.25  # starts above the box
    lower = Q0.copy()
    lower[1] += 0.04  # shoulder forward: the gripper goes down, toward the box
    assert "workspace" not in lim.limit(lower, Q0).clamped
    higher = Q0.copy()
    higher[1] -= 0.04
    res = lim.limit(higher, Q0)
    assert "workspace" in res.clamped and np.array_equal(res.command[:6], Q0[:6])


@pytest.mark.parametrize("space", ["joint_pos", "ee_pose"])
def test_chunk_into_the_table_is_refused(space: str) -> None:
    refusals = RefusalLog()
    gate = ChunkGate(SafetyConfig(max_ee_jump_m=0.5), BASES, refusals)
    q_path = small_steps(step=0.0)
    q_path[:, 7 + 2] += np.linspace(0.1, 0.8, 8)  # right elbow folds the gripper down
    assert ee_positions_from_joints(q_path, BASES)[-1, 1, 2] < TABLE
    if space == "joint_pos":
        a = q_path
    else:
        T_base_ee = vx300s.forward_kinematics(q_path.reshape(8, 2, 7)[..., :6])
        T_world_ee = np.einsum("aij,hajk->haik", BASES, T_base_ee)
        grip = q_path.reshape(8, 2, 7)[..., 6]
        a = np.stack([ee_action_from_pose(T_world_ee[h], grip[h]) for h in range(8)])
    assert gate.admit(chunk(a, space), Q0) is None
    assert refusals.snapshot() == {"workspace": 1}
