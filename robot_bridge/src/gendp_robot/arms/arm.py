"""Puppet (ViperX 300s) and leader (WidowX) arms in ALOHA units.

An arm's state is (7,): 6 joint angles in radians, then the gripper normalized to
0 (closed) .. 1 (open). Servo ticks <-> joint radians: ``joint = sign * servo_rad + offset``.
"""

from __future__ import annotations

import logging

import numpy as np

from gendp_robot.arms import control_table as ct
from gendp_robot.arms.bus import DynamixelBus, DynamixelError
from gendp_robot.config import GripperMapping, ServoChain

log = logging.getLogger(__name__)


def normalize_gripper(rad: np.ndarray | float, mapping: GripperMapping) -> np.ndarray:
    """Gripper angle (rad) -> 0 closed .. 1 open (not clipped)."""
    return (np.asarray(rad, dtype=np.float64) - mapping.closed_rad) / (
        mapping.open_rad - mapping.closed_rad
    )


def unnormalize_gripper(x: np.ndarray | float, mapping: GripperMapping) -> np.ndarray:
    """0 closed .. 1 open -> gripper angle (rad)."""
    return mapping.closed_rad + np.asarray(x, dtype=np.float64) * (
        mapping.open_rad - mapping.closed_rad
    )


class Arm:
    """Seven servos on one bus: 6 joints + gripper."""

    def __init__(self, name: str, bus: DynamixelBus, chain: ServoChain, gripper: GripperMapping):
        self.name = name
        self.bus = bus
        self.chain = chain
        self.gripper = gripper
        self.ids = list(chain.ids)
        self._signs = np.asarray(chain.signs, dtype=np.float64)
        self._offsets = np.asarray(chain.offsets_rad, dtype=np.float64)
        self.models: dict[int, str] = {}

    def connect(self) -> None:
        """Open the port and ping every servo (raises naming the missing id)."""
        self.bus.open()
        for i in self.ids:
            try:
                model = self.bus.ping(i)
            except DynamixelError as e:
                raise DynamixelError(f"arm {self.name}: servo id {i} does not answer ({e})") from e
            self.models[i] = ct.MODEL_NAMES.get(model, f"model {model}")

    def close(self) -> None:
        self.bus.close()

    def ticks_to_state(self, ticks: np.ndarray) -> np.ndarray:
        """(7,) ticks -> (7,) [6 joint rad, normalized gripper]."""
        rad = self._signs * ct.ticks_to_rad(ticks) + self._offsets
        rad[6] = normalize_gripper(rad[6], self.gripper)
        return rad

    def state_to_ticks(self, state: np.ndarray) -> np.ndarray:
        """(7,) [6 joint rad, normalized gripper] -> (7,) ticks."""
        rad = np.array(state, dtype=np.float64)
        rad[6] = unnormalize_gripper(rad[6], self.gripper)
        return ct.rad_to_ticks((rad - self._offsets) / self._signs)

    def read_state(self) -> np.ndarray:
        """(7,) present joint angles (rad) and normalized gripper, one sync read."""
        ticks = self.bus.sync_read(ct.PRESENT_POSITION, self.ids)
        return self.ticks_to_state(np.array([ticks[i] for i in self.ids]))

    def set_torque(self, enabled: bool) -> None:
        self.bus.sync_write(ct.TORQUE_ENABLE, {i: int(enabled) for i in self.ids})

    def torque_enabled(self) -> np.ndarray:
        """(7,) bool, read back from the servos."""
        t = self.bus.sync_read(ct.TORQUE_ENABLE, self.ids)
        return np.array([bool(t[i]) for i in self.ids])

    def settings(self) -> dict[str, object]:
        """What the servos report: models, operating modes, torque."""
        modes = self.bus.sync_read(ct.OPERATING_MODE, self.ids)
        return {
            "models": {i: self.models.get(i, "?") for i in self.ids},
            "operating_modes": {i: modes[i] for i in self.ids},
            "torque": self.torque_enabled().tolist(),
        }


class PuppetArm(Arm):
    """ViperX 300s: joints in position mode, gripper in current-based position mode."""

    def __init__(
        self,
        name: str,
        bus: DynamixelBus,
        chain: ServoChain,
        gripper: GripperMapping,
        gripper_current_limit_ma: float = 300.0,
    ):
        super().__init__(name, bus, chain, gripper)
        self.gripper_current_limit_ma = gripper_current_limit_ma

    def configure(self) -> None:
        """Torque off, operating modes and gripper current limit (EEPROM), then torque on
        holding the present position (goal = present, so nothing jumps)."""
        self.set_torque(False)
        modes = {i: ct.MODE_POSITION for i in self.ids[:6]}
        modes[self.ids[6]] = ct.MODE_CURRENT_BASED_POSITION
        self.bus.sync_write(ct.OPERATING_MODE, modes)
        limit = round(self.gripper_current_limit_ma / ct.CURRENT_MA_PER_UNIT)
        self.bus.write(self.ids[6], ct.CURRENT_LIMIT, limit)
        self.bus.write(self.ids[6], ct.GOAL_CURRENT, limit)
        present = self.bus.sync_read(ct.PRESENT_POSITION, self.ids)
        self.bus.sync_write(ct.GOAL_POSITION, present)
        self.set_torque(True)
        log.info("puppet %s configured: modes %s, gripper current %d", self.name, modes, limit)

    def write_goal(self, state: np.ndarray) -> None:
        """(7,) goal [6 joint rad, normalized gripper], one sync write."""
        ticks = self.state_to_ticks(state)
        self.bus.sync_write(ct.GOAL_POSITION, dict(zip(self.ids, ticks.tolist())))


class LeaderArm(Arm):
    """WidowX leader: torque off, moved by the operator's hand, read only."""

    def configure(self) -> None:
        self.set_torque(False)
