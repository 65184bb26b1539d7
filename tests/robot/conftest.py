"""Fake ALOHA hardware for the robot bridge tests (fakes at the driver boundary only)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from gendp_robot.arms.rig import ArmRig
from gendp_robot.config import RobotConfig, fake_config
from gendp_robot.hardware import Hardware, fake_hardware


@pytest.fixture
def fake_cfg() -> RobotConfig:
    cfg = fake_config(num_cameras=2, num_arms=2)
    for c in cfg.cameras:  # small frames keep the tests light on a shared machine
        c.width, c.height = 160, 120
    return cfg


@pytest.fixture
def fake_hw(fake_cfg: RobotConfig) -> Hardware:
    return fake_hardware(fake_cfg)


@pytest.fixture
def rig(fake_hw: Hardware) -> Iterator[ArmRig]:
    r = fake_hw.arms()
    r.connect()
    yield r
    r.close()
