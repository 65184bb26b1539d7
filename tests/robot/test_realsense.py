"""The real ``cameras/realsense.py`` driver through a fake ``pyrealsense2`` module, and
camera health: frame age per observation, reconnect after an unplug (issue 18 item 5)."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
from gendp_robot.cameras.capture import CameraRig, StaleCameraError
from gendp_robot.cameras.realsense import RealSenseDriver
from gendp_robot.config import CameraConfig
from gendp_robot.runner import wait_for

from .fake_pyrealsense2 import Device, FakeRealSenseUSB, option


@pytest.fixture
def usb(monkeypatch) -> FakeRealSenseUSB:
    bus = FakeRealSenseUSB([Device("111", "D435"), Device("405", "D405")])
    monkeypatch.setitem(sys.modules, "pyrealsense2", bus.module())
    return bus


def cameras() -> list[CameraConfig]:
    return [
        CameraConfig(name="front", serial="111", width=160, height=120),
        CameraConfig(name="wrist", serial="405", width=160, height=120),
    ]


def test_settings_on_the_right_sensor_d435_and_d405(usb: FakeRealSenseUSB) -> None:
    driver = RealSenseDriver()
    assert {d.serial: d.name for d in driver.devices()} == {
        "111": "Intel RealSense D435",
        "405": "Intel RealSense D405",
    }
    rig = CameraRig(driver, cameras())
    rig.start()
    try:
        d435, d405 = usb.devices["111"], usb.devices["405"]
        assert d435.color.get_option(option.exposure) == 200.0
        assert d435.color.get_option(option.enable_auto_exposure) == 0.0
        assert d435.depth.get_option(option.visual_preset) == 4.0  # high density
        # D405: no RGB sensor; colour options set on the depth module.
        assert d405.depth.get_option(option.exposure) == 200.0
        assert d405.depth.get_option(option.gain) == 64.0
        assert d405.depth.get_option(option.white_balance) == 2800.0
        assert d405.depth.get_option(option.enable_auto_exposure) == 0.0
        front, wrist = rig.frames()
        assert wrist.depth.dtype == np.uint16
        assert int(front.depth[0, 0]) == 6000  # 1 mm units
        assert int(wrist.depth[0, 0]) == 600  # D405's 0.1 mm units -> mm
        assert front.color.shape == (120, 160, 3)
    finally:
        rig.stop()


def test_unplugged_camera_is_reported_by_serial_then_reconnected(usb) -> None:
    rig = CameraRig(RealSenseDriver(), cameras())
    rig.start()
    try:
        assert len(rig.frames()) == 2
        usb.unplug("405")
        deadline = time.monotonic() + 3.0
        with pytest.raises(StaleCameraError, match=r"camera wrist \(serial 405\)"):
            while time.monotonic() < deadline:
                rig.frames()  # keeps working until the wrist frame is too old
                time.sleep(0.02)
        assert rig.captures[0].frame_age_s() < 0.25  # the other camera is fine
        time.sleep(2.5)
        usb.plug("405")
        assert wait_for(lambda: rig.captures[1].reconnects >= 1, 10.0)
        assert wait_for(lambda: rig.captures[1].frame_age_s() < 0.2, 5.0)
        assert len(rig.frames()) == 2
        assert usb.starts["405"] >= 2
        assert rig.captures[1].stats().reconnects >= 1
    finally:
        rig.stop()
