"""Dynamixel X-series (XM430, XM540, XL430) Protocol 2.0 control table and unit conversions.

Addresses and sizes from the ROBOTIS e-Manual; the X series share one layout for
everything used here. Positions: 4096 ticks per revolution, 2048 = 0 rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Register:
    address: int
    size: int  # bytes
    signed: bool = False


MODEL_NUMBER = Register(0, 2)
ID = Register(7, 1)
DRIVE_MODE = Register(10, 1)
OPERATING_MODE = Register(11, 1)
SECONDARY_ID = Register(12, 1)
HOMING_OFFSET = Register(20, 4, signed=True)
CURRENT_LIMIT = Register(38, 2)
MAX_POSITION_LIMIT = Register(48, 4)
MIN_POSITION_LIMIT = Register(52, 4)
TORQUE_ENABLE = Register(64, 1)
HARDWARE_ERROR_STATUS = Register(70, 1)
POSITION_P_GAIN = Register(84, 2)
GOAL_CURRENT = Register(102, 2, signed=True)
PROFILE_ACCELERATION = Register(108, 4)
PROFILE_VELOCITY = Register(112, 4)
GOAL_POSITION = Register(116, 4, signed=True)
PRESENT_CURRENT = Register(126, 2, signed=True)
PRESENT_VELOCITY = Register(128, 4, signed=True)
PRESENT_POSITION = Register(132, 4, signed=True)
PRESENT_INPUT_VOLTAGE = Register(144, 2)
PRESENT_TEMPERATURE = Register(146, 1)

DRIVE_MODE_REVERSE = 0x01
DRIVE_MODE_TIME_BASED_PROFILE = 0x04
SECONDARY_ID_NONE = 255

# Hardware Error Status bits (address 70); a latched error turns torque off until a reboot.
HARDWARE_ERRORS = {
    0x01: "input voltage error",
    0x04: "overheating",
    0x08: "motor encoder error",
    0x10: "electrical shock",
    0x20: "overload",
}
STATUS_ALERT = 0x80
"""Status packet error bit 7: the servo has a latched hardware error."""

EEPROM_END = 64
"""Addresses below this are EEPROM: writable only with torque off."""

# Operating modes (address 11).
MODE_CURRENT = 0
MODE_VELOCITY = 1
MODE_POSITION = 3
MODE_EXTENDED_POSITION = 4
MODE_CURRENT_BASED_POSITION = 5
MODE_PWM = 16

MODEL_NAMES = {1020: "XM430-W350", 1120: "XM540-W270", 1060: "XL430-W250", 1200: "XL330-M288"}

TICKS_PER_REV = 4096
CENTER_TICKS = 2048
RAD_PER_TICK = 2.0 * np.pi / TICKS_PER_REV
CURRENT_MA_PER_UNIT = 2.69  # XM430 / XM540


def ticks_to_rad(ticks: np.ndarray) -> np.ndarray:
    """Servo ticks (N,) -> servo angle (N,) rad, 2048 = 0."""
    return (np.asarray(ticks, dtype=np.float64) - CENTER_TICKS) * RAD_PER_TICK


def rad_to_ticks(rad: np.ndarray) -> np.ndarray:
    """Servo angle (N,) rad -> ticks (N,) int64, clipped to one revolution [0, 4095]."""
    t = np.round(np.asarray(rad, dtype=np.float64) / RAD_PER_TICK + CENTER_TICKS)
    return np.clip(t, 0, TICKS_PER_REV - 1).astype(np.int64)


def to_unsigned(value: int, size: int) -> int:
    return int(value) & ((1 << (8 * size)) - 1)


def to_signed(value: int, size: int) -> int:
    bits = 8 * size
    value = int(value) & ((1 << bits) - 1)
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def register_name(reg: Register) -> str:
    """``Register(70, 1)`` -> ``"HARDWARE_ERROR_STATUS"`` (for messages)."""
    for name, value in globals().items():
        if value is reg or (isinstance(value, Register) and value == reg):
            return name
    return f"address {reg.address}"


def describe_hardware_error(bits: int) -> str:
    names = [name for bit, name in HARDWARE_ERRORS.items() if bits & bit]
    return ", ".join(names) or f"status {bits:#04x}"
