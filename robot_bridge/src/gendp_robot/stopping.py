"""What the control loops share for faults: tolerant bus reads, hardware-error polling,
and the stop sequence (safe stop to the sleep pose, or hard stop).

Both :class:`~gendp_robot.executor.SafeExecutor` and
:class:`~gendp_robot.teleop.TeleopRecorder` use these, so a dropped status packet, a
servo fault and an e-stop are handled the same way in policy runs and in teleoperation.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from gendp_robot.arms.arm import Arm
from gendp_robot.arms.bus import DynamixelError
from gendp_robot.arms.rig import ArmRig
from gendp_robot.config import SLEEP_POSE_RAD, START_POSE_RAD, SafetyConfig
from gendp_robot.estop import EStop
from gendp_robot.safety import ARM_DIM, RefusalLog

log = logging.getLogger(__name__)

GRIPPER = ARM_DIM - 1  # index of the normalized gripper in an arm's state

T = TypeVar("T")


class BusGuard:
    """Reads with retries; a miss is counted and returns None (the caller holds its last
    command); ``max_consecutive`` misses in a row request the safe stop."""

    def __init__(
        self, estop: EStop, refusals: RefusalLog, retries: int = 1, max_consecutive: int = 10
    ) -> None:
        self.estop = estop
        self.refusals = refusals
        self.retries = retries
        self.max_consecutive = max_consecutive
        self.errors = 0
        self.consecutive = 0
        self.failed_since_poll = False

    def read(self, fn: Callable[[], T]) -> T | None:
        error: DynamixelError | None = None
        for _ in range(self.retries + 1):
            try:
                value = fn()
            except DynamixelError as e:
                error = e
                continue
            self.consecutive = 0
            return value
        self.errors += 1
        self.consecutive += 1
        self.failed_since_poll = True
        self.refusals.refuse("bus_error", str(error))
        if self.consecutive >= self.max_consecutive:
            self.estop.request_stop(f"{self.consecutive} bus errors in a row ({error})")
        return None


class HardwareErrorPoller:
    """Reads Hardware Error Status (address 70) of every servo every ``every`` ticks and
    after a failed read; a latched error stops the run with a message naming the motor."""

    def __init__(self, arms: list[Arm], estop: EStop, every: int = 50) -> None:
        self.arms = arms
        self.estop = estop
        self.every = every
        self.fault: str | None = None

    def tick(self, k: int, guard: BusGuard) -> None:
        if self.fault is not None or (k % self.every and not guard.failed_since_poll):
            return
        guard.failed_since_poll = False
        for arm in self.arms:
            try:
                errors = arm.hardware_errors()
            except DynamixelError:
                continue  # the bus guard counts failed reads; try again at the next poll
            if errors:
                self.fault = arm.describe_errors(errors)
                log.error("servo hardware error: %s", self.fault)
                self.estop.request_stop(f"servo hardware error: {self.fault}")
                return


class StopSequence:
    """The control loop's last ticks after an e-stop.

    Safe stop: hold ``estop.hold_s``, then move every puppet (6 joints; grippers stay)
    through the start pose to the sleep pose at ``safety.stop_speed_rad_s`` with torque on,
    and turn torque off once the present pose is within ``stop_rest_tolerance_rad`` of
    sleep. Hard stop: torque off at the next tick. Torque off is retried until the bus
    takes it.
    """

    def __init__(
        self, rig: ArmRig, estop: EStop, safety: SafetyConfig, rate_hz: float, refusals: RefusalLog
    ) -> None:
        self.rig = rig
        self.estop = estop
        self.refusals = refusals
        self.step_rad = safety.stop_speed_rad_s / rate_hz
        self.tolerance = safety.stop_rest_tolerance_rad
        self.arms = len(rig.puppets)
        self.torque_disabled = False
        self.started_ns: int | None = None
        self._waypoints: list[np.ndarray] = []
        self._warned_not_resting = False

    @staticmethod
    def _pose(joints: tuple[float, ...], grippers: np.ndarray) -> np.ndarray:
        per_arm = np.tile(np.append(np.asarray(joints), 0.0), (len(grippers), 1))
        per_arm[:, 6] = grippers
        return per_arm.reshape(-1)

    def _plan(self, command: np.ndarray) -> None:
        grippers = command.reshape(self.arms, ARM_DIM)[:, GRIPPER]
        sleep = self._pose(SLEEP_POSE_RAD, grippers)
        start = self._pose(START_POSE_RAD, grippers)
        near_sleep = np.abs(command - sleep).max() < 0.3
        self._waypoints = [sleep] if near_sleep else [start, sleep]

    def _torque_off(self) -> bool:
        try:
            self.rig.set_puppet_torque(False)
        except DynamixelError as e:
            self.refusals.refuse("bus_error", f"torque off failed, retrying: {e}")
            return False
        self.torque_disabled = True
        return True

    def write(self, command: np.ndarray) -> None:
        """Write the puppets' goal positions; a bus error is counted as a refusal, not raised."""
        try:
            self.rig.write_puppets(command)
        except DynamixelError as e:
            self.refusals.refuse("bus_error", str(e))

    def tick(
        self, t_ns: int, command: np.ndarray, present: np.ndarray | None
    ) -> tuple[np.ndarray, bool]:
        """One control tick of the stop: (the command written, whether the loop goes on)."""
        if self.estop.hard:
            if self._torque_off():
                log.error("hard stop (%s): torque disabled", self.estop.hard_reason)
                return command, False
            return command, True
        if self.started_ns is None:
            self.started_ns = t_ns
            self._plan(command)
        self.refusals.hold("estop")
        if (t_ns - self.started_ns) * 1e-9 < self.estop.hold_s:
            self.write(command)
            return command, True
        target = self._waypoints[0]
        delta = np.clip(target - command, -self.step_rad, self.step_rad)
        command = command + delta
        self.write(command)
        if np.abs(target - command).max() >= 1e-9:
            return command, True
        if len(self._waypoints) > 1:
            self._waypoints.pop(0)
            return command, True
        at_goal = True
        if at_goal and present is not None:
            gap = np.abs((present - target).reshape(self.arms, ARM_DIM)[:, :GRIPPER]).max()
            if gap <= self.tolerance:
                if self._torque_off():
                    log.error(
                        "safe stop (%s): arms resting in the sleep pose, torque disabled",
                        self.estop.reason,
                    )
                    return command, False
            elif not self._warned_not_resting and (t_ns - self.started_ns) * 1e-9 > 30.0:
                self._warned_not_resting = True
                log.error(
                    "safe stop: the arms do not reach the sleep pose (%.3f rad off); holding "
                    "with torque on. Press stop again for torque off.",
                    gap,
                )
        return command, True
