"""Stops and bus faults on the simulated rig, with the bridge's 50 Hz executor (no
chunks: it holds) reading the simulated puppet over the fake chain's packet path.

- The hard stop (a second stop while the safe stop runs): torque off at once, wherever
  the arm is.
- An arm pushing a fixed object: an overload latched, the run stopped naming the servo.
- A short burst of dropped replies is retried and counted, the arm holds, nothing stops;
  ``max_consecutive_bus_errors`` misses in a row request the safe stop, which keeps
  torque on while the bus is gone and finishes in the sleep pose once readings return.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from gendp_protocols.messages import ActionChunk
from gendp_protocols.robot import vx300s
from gendp_rehearsal.session import Rehearsal
from gendp_robot.config import SLEEP_POSE_RAD
from gendp_robot.estop import EStop
from gendp_robot.runner import build_executor, wait_for

from .conftest import FPS, make_world

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rehearsal]:
    world = make_world(seed=2, render_process=False)  # no cameras here
    world.start()
    try:
        yield Rehearsal(world, Path(tmp_path_factory.mktemp("rig")), fps=FPS)
    finally:
        world.stop()
    assert world.error is None, world.error


def test_hard_stop_turns_torque_off_at_once(rehearsal) -> None:
    cfg = rehearsal.config()
    hw = rehearsal.rig.hardware(cfg)
    rig = hw.arms()
    rig.connect(leaders=False)
    estop = EStop(hold_s=0.5)
    ex = build_executor(cfg, rig, hw.T_world_base(), estop)
    ex.start()
    try:
        assert wait_for(lambda: ex.loop.ticks > 10, 30.0)
        estop.trigger("key 'x'")  # the safe stop: holding for hold_s first
        time.sleep(0.1)
        estop.trigger("key 'x'")  # pressed again: hard stop
        assert estop.hard
        assert wait_for(lambda: not ex.running, 10.0)
        assert ex.torque_disabled
        servos = rehearsal.rig.puppet_servos(hw)["left"]
        assert not any(s.torque for s in servos)
        q = rehearsal.rig.sim_joints()[0, :6]
        assert np.abs(q - np.asarray(SLEEP_POSE_RAD)).max() > 0.3  # limp where it was
    finally:
        ex.stop()
        rig.close()


def test_dropped_status_packets_then_lost_bus_safe_stop(rehearsal) -> None:
    cfg = rehearsal.config()
    hw = rehearsal.rig.hardware(cfg)
    rig = hw.arms()
    rig.connect(leaders=False)
    chain = hw.fake_network.chains[cfg.arms[0].puppet.port]
    estop = EStop()
    ex = build_executor(cfg, rig, hw.T_world_base(), estop)
    ex.start()
    try:
        assert wait_for(lambda: ex.executed_ticks + ex.loop.ticks > 20, 30.0)
        q_hold = rehearsal.rig.sim_joints()[0, :6].copy()

        # a burst: 3 replies lost (one tick's read and its retry, then one more)
        chain.drop_replies = 3
        assert wait_for(lambda: chain.drop_replies == 0 and ex.bus_errors >= 1, 10.0)
        ticks = ex.loop.ticks
        assert wait_for(lambda: ex.loop.ticks > ticks + 25, 10.0)
        assert not estop.triggered and ex.running
        assert np.abs(rehearsal.rig.sim_joints()[0, :6] - q_hold).max() < 0.01  # held

        # a lost bus: every reply gone for a while (~2 s at the SDK's packet timeout)
        chain.drop_replies = 60
        assert wait_for(lambda: estop.triggered, 20.0)
        assert "bus errors in a row" in estop.reason
        servos = rehearsal.rig.puppet_servos(hw)["left"]
        assert all(s.torque for s in servos)  # no torque off while the bus is gone
        assert wait_for(lambda: not ex.running, 60.0)
        assert ex.torque_disabled and not rig.puppet_torque().any()
        q = rehearsal.rig.sim_joints()[0, :6]
        assert np.abs(q - np.asarray(SLEEP_POSE_RAD)).max() < 0.06, q
        snap = ex.refusals.snapshot()
        assert snap["bus_error"] >= 10 and chain.dropped >= 63
        print(f"rehearsal bus faults: refusals {snap}, control loop {ex.loop.timing().line()}")
    finally:
        ex.stop()
        rig.close()


def test_arm_pushing_a_fixed_object_overloads_and_stops_naming_the_servo(rehearsal) -> None:
    """A fixed box beside the gripper; a chunk swings the waist into it. The simulated arm
    stops at the box, a servo strains against its goal and latches an overload after
    1 s, the executor's poll names the motor and the safe stop begins; it keeps torque on,
    since the limp servo cannot bring the arm to rest in the sleep pose."""
    cfg = rehearsal.config()
    hw = rehearsal.rig.hardware(cfg)
    rig = hw.arms()
    rig.connect(leaders=False)
    estop = EStop()
    ex = build_executor(cfg, rig, hw.T_world_base(), estop)
    ex.start()
    try:
        assert wait_for(lambda: ex.present_state() is not None, 10.0)
        q0 = ex.present_state()
        ee = rehearsal.world.arm_bases()[0] @ vx300s.forward_kinematics(q0[:6])
        # the waist turns the gripper toward +y: a box 8 cm beside it stops it
        centre = ee[:3, 3] + np.array([0.0, 0.11, 0.0])
        rehearsal.world.add_static_box(tuple(centre), (0.04, 0.03, 0.06))
        # 0.6 rad (well into the box) within the chunk's expiry; then it holds that goal
        steps = 8
        actions = np.tile(q0, (steps, 1))
        actions[:, 0] += np.linspace(0.075, 0.6, steps)
        now = time.time_ns()
        chunk = ActionChunk(
            robot_id=cfg.robot_id,
            obs_seq=1,
            obs_capture_time_ns=now,
            start_time_ns=now + 50_000_000,
            dt=0.1,
            actions=actions.astype(np.float32),
            action_space="joint_pos",
        )
        assert ex.admit_now(chunk)
        assert wait_for(lambda: ex.hardware_fault is not None, 20.0), rehearsal.rig.sim_joints()
        # which servo gives first is the simulation's business (the box also twists the
        # forearm); the message names it
        m = re.search(r"left puppet id (\d) \((\w+)\): overload", ex.hardware_fault)
        assert m, ex.hardware_fault
        assert estop.triggered and "servo hardware error" in estop.reason
        (servo,) = [s for s in rehearsal.rig.puppet_servos(hw)["left"] if s.id == int(m[1])]
        assert servo.hardware_error & 0x20 and not servo.torque
        q = rehearsal.rig.sim_joints()[0]
        # held back or twisted by the box: somewhere far from the commanded joints
        assert np.abs(q[:6] - actions[-1, :6]).max() > 0.2, q
        time.sleep(1.0)
        assert ex.running and not ex.torque_disabled  # not resting: torque stays on
        print(f"rehearsal overload: {m[0]} (the waist pushed into a fixed box)")
        estop.trigger_hard("test over")
        assert wait_for(lambda: not ex.running, 10.0)
    finally:
        ex.stop()
        rig.close()
