"""Puppet (ViperX 300s) and leader (WidowX) arms in ALOHA units.

An arm's state is (7,): 6 joint angles in radians, then the gripper normalized to
0 (closed) .. 1 (open). Servo ticks <-> joint radians: ``joint = sign * servo_rad + offset``.
"""

from __future__ import annotations

import logging

import numpy as np
from gendp_protocols.robot import vx300s

from gendp_robot import clock
from gendp_robot.arms import control_table as ct
from gendp_robot.arms.bus import DynamixelBus, DynamixelError
from gendp_robot.config import POSITION_P_GAIN, GripperMapping, ServoChain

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


class ServoSetupError(DynamixelError):
    """A servo setting that did not read back as written, or a latched hardware error."""


JOINT_LABELS = (*vx300s.JOINT_NAMES, "gripper")


class Arm:
    """Seven servos on one bus (6 joints + gripper), plus the shoulder / elbow shadows."""

    role = "arm"

    def __init__(self, name: str, bus: DynamixelBus, chain: ServoChain, gripper: GripperMapping):
        self.name = name
        self.bus = bus
        self.chain = chain
        self.gripper = gripper
        self.ids = list(chain.ids)
        self.shadows = dict(chain.shadows)  # shadow id -> primary id
        self.all_ids = self.ids + sorted(self.shadows)
        self._signs = np.asarray(chain.signs, dtype=np.float64)
        self._offsets = np.asarray(chain.offsets_rad, dtype=np.float64)
        self.models: dict[int, str] = {}
        self.reboot_wait_s = 0.2

    def label(self, servo_id: int) -> str:
        """``"left puppet id 2 (shoulder)"``."""
        if servo_id in self.shadows:
            primary = self.shadows[servo_id]
            joint = JOINT_LABELS[self.ids.index(primary)] + " shadow"
        else:
            joint = JOINT_LABELS[self.ids.index(servo_id)] if servo_id in self.ids else "?"
        return f"{self.name} {self.role} id {servo_id} ({joint})"

    def connect(self) -> None:
        """Open the port and ping every servo, shadows included (raises naming the missing id)."""
        self.bus.open()
        for i in self.all_ids:
            try:
                model = self.bus.ping(i)
            except DynamixelError as e:
                raise DynamixelError(f"arm {self.name}: servo id {i} does not answer ({e})") from e
            self.models[i] = ct.MODEL_NAMES.get(model, f"model {model}")

    def close(self) -> None:
        self.bus.close()

    # ------------------------------------------------------------- set-up
    def hardware_errors(self) -> dict[int, int]:
        """Servo id -> Hardware Error Status bits, only the servos with a latched error."""
        status = self.bus.sync_read(ct.HARDWARE_ERROR_STATUS, self.all_ids)
        return {i: v for i, v in status.items() if v}

    def describe_errors(self, errors: dict[int, int]) -> str:
        parts = [f"{self.label(i)}: {ct.describe_hardware_error(b)}" for i, b in errors.items()]
        return (
            "; ".join(parts) + ". The servo has shut down (torque off). Free the arm (obstacle, "
            "load, cable), let it cool, then power-cycle the arm's supply or reboot the servo "
            "(Dynamixel Wizard) and start again; the gripper is rebooted on every connect."
        )

    def _expected_eeprom(self) -> list[tuple[ct.Register, dict[int, int]]]:
        c = self.chain
        drive = dict(zip(self.ids, c.drive_modes))
        drive.update(c.shadow_drive_modes or {})
        secondary = {i: ct.SECONDARY_ID_NONE for i in self.ids}
        secondary.update(self.shadows)
        homing = dict(zip(self.ids, c.homing_offsets))
        homing.update({s: homing[p] for s, p in self.shadows.items()})
        modes = {i: self._operating_mode(k) for k, i in enumerate(self.ids)}
        modes.update({s: modes[p] for s, p in self.shadows.items()})
        return [
            (ct.DRIVE_MODE, drive),
            (ct.SECONDARY_ID, secondary),
            (ct.HOMING_OFFSET, homing),
            (ct.OPERATING_MODE, modes),
        ]

    def _operating_mode(self, k: int) -> int:
        return ct.MODE_POSITION

    def _expected_ram(self) -> list[tuple[ct.Register, dict[int, int]]]:
        zero = {i: 0 for i in self.all_ids}
        gains = {i: POSITION_P_GAIN for i in self.ids[:6]}
        gains.update({s: POSITION_P_GAIN for s in self.shadows})
        return [
            (ct.PROFILE_VELOCITY, zero),
            (ct.PROFILE_ACCELERATION, dict(zero)),
            (ct.POSITION_P_GAIN, gains),
        ]

    def _mismatches(self, reg: ct.Register, want: dict[int, int]) -> dict[int, int]:
        got = self.bus.sync_read(reg, list(want))
        return {i: got[i] for i in want if got[i] != want[i]}

    def _write_and_verify(self, reg: ct.Register, want: dict[int, int]) -> None:
        for i, v in want.items():
            self.bus.write(i, reg, v)
        wrong = self._mismatches(reg, want)
        if wrong:
            detail = ", ".join(
                f"{self.label(i)} wrote {want[i]} reads {v}" for i, v in wrong.items()
            )
            raise ServoSetupError(f"{ct.register_name(reg)} did not read back: {detail}")

    def setup_servos(self) -> bool:
        """Write the configured EEPROM and RAM settings where they differ and read them back.

        Torque goes off only if an EEPROM value must change (EEPROM is locked while torque is
        on); returns whether it did. Raises :class:`ServoSetupError` on a latched hardware
        error or a value that does not read back.
        """
        errors = self.hardware_errors()
        if errors:
            raise ServoSetupError(self.describe_errors(errors))
        eeprom = [(reg, self._mismatches(reg, want), want) for reg, want in self._expected_eeprom()]
        eeprom = [(reg, want) for reg, wrong, want in eeprom if wrong]
        torque_off = bool(eeprom)
        if torque_off:
            log.warning(
                "%s %s: changing %s (torque off for the EEPROM writes)",
                self.name,
                self.role,
                ", ".join(ct.register_name(r) for r, _ in eeprom),
            )
            self.bus.sync_write(ct.TORQUE_ENABLE, {i: 0 for i in self.all_ids})
            for reg, want in eeprom:
                self._write_and_verify(reg, want)
        for reg, want in self._expected_ram():
            if self._mismatches(reg, want):
                self._write_and_verify(reg, want)
        return torque_off

    # ------------------------------------------------------------- state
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

    def read_gripper_rad(self) -> float:
        """The gripper servo's present angle in joint radians (not normalized)."""
        tick = self.bus.read(self.ids[6], ct.PRESENT_POSITION)
        return float(self._signs[6] * ct.ticks_to_rad(tick) + self._offsets[6])

    def write_goal(self, state: np.ndarray) -> None:
        """(7,) goal [6 joint rad, normalized gripper], one sync write."""
        ticks = self.state_to_ticks(state)
        self.bus.sync_write(ct.GOAL_POSITION, dict(zip(self.ids, ticks.tolist())))

    def hold_present(self) -> None:
        """Goal = present position on every servo, so enabling torque moves nothing."""
        present = self.bus.sync_read(ct.PRESENT_POSITION, self.ids)
        self.bus.sync_write(ct.GOAL_POSITION, present)

    def set_torque(self, enabled: bool, ids: list[int] | None = None) -> None:
        """Torque of the primaries (shadows follow through their Secondary ID)."""
        self.bus.sync_write(ct.TORQUE_ENABLE, {i: int(enabled) for i in ids or self.ids})

    def torque_enabled(self) -> np.ndarray:
        """(7,) bool, read back from the servos."""
        t = self.bus.sync_read(ct.TORQUE_ENABLE, self.ids)
        return np.array([bool(t[i]) for i in self.ids])

    def verify_torque(self, enabled: bool) -> None:
        """Read torque back from every servo, shadows included."""
        t = self.bus.sync_read(ct.TORQUE_ENABLE, self.all_ids)
        wrong = [i for i in self.all_ids if bool(t[i]) != enabled]
        if wrong:
            errors = self.hardware_errors()
            extra = f" ({self.describe_errors(errors)})" if errors else ""
            raise ServoSetupError(
                f"torque {'on' if enabled else 'off'} did not take on "
                + ", ".join(self.label(i) for i in wrong)
                + extra
            )

    def settings(self) -> dict[str, object]:
        """What the servos report: models, operating modes, drive modes, torque, errors."""
        modes = self.bus.sync_read(ct.OPERATING_MODE, self.ids)
        drive = self.bus.sync_read(ct.DRIVE_MODE, self.all_ids)
        secondary = self.bus.sync_read(ct.SECONDARY_ID, sorted(self.shadows))
        return {
            "models": {i: self.models.get(i, "?") for i in self.all_ids},
            "operating_modes": {i: modes[i] for i in self.ids},
            "drive_modes": {i: drive[i] for i in self.all_ids},
            "secondary_ids": {i: secondary[i] for i in sorted(self.shadows)},
            "hardware_errors": self.hardware_errors(),
            "torque": self.torque_enabled().tolist(),
        }


class PuppetArm(Arm):
    """ViperX 300s: joints in position mode, gripper in current-based position mode."""

    role = "puppet"

    def __init__(
        self,
        name: str,
        bus: DynamixelBus,
        chain: ServoChain,
        gripper: GripperMapping,
        gripper_goal_current_units: int = 300,
    ):
        super().__init__(name, bus, chain, gripper)
        self.gripper_goal_current_units = int(gripper_goal_current_units)

    def _operating_mode(self, k: int) -> int:
        return ct.MODE_CURRENT_BASED_POSITION if k == 6 else ct.MODE_POSITION

    def _expected_ram(self) -> list[tuple[ct.Register, dict[int, int]]]:
        return [
            *super()._expected_ram(),
            (ct.GOAL_CURRENT, {self.ids[6]: self.gripper_goal_current_units}),
        ]

    def configure(self) -> None:
        """ALOHA's follower set-up, verified by reading back: reboot the gripper (clears an
        overload latched in the last session), drive modes, Secondary IDs of the shadows,
        homing offsets, operating modes, profiles 0, P gains, gripper current limit and goal
        current (Dynamixel units); then torque on holding the present position."""
        g = self.ids[6]
        self.bus.reboot(g)
        clock.sleep(self.reboot_wait_s)
        limit = self.bus.read(g, ct.CURRENT_LIMIT)
        if limit < self.gripper_goal_current_units:
            self.bus.write(g, ct.TORQUE_ENABLE, 0)
            self._write_and_verify(ct.CURRENT_LIMIT, {g: self.gripper_goal_current_units})
        self.setup_servos()
        self.hold_present()
        self.set_torque(True)
        self.verify_torque(True)
        log.info(
            "puppet %s configured: gripper goal current %d units (%.0f mA)",
            self.name,
            self.gripper_goal_current_units,
            self.gripper_goal_current_units * ct.CURRENT_MA_PER_UNIT,
        )


class LeaderArm(Arm):
    """WidowX leader: torque off, moved by the operator's hand, read only (except while
    it is moved to the start pose before teleoperation)."""

    role = "leader"

    def configure(self) -> None:
        self.setup_servos()
        self.set_torque(False)
        self.verify_torque(False)
