"""Build the cameras and arms of a :class:`RobotConfig`, on real drivers or on the fakes.

The fakes replace exactly two things: the RealSense driver and the Dynamixel serial line.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import dynamixel_sdk as dxl
import numpy as np

from gendp_robot.arms import control_table as ct
from gendp_robot.arms.arm import LeaderArm, PuppetArm
from gendp_robot.arms.bus import DynamixelBus, PortFactory
from gendp_robot.arms.rig import ArmRig
from gendp_robot.calibration import Calibration, default_arm_bases
from gendp_robot.cameras.capture import CameraRig
from gendp_robot.cameras.driver import CameraDriver
from gendp_robot.config import RobotConfig
from gendp_robot.fake.dynamixel import FakeDynamixelNetwork, vx300s_chain
from gendp_robot.fake.realsense import FakeRealSense

log = logging.getLogger(__name__)

# A ready pose for the fake arms: above the table, gripper half open.
FAKE_START_RAD = np.array([0.0, -0.6, 0.6, 0.0, 0.5, 0.0])


@dataclass
class Hardware:
    config: RobotConfig
    camera_driver: CameraDriver
    port_factory: PortFactory
    calibration: Calibration | None
    fake_network: FakeDynamixelNetwork | None = None
    fake_cameras: FakeRealSense | None = None
    _rig: ArmRig | None = field(default=None, repr=False)

    def cameras(self) -> CameraRig:
        poses = self.calibration.camera_poses() if self.calibration else None
        return CameraRig(self.camera_driver, self.config.cameras, poses)

    def arms(self) -> ArmRig:
        """Puppets and leaders (not yet connected)."""
        puppets, leaders = [], []
        for a in self.config.arms:
            bus = DynamixelBus(a.puppet.port, a.puppet.baudrate, self.port_factory)
            puppets.append(
                PuppetArm(a.name, bus, a.puppet, a.puppet_gripper, a.gripper_goal_current_units)
            )
            if a.leader is not None:
                lbus = DynamixelBus(a.leader.port, a.leader.baudrate, self.port_factory)
                leaders.append(LeaderArm(a.name, lbus, a.leader, a.leader_gripper))
        return ArmRig(puppets, leaders)

    def T_world_base(self) -> np.ndarray:
        """(A, 4, 4) arm bases from the calibration, else the default ALOHA placement."""
        names = [a.name for a in self.config.arms]
        if self.calibration is not None and self.calibration.arm_bases:
            return self.calibration.T_world_base(names)
        log.warning("no calibrated arm bases: using the default ALOHA placement")
        bases = default_arm_bases(names)
        return np.stack([bases[n] for n in names])


def load_calibration(config: RobotConfig) -> Calibration | None:
    path = config.calibration_file
    if path is None:
        return None
    if not Path(path).exists():
        log.warning("calibration file %s does not exist (run gendp-robot calibrate)", path)
        return None
    return Calibration.load(path)


def real_hardware(config: RobotConfig) -> Hardware:
    from gendp_robot.cameras.realsense import RealSenseDriver

    return Hardware(config, RealSenseDriver(), dxl.PortHandler, load_calibration(config))


def fake_network_for(config: RobotConfig, **chain_kw: float) -> FakeDynamixelNetwork:
    """One fake chain per configured port (shadows included, servos mounted for the
    configured drive modes); puppets and leaders start at ``FAKE_START_RAD``.
    ``chain_kw`` goes to every :class:`FakeChain` (latency timer, drops)."""
    net = FakeDynamixelNetwork()
    for a in config.arms:
        for chain, gripper, leader in (
            (a.puppet, a.puppet_gripper, False),
            (a.leader, a.leader_gripper, True),
        ):
            if chain is None:
                continue
            rad = np.append(
                FAKE_START_RAD, gripper.closed_rad + 0.5 * (gripper.open_rad - gripper.closed_rad)
            )
            net.add_chain(chain.port, fake_chain_servos(chain, rad, leader), **chain_kw)
    return net


def fake_chain_servos(chain, rad: np.ndarray, leader: bool) -> list:
    """The fake servos of one configured chain resting at joint angles ``rad`` (6 joints +
    gripper, the chain's own convention: offsets, signs and homing offsets undone), its
    shadows mounted for the configured drive modes."""
    servo_rad = (np.asarray(rad, float) - np.asarray(chain.offsets_rad)) / np.asarray(chain.signs)
    ticks = (ct.rad_to_ticks(servo_rad) - np.asarray(chain.homing_offsets)).astype(float)
    return vx300s_chain(
        chain.ids,
        ticks.tolist(),
        leader=leader,
        shadows=chain.shadows,
        drive_modes=chain.drive_modes,
        shadow_drive_modes=chain.shadow_drive_modes,
    )


def fake_hardware(
    config: RobotConfig,
    replay: Path | None = None,
    replay_episode: int = 0,
    calibration: Calibration | None = None,
    bus: dict | None = None,
) -> Hardware:
    """``bus``: settings of every fake chain (``latency_timer_ms``, ``drop_probability``)."""
    net = fake_network_for(config, **(bus or {}))
    cams = FakeRealSense(
        [c.serial for c in config.cameras], replay=replay, replay_episode=replay_episode
    )
    return Hardware(
        config,
        cams,
        net.port_factory,
        calibration if calibration is not None else load_calibration(config),
        fake_network=net,
        fake_cameras=cams,
    )
