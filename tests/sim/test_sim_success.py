"""Strict end-state success: hand-built and mid-expert states, judged after settling.

A pencil or mug still in the closed gripper is never a success, even where GenDP's
criterion (and the old check) already holds; the same episode released is.
"""

from __future__ import annotations

import itertools

import numpy as np
import sapien
from gendp_sim.env import SimEnv
from gendp_sim.poses import pose, rot_y, rot_z
from gendp_sim.tasks.base import entity_pose

PENCIL_STEPS_BEFORE_RELEASE = 30 + 15 + 10 + 4 + 18 + 35 + 20
"""insert_pencil expert: approach, grasp, lift, carry over the hole, lower (gripper shut)."""
MUG_STEPS_BEFORE_RELEASE = 30 + 20 + 10 + 4 + 15 + 40 + 25 + 12
"""hang_mug expert: ... carry beyond the branch tip, thread on, lower (gripper shut)."""


def _run_expert(env: SimEnv, steps: int | None, script=None):
    """Execute the next ``steps`` actions (all for None) of ``script`` (a new expert
    script for None); returns the script to go on with."""
    script = env.task.expert() if script is None else script
    for action in itertools.islice(script, steps):
        env.step(action, "ee_pose")
    return script


def _upright_in(env: SimEnv, dx: float = 0.0) -> None:
    """Teleport the pencil tip down, vertical, its tip 1 mm over the table at the hole
    centre shifted ``dx`` along the sharpener's x axis; the arm stays home."""
    task = env.task
    T_s = entity_pose(task.sharpener)
    p = T_s[:3, 3] + T_s[:3, 0] * dx + [0, 0, task.instance.pencil.length / 2 + 0.001]
    task.pencil.set_pose(sapien.Pose(pose(rot_y(np.pi / 2), p).astype(np.float32)))


def test_pencil_held_in_the_hole_is_not_success_until_released() -> None:
    env = SimEnv("insert_pencil", render=False)
    env.reset(2, "train")
    script = _run_expert(env, PENCIL_STEPS_BEFORE_RELEASE)
    task = env.task
    assert task.in_hole() and task.gendp_criterion()  # the geometry and the paper agree
    assert task.gripper_touches(task.pencil)
    assert not task.judge_end_state()  # still in the closed fingers after settling
    assert task.reached() >= {"lifted", "upright", "in_hole"}
    assert "released" not in task.reached()
    _run_expert(env, None, script)  # the rest of the script: open, withdraw
    assert not task.gripper_touches(task.pencil)
    assert task.judge_end_state()


def test_pencil_released_into_the_hole_is_success() -> None:
    env = SimEnv("insert_pencil", render=False)
    env.reset(5, "test")
    _upright_in(env)
    assert env.task.judge_end_state()
    assert not env.task.gripper_touches(env.task.pencil)


def test_pencil_released_beside_the_hole_is_not_success() -> None:
    env = SimEnv("insert_pencil", render=False)
    env.reset(5, "train")
    outer = env.task.instance.sharpener.outer_half
    _upright_in(env, dx=outer + 0.03)  # on the table beside the sharpener
    assert not env.task.judge_end_state()
    assert not env.task.in_hole()
    # lowered to the rim: upright, in the footprint but above the walls
    env.reset(5, "train")
    _upright_in(env)
    T = entity_pose(env.task.pencil)
    T[2, 3] += env.task.instance.sharpener.height
    env.task.pencil.set_pose(sapien.Pose(T.astype(np.float32)))
    assert not env.task.in_hole()


def test_mug_held_next_to_the_tree_is_not_success() -> None:
    """The mug pinched by its rim in the closed gripper, 7 cm from the pole towards the
    robot at a height GenDP counts, away from the branch."""
    from gendp_protocols.robot import vx300s
    from gendp_sim.tasks.hang_mug import PAD_BELOW_RIM

    env = SimEnv("hang_mug", render=False)
    env.reset(3, "train")
    task, arm = env.task, env.cell.arms[0]
    mug = task.instance.mug
    pole = entity_pose(task.tree)[:3, 3]
    origin = pole + [-0.07, 0.0, 0.1]
    d = np.array([0.0, 1.0, 0.0])  # handle direction, pinched on the opposite side
    task.mug.set_pose(sapien.Pose(pose(rot_z(np.pi / 2), origin).astype(np.float32)))
    down = np.array([0.0, 0.0, -1.0])
    rim = origin - d * (mug.radius - mug.wall / 2)
    T_ee = pose(
        np.stack([down, d, np.cross(down, d)], axis=1), rim + [0, 0, mug.height - PAD_BELOW_RIM]
    )
    q, ok = vx300s.inverse_kinematics(arm.T_base_world @ T_ee, arm.target)
    assert ok
    arm.set_state(q, 1.0)
    body = task.mug.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
    body.disable_gravity = True  # float while the fingers close on the rim
    arm.apply_targets(q, 0.0)
    arm.gripper_target = 0.0
    env.cell.settle(100)
    body.disable_gravity = False
    env.cell.settle(50)
    assert task.gripper_touches(task.mug)
    assert task.gendp_criterion()  # GenDP counts a mug in the hand next to the tree
    assert not task.handle_around_branch()
    assert not task.judge_end_state()
    assert task.gendp_criterion()  # still held there after settling


def test_mug_held_on_the_branch_is_not_success_until_released() -> None:
    env = SimEnv("hang_mug", render=False)
    env.reset(3, "train")
    script = _run_expert(env, MUG_STEPS_BEFORE_RELEASE)
    task = env.task
    assert task.handle_around_branch() and task.gripper_touches(task.mug)
    assert not task.success()
    _run_expert(env, None, script)
    assert task.judge_end_state()


def test_mug_hung_by_hand_and_released_is_success() -> None:
    """The mug teleported so the branch runs through the middle of its handle's opening,
    the arm at home: after settling it hangs on the branch."""
    env = SimEnv("hang_mug", render=False)
    env.reset(4, "test")
    task = env.task
    mug, tree = task.instance.mug, task.instance.tree
    T_tree = entity_pose(task.tree)
    a, b = (T_tree[:3, :3] @ p + T_tree[:3, 3] for p in tree.branch_segment())
    mid = (a + b) / 2
    along = (b - a) / np.linalg.norm(b - a)
    flat = along.copy()
    flat[2] = 0
    flat /= np.linalg.norm(flat)
    # mug y axis along the branch (in plan), handle (+x) to the branch's side, z up
    x_m = np.cross(flat, [0.0, 0.0, 1.0])
    R = np.stack([x_m, flat, [0.0, 0.0, 1.0]], axis=1)
    top = mug.height / 2 + mug.handle_height / 2 - mug.handle_thickness / 2
    opening = np.array([mug.radius + mug.handle_reach / 2, 0.0, top - tree.branch_radius - 0.004])
    p = mid - R @ opening
    task.mug.set_pose(sapien.Pose(pose(R, p).astype(np.float32)))
    assert task.handle_around_branch()
    assert task.judge_end_state()
    assert task.off_table() and not task.gripper_touches(task.mug)
    # the same mug standing on the table beside the tree is not hung
    task.mug.set_pose(
        sapien.Pose(pose(rot_z(0.0), T_tree[:3, 3] + [-0.12, 0, 0]).astype(np.float32))
    )
    assert not task.judge_end_state()


def test_an_episode_ends_early_only_after_the_strict_check_held_at_rest() -> None:
    """Rollout bookkeeping (the policy loop uses the same): GenDP's criterion and the
    in-hole geometry while the pencil is still held never end an episode; after the
    release it may end once the strict check held for EARLY_END_STEPS settled steps."""
    from gendp_sim.rollout import RolloutResult, _EpisodeChecks, _hold_step
    from gendp_sim.tasks.base import EARLY_END_STEPS

    env = SimEnv("insert_pencil", render=False)
    env.reset(2, "train")
    checks = _EpisodeChecks(env)
    never = _EpisodeChecks(env, early_end=False)  # gendp-sim eval --no-early-end
    script = env.task.expert()
    step = 0
    for action in itertools.islice(script, PENCIL_STEPS_BEFORE_RELEASE):
        env.step(action, "ee_pose")
        step += 1
        checks.update(step)
        never.update(step)
        assert not checks.may_end
    assert checks.gendp and env.task.in_hole() and checks.streak == 0
    for action in script:  # open and withdraw
        env.step(action, "ee_pose")
        step += 1
        checks.update(step)
        never.update(step)
    first = checks.streak_start
    assert first is not None and first > PENCIL_STEPS_BEFORE_RELEASE
    held = 0
    while not checks.may_end:
        _hold_step(env)
        step += 1
        held += 1
        checks.update(step)
        never.update(step)
        assert held <= EARLY_END_STEPS + 5
    assert never.resting_streak >= EARLY_END_STEPS and not never.may_end
    result = checks.finish(RolloutResult(2, "train", 2, False, step))
    assert result.success and result.gendp_criterion
    assert result.steps_to_success == first
