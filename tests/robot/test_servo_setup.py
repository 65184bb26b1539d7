"""Servo set-up on connect (issue 18 item 4), through the fake chain's control tables."""

from __future__ import annotations

import time

import numpy as np
import pytest
from gendp_robot.arms import control_table as ct
from gendp_robot.arms.arm import ServoSetupError
from gendp_robot.config import GRIPPER_PRESETS, fake_config
from gendp_robot.hardware import fake_hardware
from gendp_robot.runner import wait_for


def leftover_state(hw) -> None:
    """What the last session (or the factory) left behind on every puppet chain."""
    for a in hw.config.arms:
        chain = hw.fake_network.chains[a.puppet.port]
        chain.servos[a.puppet.ids[6]].latch_error(0x20)  # gripper overloaded last time
        shoulder = chain.servos[a.puppet.ids[1]]
        shoulder._set(ct.DRIVE_MODE, 1 | ct.DRIVE_MODE_TIME_BASED_PROFILE)
        for s in chain.servos.values():
            s._set(ct.PROFILE_VELOCITY, 2000)  # a 2 s time-based profile
            s._set(ct.POSITION_P_GAIN, 400)


@pytest.mark.parametrize("preset", ["aloha1", "aloha2"])
def test_connect_sets_up_servos_and_reads_them_back(preset: str) -> None:
    cfg = fake_config(num_cameras=1, num_arms=2, preset=preset)
    hw = fake_hardware(cfg)
    leftover_state(hw)
    rig = hw.arms()
    rig.connect()
    try:
        want_current = GRIPPER_PRESETS[preset]["gripper_goal_current_units"]
        for arm, a in zip(rig.puppets, cfg.arms):
            servos = hw.fake_network.chains[a.puppet.port].servos
            gripper = servos[a.puppet.ids[6]]
            assert gripper.reboots == 1 and gripper.hardware_error == 0 and gripper.torque
            assert arm.bus.read(a.puppet.ids[6], ct.GOAL_CURRENT) == want_current
            for shadow, primary in ((3, 2), (5, 4)):
                assert arm.bus.read(shadow, ct.SECONDARY_ID) == primary
                assert servos[shadow].torque  # enabled through its primary's id
            assert arm.bus.read(a.puppet.ids[1], ct.DRIVE_MODE) == 1  # time-based bit cleared
            assert all(v == 0 for v in arm.bus.sync_read(ct.PROFILE_VELOCITY, arm.all_ids).values())
            assert arm.bus.read(a.puppet.ids[1], ct.POSITION_P_GAIN) == 800
            assert arm.settings()["hardware_errors"] == {}
        # No 2 s lag: a 0.3 rad shoulder step arrives in a fraction of a second.
        q = rig.read_puppets()
        goal = q.copy()
        goal[1] += 0.3
        rig.write_puppets(goal)
        assert wait_for(lambda: abs(rig.read_puppets()[1] - goal[1]) < 0.01, 0.6)
    finally:
        rig.close()


def test_leftover_reversed_drive_mode_is_corrected_not_obeyed() -> None:
    """A waist left in reverse would report a mirrored angle and drive the wrong way."""
    cfg = fake_config(num_cameras=1, num_arms=1)
    hw = fake_hardware(cfg)
    a = cfg.arms[0]
    waist = hw.fake_network.chains[a.puppet.port].servos[a.puppet.ids[0]]
    waist.position += 300  # the waist is off centre
    waist._set(ct.DRIVE_MODE, 1)
    rig = hw.arms()
    rig.connect(leaders=False)
    try:
        q = rig.read_puppets()
        assert q[0] == pytest.approx(300 * ct.RAD_PER_TICK, abs=2 * ct.RAD_PER_TICK)
        goal = q.copy()
        goal[0] += 0.2
        rig.write_puppets(goal)
        time.sleep(0.3)
        rig.read_puppets()
        assert waist.position > 2048 + 300  # it turned the commanded way
    finally:
        rig.close()


def test_latched_joint_error_on_connect_names_the_motor() -> None:
    cfg = fake_config(num_cameras=1, num_arms=1)
    hw = fake_hardware(cfg)
    a = cfg.arms[0]
    hw.fake_network.chains[a.puppet.port].servos[a.puppet.ids[2]].latch_error(0x04)
    rig = hw.arms()
    with pytest.raises(ServoSetupError, match=r"left puppet id 4 \(elbow\): overheating"):
        rig.connect(leaders=False)
    rig.close()


def test_shadow_left_on_its_own_id_fights_its_primary() -> None:
    """The fake's shadow model: a torqued shadow holding another goal overloads the pair."""
    cfg = fake_config(num_cameras=1, num_arms=1)
    hw = fake_hardware(cfg)
    a = cfg.arms[0]
    rig = hw.arms()
    rig.connect(leaders=False)
    try:
        arm = rig.puppets[0]
        arm.set_torque(False)
        arm.bus.write(3, ct.SECONDARY_ID, ct.SECONDARY_ID_NONE)  # shadow detached
        arm.bus.write(3, ct.GOAL_POSITION, 1000)
        arm.bus.write(3, ct.TORQUE_ENABLE, 1)
        arm.set_torque(True)
        servos = hw.fake_network.chains[a.puppet.port].servos
        assert wait_for(lambda: (arm.read_state() is not None) and servos[2].hardware_error, 3.0)
        assert arm.hardware_errors().get(2) == 0x20
    finally:
        rig.close()


def test_hold_present_then_torque_keeps_pose() -> None:
    cfg = fake_config(num_cameras=1, num_arms=1)
    hw = fake_hardware(cfg)
    rig = hw.arms()
    rig.connect(leaders=False)
    try:
        q0 = rig.read_puppets()
        time.sleep(0.2)
        assert np.allclose(rig.read_puppets(), q0, atol=2 * ct.RAD_PER_TICK)
    finally:
        rig.close()


def test_second_connect_fixes_a_primary_without_breaking_its_shadow() -> None:
    """With Secondary IDs set, a write to id 2 also reaches shadow 3: the set-up must leave
    both as configured (the shadow's own value is written last and read back)."""
    cfg = fake_config(num_cameras=1, num_arms=1)
    hw = fake_hardware(cfg)
    a = cfg.arms[0]
    servos = hw.fake_network.chains[a.puppet.port].servos
    rig = hw.arms()
    rig.connect(leaders=False)
    rig.close()
    servos[2]._set(ct.DRIVE_MODE, 1 | ct.DRIVE_MODE_TIME_BASED_PROFILE)
    rig = hw.arms()
    rig.connect(leaders=False)
    try:
        arm = rig.puppets[0]
        assert arm.bus.read(2, ct.DRIVE_MODE) == 1
        assert arm.bus.read(3, ct.DRIVE_MODE) == 0
        assert arm.bus.read(3, ct.SECONDARY_ID) == 2
        assert servos[3].torque and servos[2].torque
    finally:
        rig.close()
