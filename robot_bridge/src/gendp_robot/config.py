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
from gendp_client.scheduling import ExecutionMode
from gendp_client.session import SessionConfig
from gendp_protocols.messages import ACTION_SPACES
from gendp_protocols.robot.vx300s import GRIPPER_CLOSED_RAD, GRIPPER_OPEN_RAD
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

# Gripper joint angles (rad) at fully open / fully closed and the follower gripper's goal
# current (Dynamixel units, ~2.69 mA each), per published ALOHA set-up. ALOHA 1: ACT's
# constants.py (the puppet's are the shared vx300s values); ALOHA 2: aloha/robot_utils.py.
# A rig whose grippers differ is measured with ``gendp-robot calibrate-grippers``.
GRIPPER_PRESETS: dict[str, dict[str, float]] = {
    "aloha1": {
        "puppet_open_rad": GRIPPER_OPEN_RAD,
        "puppet_closed_rad": GRIPPER_CLOSED_RAD,
        "leader_open_rad": 0.3083,
        "leader_closed_rad": -0.6842,
        "gripper_goal_current_units": 200,
    },
    "aloha2": {
        "puppet_open_rad": 1.6214,
        "puppet_closed_rad": 0.6197,
        "leader_open_rad": 0.8298,
        "leader_closed_rad": -0.0552,
        "gripper_goal_current_units": 300,
    },
}

# Interbotix servo ids of a ViperX 300s / WidowX 250 6DOF: waist, shoulder (shadow 3), elbow
# (shadow 5), forearm roll, wrist angle, wrist rotate, gripper. Shadows follow their primary
# through the servo's Secondary ID register, so only primaries are addressed in the loop.
INTERBOTIX_IDS = (1, 2, 4, 6, 7, 8, 9)
SHADOW_IDS = {3: 2, 5: 4}
"""shadow id -> the primary id it follows (its Secondary ID)."""
# Drive Mode (address 10) bit 0 = reverse direction, as Interbotix's aloha_vx300s.yaml /
# aloha_wx250s.yaml set them; bit 2 (time-based profile) is always cleared.
PUPPET_DRIVE_MODES = (0, 1, 1, 0, 1, 0, 0)
PUPPET_SHADOW_DRIVE_MODES = {3: 0, 5: 0}
LEADER_DRIVE_MODES = (0, 0, 0, 0, 1, 0, 0)
LEADER_SHADOW_DRIVE_MODES = {3: 1, 5: 1}
POSITION_P_GAIN = 800
"""ALOHA's standard arm position P gain (``set_standard_pid_gains``)."""

START_POSE_RAD = (0.0, -0.96, 1.16, 0.0, -0.3, 0.0)
"""ALOHA's START_ARM_POSE (6 joints): where teleoperation and the safe stop pass through."""
SLEEP_POSE_RAD = (0.0, -1.80, 1.55, 0.0, 0.8, 0.0)
"""Interbotix vx300s sleep pose: the arm folded on its rest, where torque may go off."""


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
    max_frame_age_s: float = Field(
        0.25, gt=0, description="older newest frame: no observation is sent (camera stalled)"
    )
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
    """One Dynamixel chain (one U2D2 port): 7 servo ids, signs and offsets joint = sign*servo + offset.

    ``drive_modes`` (7,) and ``shadow_drive_modes`` are written and read back on connect;
    None takes the Interbotix values for the chain's role (puppet or leader).
    """

    port: str = Field(min_length=1)
    baudrate: int = 1_000_000
    ids: tuple[int, ...] = INTERBOTIX_IDS
    signs: tuple[float, ...] = (1.0,) * 7
    offsets_rad: tuple[float, ...] = (0.0,) * 7
    shadows: dict[int, int] = Field(default_factory=lambda: dict(SHADOW_IDS))
    drive_modes: tuple[int, ...] | None = None
    shadow_drive_modes: dict[int, int] | None = None
    homing_offsets: tuple[int, ...] = (0,) * 7

    @model_validator(mode="after")
    def _seven(self) -> ServoChain:
        for name in ("ids", "signs", "offsets_rad", "homing_offsets"):
            if len(getattr(self, name)) != 7:
                raise ValueError(f"{name}: need 7 values (6 joints + gripper)")
        if self.drive_modes is not None and len(self.drive_modes) != 7:
            raise ValueError("drive_modes: need 7 values (6 joints + gripper)")
        if len(set(self.ids)) != 7:
            raise ValueError(f"ids: duplicate servo ids {self.ids}")
        for shadow, primary in self.shadows.items():
            if primary not in self.ids or shadow in self.ids:
                raise ValueError(
                    f"shadows: {shadow} -> {primary} must map a shadow id outside ids to one in ids"
                )
        return self

    def with_role_defaults(self, role: Literal["puppet", "leader"]) -> ServoChain:
        modes, shadow_modes = (
            (PUPPET_DRIVE_MODES, PUPPET_SHADOW_DRIVE_MODES)
            if role == "puppet"
            else (LEADER_DRIVE_MODES, LEADER_SHADOW_DRIVE_MODES)
        )
        update = {}
        if self.drive_modes is None:
            update["drive_modes"] = modes
        if self.shadow_drive_modes is None:
            update["shadow_drive_modes"] = {s: shadow_modes.get(s, 0) for s in self.shadows}
        return self.model_copy(update=update) if update else self


class ArmConfig(_Strict):
    """One ALOHA side: a ViperX 300s puppet and (for teleoperation) a WidowX leader.

    Gripper mappings and the gripper goal current default to the rig's ``preset``
    (``RobotConfig.preset``); ``gendp-robot calibrate-grippers`` writes measured ones.
    """

    name: str = Field(min_length=1)
    puppet: ServoChain
    leader: ServoChain | None = None
    puppet_gripper: GripperMapping | None = None
    leader_gripper: GripperMapping | None = None
    gripper_goal_current_units: int | None = Field(
        None, ge=1, le=1193, description="follower gripper Goal Current, ~2.69 mA per unit"
    )

    def with_preset(self, preset: str) -> ArmConfig:
        p = GRIPPER_PRESETS[preset]
        update: dict = {
            "puppet": self.puppet.with_role_defaults("puppet"),
            "leader": None if self.leader is None else self.leader.with_role_defaults("leader"),
        }
        if self.puppet_gripper is None:
            update["puppet_gripper"] = GripperMapping(
                open_rad=p["puppet_open_rad"], closed_rad=p["puppet_closed_rad"]
            )
        if self.leader_gripper is None:
            update["leader_gripper"] = GripperMapping(
                open_rad=p["leader_open_rad"], closed_rad=p["leader_closed_rad"]
            )
        if self.gripper_goal_current_units is None:
            update["gripper_goal_current_units"] = int(p["gripper_goal_current_units"])
        return self.model_copy(update=update)


class SafetyConfig(_Strict):
    """Limits applied to every command before it reaches the servos."""

    max_joint_step_rad: float = Field(0.05, gt=0, description="per 50 Hz control step")
    max_gripper_step: float = Field(0.1, gt=0, description="normalized units per control step")
    max_ee_jump_m: float = Field(0.1, gt=0, description="GenDP safety gate")
    joint_limit_margin_rad: float = Field(0.02, ge=0)
    chunk_expiry_s: float = Field(1.0, gt=0)
    workspace_min_m: tuple[float, float, float] = Field(
        (-0.8, -1.0, 0.02),
        description="world-frame box the end effector must stay in; z min = table + clearance",
    )
    workspace_max_m: tuple[float, float, float] = (0.8, 1.0, 0.8)
    stop_speed_rad_s: float = Field(
        0.8, gt=0, description="joint speed of the safe stop (start pose, then sleep pose)"
    )
    stop_rest_tolerance_rad: float = Field(0.05, gt=0, description="at rest: torque may go off")
    gripper_range_margin: float = Field(
        0.1, ge=0, description="recorded normalized grippers outside [-m, 1+m] are refused"
    )


class ControlConfig(_Strict):
    rate_hz: float = Field(50.0, gt=0)
    record_every: int = Field(5, ge=1, description="store one observation every N control steps")
    obs_interval_s: float = Field(
        0.1,
        gt=0,
        description="seconds between observations for a policy without a history "
        "(obs_horizon 1; at least the server's interval); a policy with a history gets its "
        "frames at the server's obs_interval_s, which it was trained on",
    )
    scheduler_mode: ExecutionMode = Field(
        "latest",
        description="how chunks are executed (gendp_client.scheduling.EXECUTION_MODES): latest "
        "(the newest chunk from its first step not yet past), ensemble (overlapping chunks "
        "averaged), rtc / inpaint (real-time chunking: every request carries the committed "
        "prefix, the actions the arms run until its chunk can arrive, and the server must "
        "serve that --prefix-mode; `gendp-robot run --execution` overrides it)",
    )
    execute_tail: bool = Field(
        True,
        description="when the next chunk is late, go on along the newest chunk's actions "
        "after the executed horizon (the rest of what the server sent) instead of holding "
        "still (gendp_client.ActionScheduler's tail); false: hold at the horizon",
    )
    requests: Literal["cadence", "every"] = Field(
        "cadence",
        description="when an observation asks for a chunk: cadence (gendp_client.ChunkRequests: "
        "the plan in hand half used or running out within the delay, one request in flight, "
        "the observation horizon's frames before it sent history_only, the rest not sent) or "
        "every observation (a server forward per frame)",
    )
    bus_read_retries: int = Field(1, ge=0, description="immediate retries of a failed read")
    max_consecutive_bus_errors: int = Field(
        10, ge=1, description="ticks in a row without a reading before the safe stop"
    )
    hardware_error_poll_every: int = Field(
        50, ge=1, description="read Hardware Error Status of every servo every N ticks"
    )
    teleop_start_pose: bool = Field(
        True, description="move to START_POSE_RAD and wait for a closed leader gripper first"
    )
    teleop_grip_to_start: float = Field(
        0.2, description="normalized leader gripper below this starts the teleoperation"
    )


class RobotConfig(_Strict):
    robot_id: str = "aloha-1"
    preset: Literal["aloha1", "aloha2"] = Field(
        "aloha1", description="published gripper limits and goal current of this ALOHA version"
    )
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

    @model_validator(mode="after")
    def _apply_preset(self) -> RobotConfig:
        self.arms = [a.with_preset(self.preset) for a in self.arms]
        return self

    @property
    def joint_dim(self) -> int:
        """ALOHA layout: 7 per arm (6 joints + normalized gripper), arms in config order."""
        return ACTION_SPACES["joint_pos"] * len(self.arms)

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
    num_cameras: int = 2,
    num_arms: int = 2,
    robot_id: str = "aloha-fake",
    preset: Literal["aloha1", "aloha2"] = "aloha1",
) -> RobotConfig:
    """A configuration for the fake hardware (serials ``FAKE000...``, ports ``fake://...``)."""
    names = ["left", "right"] + [f"arm{i}" for i in range(2, num_arms)]
    return RobotConfig(
        robot_id=robot_id,
        preset=preset,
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
