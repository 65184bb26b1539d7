"""The camera driver boundary: what the capture code needs from a RealSense.

:class:`gendp_robot.cameras.realsense.RealSenseDriver` implements it with pyrealsense2;
:class:`gendp_robot.fake.realsense.FakeRealSense` implements it without hardware. Nothing
above this boundary knows which one it talks to.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from gendp_robot.config import CameraConfig

TimestampDomain = Literal["hardware_clock", "system_time", "global_time"]


@dataclass(frozen=True)
class DeviceInfo:
    serial: str
    name: str  # product name, e.g. "Intel RealSense D435"
    firmware: str = ""
    usb: str = ""


@dataclass
class RawFrames:
    """One colour + aligned depth pair as the device delivered it.

    color: (H, W, 3) uint8 RGB. depth: (H, W) uint16 millimetres, aligned to colour.
    timestamp_ms: device time of the colour exposure in ``domain``.
    host_receive_ns: ``time.time_ns()`` when the frames reached the host.
    """

    color: np.ndarray
    depth: np.ndarray
    timestamp_ms: float
    domain: TimestampDomain
    frame_number: int
    host_receive_ns: int


@dataclass
class Intrinsics:
    """K (3, 3) and distortion coefficients (5,) of the colour stream (depth is aligned to it)."""

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width: int = 640
    height: int = 480


class CameraDevice(Protocol):
    serial: str

    def start(self) -> None:
        """Start streaming colour + depth at the configured size and rate."""

    def apply_settings(self, config: CameraConfig) -> dict[str, float | str]:
        """Apply the sensor options and return the values read back from the device."""

    def intrinsics(self) -> Intrinsics: ...

    def wait_frames(self, timeout_s: float) -> RawFrames:
        """Block until the next frame pair (raises TimeoutError)."""

    def stop(self) -> None: ...


class CameraDriver(Protocol):
    def devices(self) -> list[DeviceInfo]: ...

    def open(self, config: CameraConfig) -> CameraDevice:
        """Raises LookupError naming the serial when no such device is connected."""
