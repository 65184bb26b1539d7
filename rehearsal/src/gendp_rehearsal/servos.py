"""The puppets' Dynamixel chains backed by the simulated ViperX joints.

The fake chain of :mod:`gendp_robot.fake.dynamixel` is reused whole (Protocol 2.0 packets
through the real ``dynamixel_sdk``, control tables, EEPROM lock, Secondary ID shadows,
hardware error bits and overload shutdown, per-byte line time and FTDI latency timer,
dropped replies). Only the motion of each puppet primary changes: :class:`SimServo`
moves its goal through the servo's own profile (drive mode, homing offset, Profile
Velocity, time-based profile, rate limit) and hands the resulting set-point to the
simulated joint's drive; present position, velocity and current come from the
simulation. A joint that cannot reach its goal (an obstacle, the table) strains and
latches an overload exactly as in the fake; a gripper in current-based position mode
squeezing an object does not.

Torque off: a hand (calibration, a test) moves the horn; otherwise the shoulder and
elbow sag toward their rest at the fake's rate (the real arm drops onto its cradle; the
simulated one has no cradle) and the other joints stay where they are.

Leaders have no simulated arm: they are the fake's servos, moved by
:class:`gendp_rehearsal.operator.ScriptedOperator`'s hand.
"""

from __future__ import annotations

import math

import numpy as np
from gendp_robot.arms import control_table as ct
from gendp_robot.config import SLEEP_POSE_RAD, GripperMapping, RobotConfig, ServoChain
from gendp_robot.fake.dynamixel import (
    _POSITION_MODES,
    FakeDynamixelNetwork,
    SimulatedServo,
)
from gendp_robot.hardware import fake_chain_servos

from gendp_rehearsal.world import SimWorld

GRIPPER = 6


class SimJoint:
    """One simulated joint seen as servo ticks in the servo's mounting frame.

    ``joint = sign * ticks_to_rad(ticks + homing) + offset`` (the robot config's
    convention, ``ServoChain``); the gripper's joint angle maps to the simulated finger
    opening through the rig's true gripper limits ``gripper``.
    """

    def __init__(
        self,
        world: SimWorld,
        arm: int,
        index: int,
        sign: float,
        offset_rad: float,
        homing: int,
        gripper: GripperMapping | None = None,
    ) -> None:
        self.world, self.arm, self.index = world, arm, index
        self.sign, self.offset, self.homing = sign, offset_rad, homing
        self.gripper = gripper

    def _to_sim(self, rad: float) -> float:
        if self.gripper is None:
            return rad
        g = self.gripper
        return (rad - g.closed_rad) / (g.open_rad - g.closed_rad)

    def _from_sim(self, x: float) -> float:
        if self.gripper is None:
            return x
        g = self.gripper
        return g.closed_rad + x * (g.open_rad - g.closed_rad)

    def rad_to_ticks(self, rad: float) -> float:
        return (rad - self.offset) / self.sign / ct.RAD_PER_TICK + ct.CENTER_TICKS - self.homing

    def ticks_to_rad(self, ticks: float) -> float:
        return self.sign * (ticks + self.homing - ct.CENTER_TICKS) * ct.RAD_PER_TICK + self.offset

    def read_ticks(self) -> float:
        return self.rad_to_ticks(
            self._from_sim(float(self.world.joint_state(self.arm)[self.index]))
        )

    def drive(self, ticks: float) -> None:
        self.world.set_target(self.arm, self.index, self._to_sim(self.ticks_to_rad(ticks)))


class SimServo(SimulatedServo):
    """A puppet servo whose horn is a simulated joint (see the module docstring)."""

    def __init__(self, servo_id: int, joint: SimJoint, **kw) -> None:
        self.joint = joint
        super().__init__(servo_id, position_ticks=joint.read_ticks(), **kw)
        self.setpoint = self.position

    def advance(self) -> None:
        now = self.clock()
        dt = max(now - self._t, 0.0)
        self._t = now
        before = self.position
        self.position = self.joint.read_ticks()
        mode = self._get(ct.OPERATING_MODE)
        torqued = self.torque and mode in _POSITION_MODES
        if torqued:
            lo, hi = self._get(ct.MIN_POSITION_LIMIT), self._get(ct.MAX_POSITION_LIMIT)
            goal = self._internal(min(max(self._get(ct.GOAL_POSITION), lo), hi))
            cap = self._speed_cap_ticks() * dt
            self.setpoint += max(-cap, min(cap, goal - self.setpoint))
        elif self.hand is not None:
            self.setpoint = float(self.hand(now))
        elif self.fall_ticks > 0:
            gap = self.rest_ticks - self.setpoint
            self.setpoint += math.copysign(min(abs(gap), self.fall_ticks * dt), gap)
        else:
            self.setpoint = self.position  # limp: stays where it is
        if self.obstacle is not None:
            self.setpoint = min(max(self.setpoint, self.obstacle[0]), self.obstacle[1])
        self.joint.drive(self.setpoint)
        if torqued:
            strained = abs(self.goal - self.position) > self.overload_error_ticks
            capped = mode == ct.MODE_CURRENT_BASED_POSITION  # current capped by Goal Current
            self._strain_s = self._strain_s + dt if strained and not capped else 0.0
            if self._strain_s >= self.overload_s:
                self.latch_error(0x20)
        else:
            self._strain_s = 0.0
        self.velocity = (self.position - before) / dt if dt > 0 else 0.0
        self._sync_present()

    def write(self, address: int, data: bytes) -> int:
        was_on = self.torque
        status = super().write(address, data)
        if self.torque and not was_on:
            self.setpoint = self.position  # torque on: start from where the horn is
        return status


def sim_puppet_chain(
    world: SimWorld, arm: int, chain: ServoChain, true_gripper: GripperMapping
) -> list[SimulatedServo]:
    """The 7 primaries of one puppet as :class:`SimServo` on arm ``arm`` of the world, plus
    the fake's shadow servos turning with shoulder and elbow."""
    drive_modes = chain.drive_modes or (0,) * 7
    models = [1020, 1120, 1120, 1020, 1020, 1020, 1020]  # XM430 / XM540, as the fake
    servos: list[SimulatedServo] = []
    by_id: dict[int, SimulatedServo] = {}
    for k, sid in enumerate(chain.ids):
        joint = SimJoint(
            world,
            arm,
            k,
            chain.signs[k],
            chain.offsets_rad[k],
            chain.homing_offsets[k],
            true_gripper if k == GRIPPER else None,
        )
        rest_rad = (*SLEEP_POSE_RAD, 0.0)[k]
        servo = SimServo(
            sid,
            joint,
            model=models[k],
            fall_rad_s=0.3 if k in (1, 2) else 0.0,
            rest_ticks=joint.rad_to_ticks(rest_rad) if k < GRIPPER else ct.CENTER_TICKS,
            mount_drive_mode=drive_modes[k],
        )
        by_id[sid] = servo
        servos.append(servo)
    for shadow, primary in chain.shadows.items():
        p = by_id[primary]
        s = SimulatedServo(
            shadow,
            model=p._get(ct.MODEL_NUMBER),
            position_ticks=p.position,
            mount_drive_mode=(chain.shadow_drive_modes or {}).get(shadow, 0),
        )
        s.primary = p
        servos.append(s)
    return servos


def leader_chain(chain: ServoChain, q: np.ndarray, true_gripper: GripperMapping):
    """A leader's fake servos (no simulated arm) resting at joints ``q`` (6,) with the
    gripper half open (its true limits)."""
    rad = np.append(np.asarray(q, float), 0.5 * (true_gripper.open_rad + true_gripper.closed_rad))
    return fake_chain_servos(chain, rad, leader=True)


def sim_network_for(
    config: RobotConfig,
    world: SimWorld,
    true_grippers: dict[str, tuple[GripperMapping, GripperMapping]],
    **chain_kw: float,
) -> FakeDynamixelNetwork:
    """One chain per configured port: puppet ``i`` drives the world's arm ``i``; leaders rest
    where their puppet is. ``true_grippers``: arm name -> (puppet, leader) true limits.
    ``chain_kw`` goes to every chain (``latency_timer_ms``, ``drop_probability``)."""
    if len(config.arms) != len(world.arms):
        raise ValueError(
            f"robot config has {len(config.arms)} arms, the task {world.task.name} "
            f"{len(world.arms)}"
        )
    net = FakeDynamixelNetwork()
    for i, a in enumerate(config.arms):
        puppet_g, leader_g = true_grippers[a.name]
        net.add_chain(a.puppet.port, sim_puppet_chain(world, i, a.puppet, puppet_g), **chain_kw)
        if a.leader is not None:
            q = world.joint_state(i)[:6]
            net.add_chain(a.leader.port, leader_chain(a.leader, q, leader_g), **chain_kw)
    return net
