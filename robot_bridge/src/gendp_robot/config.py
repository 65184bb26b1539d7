"""Robot PC configuration: cameras by serial, arms by port and servo ids, control and safety.

Loaded from one YAML (or JSON) file, validated by pydantic so a wrong setting is named:

.. code-block:: yaml

    robot_id: aloha-1
    cameras:
      - {name: cam_left, serial: "123622270136"}
    arms:
      - {name: left, puppet_port: /dev/ttyDXL_puppet_left, leader_port: /dev/ttyDXL_master_left}
    calibration_file: calibration.yaml
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from gendp_client.session import SessionConfig
from gendp_protocols.robot.vx300s import GRIPPER_CLOSED_RAD, GRIPPER_OPEN_RAD
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

# ACT / ALOHA constants (act/constants.py); the puppet's come from the shared vx300s module.
PUPPET_GRIPPER_JOINT_OPEN = GRIPPER_OPEN_RAD
PUPPET_GRIPPER_JOINT_CLOSE = GRIPPER_CLOSED_RAD
LEADER_GRIPPER_JOINT_OPEN = -0.8
LEADER_GRIPPER_JOINT_CLOSE = -1.65

# Interbotix servo ids of a ViperX 300s / WidowX 250 6DOF: waist, shoulder (shadow 3), elbow
# (shadow 5), forearm roll, wrist angle, wrist rotate, gripper. Shadows follow their primary
# through the servo's Secondary ID register, so only primaries are addressed.
INTERBOTIX_IDS = (1, 2, 4, 6, 7, 8, 9)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ColorSettings(_Strict):
    """RealSense colour sensor options (GenDP's values); auto exposure / white balance off."""

    exposure: float = 200.0
    gain: float = 64.0
    white_balance: float = 2800.0


class DepthSettings(_Strict):
    """RealSense depth sensor options."""

    visual_preset: Literal["default", "high_accuracy", "high_density", "medium_density"] = (
        "high_density"
    )


class CameraConfig(_Strict):
    name: str = Field(min_length=1)
    serial: str = Field(min_length=1)
    width: int = 640
    height: int = 480
    fps: int = 30
    color: ColorSettings = ColorSettings()
    depth: DepthSettings = DepthSettings()


class GripperMapping(_Strict):
    """Gripper servo angle (rad) at fully open and fully closed; normalized 1 = open, 0 = closed."""

    open_rad: float
    closed_rad: float

    @model_validator(mode="after")
    def _distinct(self) -> GripperMapping:
        if abs(self.open_rad - self.closed_rad) < 1e-3:
            raise ValueError("open_rad and closed_rad must differ")
        return self


class ServoChain(_Strict):
    """One Dynamixel chain (one U2D2 port): 7 servo ids, signs and offsets joint = sign*servo + offset."""

    port: str = Field(min_length=1)
    baudrate: int = 1_000_000
    ids: tuple[int, ...] = INTERBOTIX_IDS
    signs: tuple[float, ...] = (1.0,) * 7
    offsets_rad: tuple[float, ...] = (0.0,) * 7

    @model_validator(mode="after")
    def _seven(self) -> ServoChain:
        for name in ("ids", "signs", "offsets_rad"):
            if len(getattr(self, name)) != 7:
                raise ValueError(f"{name}: need 7 values (6 joints + gripper)")
        if len(set(self.ids)) != 7:
            raise ValueError(f"ids: duplicate servo ids {self.ids}")
        return self


class ArmConfig(_Strict):
    """One ALOHA side: a ViperX 300s puppet and (for teleoperation) a WidowX leader."""

    name: str = Field(min_length=1)
    puppet: ServoChain
    leader: ServoChain | None = None
    puppet_gripper: GripperMapping = GripperMapping(
        open_rad=PUPPET_GRIPPER_JOINT_OPEN, closed_rad=PUPPET_GRIPPER_JOINT_CLOSE
    )
    leader_gripper: GripperMapping = GripperMapping(
        open_rad=LEADER_GRIPPER_JOINT_OPEN, closed_rad=LEADER_GRIPPER_JOINT_CLOSE
    )
    gripper_current_limit_ma: float = 300.0


class SafetyConfig(_Strict):
    """Limits applied to every command before it reaches the servos."""

    max_joint_step_rad: float = Field(0.05, gt=0, description="per 50 Hz control step")
    max_gripper_step: float = Field(0.1, gt=0, description="normalized units per control step")
    max_ee_jump_m: float = Field(0.1, gt=0, description="GenDP safety gate")
    joint_limit_margin_rad: float = Field(0.02, ge=0)
    chunk_expiry_s: float = Field(1.0, gt=0)


class ControlConfig(_Strict):
    rate_hz: float = Field(50.0, gt=0)
    record_every: int = Field(5, ge=1, description="store one observation every N control steps")
    obs_interval_s: float = Field(0.1, gt=0)
    scheduler_mode: Literal["ensemble", "latest"] = "latest"


class RobotConfig(_Strict):
    robot_id: str = "aloha-1"
    cameras: list[CameraConfig] = Field(min_length=1)
    arms: list[ArmConfig] = Field(min_length=1)
    control: ControlConfig = ControlConfig()
    safety: SafetyConfig = SafetyConfig()
    zenoh: SessionConfig | None = Field(
        None, description="None: from GENDP_ZENOH_* environment variables"
    )
    calibration_file: Path | None = None
    episode_store: Path = Path("episodes")

    @field_validator("cameras")
    @classmethod
    def _unique_cameras(cls, v: list[CameraConfig]) -> list[CameraConfig]:
        for attr in ("name", "serial"):
            vals = [getattr(c, attr) for c in v]
            if len(set(vals)) != len(vals):
                raise ValueError(f"cameras: duplicate {attr} in {vals}")
        return v

    @property
    def joint_dim(self) -> int:
        """ALOHA layout: 7 per arm (6 joints + normalized gripper), arms in config order."""
        return 7 * len(self.arms)

    @classmethod
    def load(cls, path: str | Path) -> RobotConfig:
        path = Path(path)
        data = yaml.safe_load(path.read_text())
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping at the top level")
        cfg = cls.model_validate(data)
        if cfg.calibration_file is not None and not cfg.calibration_file.is_absolute():
            cfg.calibration_file = path.parent / cfg.calibration_file
        return cfg

    def dump(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False))


def fake_config(
    num_cameras: int = 2, num_arms: int = 2, robot_id: str = "aloha-fake"
) -> RobotConfig:
    """A configuration for the fake hardware (serials ``FAKE000...``, ports ``fake://...``)."""
    names = ["left", "right"] + [f"arm{i}" for i in range(2, num_arms)]
    return RobotConfig(
        robot_id=robot_id,
        cameras=[CameraConfig(name=f"cam{i}", serial=f"FAKE{i:08d}") for i in range(num_cameras)],
        arms=[
            ArmConfig(
                name=names[i],
                puppet=ServoChain(port=f"fake://puppet_{names[i]}"),
                leader=ServoChain(port=f"fake://leader_{names[i]}"),
            )
            for i in range(num_arms)
        ],
    )
