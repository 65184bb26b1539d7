"""The Dynamixel layer through the real SDK over a fake serial line."""

from __future__ import annotations

import time

import numpy as np
import pytest
from gendp_robot.arms import control_table as ct
from gendp_robot.arms.arm import normalize_gripper, unnormalize_gripper
from gendp_robot.arms.bus import DynamixelBus, DynamixelError
from gendp_robot.config import GripperMapping
from gendp_robot.fake.dynamixel import FakeDynamixelNetwork, SimulatedServo, vx300s_chain


@pytest.fixture
def bus() -> DynamixelBus:
    net = FakeDynamixelNetwork()
    net.add_chain("fake://a", vx300s_chain((1, 2, 4, 6, 7, 8, 9)))
    b = DynamixelBus("fake://a", port_factory=net.port_factory)
    b.open()
    return b


def test_ping_reports_models_and_missing_id_times_out(bus: DynamixelBus) -> None:
    assert bus.ping(1) == 1020  # XM430-W350
    assert bus.ping(2) == 1120  # XM540-W270 (shoulder)
    with pytest.raises(DynamixelError, match="ping id 3"):
        bus.ping(3)  # a shadow servo is not on this fake chain


def test_eeprom_is_locked_while_torque_is_on(bus: DynamixelBus) -> None:
    bus.write(1, ct.TORQUE_ENABLE, 1)
    with pytest.raises(DynamixelError, match="address 11"):
        bus.write(1, ct.OPERATING_MODE, ct.MODE_CURRENT_BASED_POSITION)
    bus.write(1, ct.TORQUE_ENABLE, 0)
    bus.write(1, ct.OPERATING_MODE, ct.MODE_CURRENT_BASED_POSITION)
    assert bus.read(1, ct.OPERATING_MODE) == ct.MODE_CURRENT_BASED_POSITION


def test_sync_write_moves_servos_toward_goal_only_with_torque(bus: DynamixelBus) -> None:
    ids = [1, 2, 4]
    bus.sync_write(ct.GOAL_POSITION, {1: 2500, 2: 1500, 4: 2048})
    time.sleep(0.1)
    before = bus.sync_read(ct.PRESENT_POSITION, ids)
    assert before[1] == 2048  # torque off: no motion toward the goal
    bus.sync_write(ct.TORQUE_ENABLE, {i: 1 for i in ids})
    time.sleep(0.4)
    after = bus.sync_read(ct.PRESENT_POSITION, ids)
    assert abs(after[1] - 2500) <= 2 and abs(after[2] - 1500) <= 2


def test_rate_limited_first_order_dynamics() -> None:
    t = [0.0]
    servo = SimulatedServo(1, max_speed_rad_s=1.0, tau_s=0.01, clock=lambda: t[0])
    servo.write(ct.TORQUE_ENABLE.address, b"\x01")
    servo.write(ct.GOAL_POSITION.address, (3072).to_bytes(4, "little"))  # +pi/2
    t[0] = 0.5
    servo.advance()
    moved_rad = (servo.position - 2048) * ct.RAD_PER_TICK
    assert moved_rad == pytest.approx(0.5, abs=0.01)  # capped at 1 rad/s


def test_torque_off_shoulder_sags_toward_rest() -> None:
    t = [0.0]
    servo = SimulatedServo(2, fall_rad_s=0.3, rest_ticks=1000, clock=lambda: t[0])
    t[0] = 1.0
    servo.advance()
    assert 2048 - servo.position == pytest.approx(0.3 / ct.RAD_PER_TICK, rel=1e-6)


def test_units_and_gripper_mapping_round_trip() -> None:
    rad = np.linspace(-3.0, 3.0, 13)
    assert np.allclose(ct.ticks_to_rad(ct.rad_to_ticks(rad)), rad, atol=ct.RAD_PER_TICK)
    m = GripperMapping(open_rad=1.4910, closed_rad=-0.6213)
    assert normalize_gripper(1.4910, m) == pytest.approx(1.0)
    assert normalize_gripper(-0.6213, m) == pytest.approx(0.0)
    x = np.linspace(0, 1, 5)
    assert np.allclose(normalize_gripper(unnormalize_gripper(x, m), m), x)
    assert ct.to_signed(ct.to_unsigned(-5, 4), 4) == -5


def test_puppet_configure_sets_modes_and_holds_in_place(rig) -> None:
    for arm in rig.puppets:
        s = arm.settings()
        modes = list(s["operating_modes"].values())
        assert modes == [ct.MODE_POSITION] * 6 + [ct.MODE_CURRENT_BASED_POSITION]
        assert all(s["torque"])
    for arm in rig.leaders:
        assert not any(arm.torque_enabled())
    q0 = rig.read_puppets()
    time.sleep(0.2)
    assert np.allclose(rig.read_puppets(), q0, atol=2 * ct.RAD_PER_TICK)  # nothing jumped
    goal = q0.copy()
    goal[0] += 0.3
    goal[6] = 1.0
    rig.write_puppets(goal)
    time.sleep(0.4)
    assert np.allclose(rig.read_puppets(), goal, atol=0.01)
