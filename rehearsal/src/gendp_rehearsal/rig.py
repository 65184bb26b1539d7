"""The simulated ALOHA as ``gendp-robot`` sees it: a robot config, a calibration file and a
:class:`gendp_robot.hardware.Hardware` whose drivers are backed by a :class:`SimWorld`.

The rig has its own truth, which the bridge's configuration only describes: the camera
poses and intrinsics of the workcell, the arm bases, and the gripper limits of its
servos. The leaders' true gripper limits differ a little from the preset
(``LEADER_GRIPPER_ERROR_RAD``), as a real rig's do, so ``calibrate-grippers`` has
something to measure.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal

import numpy as np
from gendp_robot.calibration import Calibration, CameraExtrinsics
from gendp_robot.config import (
    GRIPPER_PRESETS,
    ArmConfig,
    CameraConfig,
    ControlConfig,
    GripperMapping,
    RobotConfig,
    SafetyConfig,
    ServoChain,
)
from gendp_robot.hardware import Hardware
from gendp_sim.scene import ARM_NAMES

from gendp_rehearsal.cameras import SimRealSense
from gendp_rehearsal.servos import sim_network_for
from gendp_rehearsal.world import SimWorld

WORKSPACE_FLOOR_M = 0.005
"""The rig's workspace box floor (world z, the table top is 0)."""

LEADER_GRIPPER_ERROR_RAD = (0.05, -0.03)
"""(open, closed): the rig's leader grippers against the preset's published limits."""


def sim_serial(i: int) -> str:
    return f"SIM{i:09d}"


def true_gripper_limits(
    preset: str, names: list[str]
) -> dict[str, tuple[GripperMapping, GripperMapping]]:
    """Arm name -> (puppet, leader) true gripper limits of the simulated rig."""
    p = GRIPPER_PRESETS[preset]
    puppet = GripperMapping(open_rad=p["puppet_open_rad"], closed_rad=p["puppet_closed_rad"])
    leader = GripperMapping(
        open_rad=p["leader_open_rad"] + LEADER_GRIPPER_ERROR_RAD[0],
        closed_rad=p["leader_closed_rad"] + LEADER_GRIPPER_ERROR_RAD[1],
    )
    return {n: (puppet, leader) for n in names}


class SimRig:
    """A :class:`SimWorld` behind ``gendp-robot``'s driver boundary.

    ``preset``: the ALOHA version the rig is built as (its true gripper limits);
    ``bus``: settings of every chain (``latency_timer_ms``, ``drop_probability``).
    """

    def __init__(
        self,
        world: SimWorld,
        preset: Literal["aloha1", "aloha2"] = "aloha1",
        bus: dict | None = None,
    ) -> None:
        self.world = world
        self.preset = preset
        self.arm_names = list(ARM_NAMES[: len(world.arms)])
        self.true_grippers = true_gripper_limits(preset, self.arm_names)
        self.bus = dict(bus or {"latency_timer_ms": 1.0})
        self.last: Hardware | None = None

    # ------------------------------------------------------------ files
    def config(
        self, fps: int = 30, robot_id: str = "aloha-sim", leaders: bool = True
    ) -> RobotConfig:
        """The robot config of this rig (as the lab would write it, before calibration)."""
        w, h = self.world.env.width, self.world.env.height
        return RobotConfig(
            robot_id=robot_id,
            preset=self.preset,
            cameras=[
                CameraConfig(
                    name=n,
                    serial=sim_serial(i),
                    width=w,
                    height=h,
                    fps=fps,
                    # a frame period and a half of slack at a low rehearsal frame rate
                    max_frame_age_s=max(0.25, 2.5 / fps),
                )
                for i, n in enumerate(self.world.camera_names)
            ],
            arms=[
                ArmConfig(
                    name=n,
                    puppet=ServoChain(port=f"sim://puppet_{n}"),
                    leader=ServoChain(port=f"sim://leader_{n}") if leaders else None,
                )
                for n in self.arm_names
            ],
            # episodes at the sim's control rate (25 Hz from the 50 Hz loop), as collect's
            control=ControlConfig(record_every=2),
            # the box's floor 5 mm above the table: the pads' middle (the end effector) is
            # 27 mm up when the expert grasps the 1 cm pencil, and the default clearance
            # (20 mm, for a table whose height is known to a centimetre) refused the chunks
            # of policies that reach a centimetre lower; here the table is where
            # calibration.yaml says it is
            safety=SafetyConfig(workspace_min_m=(-0.8, -1.0, WORKSPACE_FLOOR_M)),
        )

    def calibration(self) -> Calibration:
        """The true camera poses, intrinsics and arm bases (world = table frame): what a
        perfect ``calibrate --touch-points`` would write."""
        cal = Calibration(created=time.strftime("%Y-%m-%dT%H:%M:%S") + " (sim truth)")
        for i, name in enumerate(self.world.camera_names):
            K, T = self.world.camera_truth(i)
            cal.cameras[name] = CameraExtrinsics(
                serial=sim_serial(i),
                K=K.tolist(),
                dist=[0.0] * 5,
                T_world_camera=T.tolist(),
                reprojection_rms_px=0.0,
                corners=0,
            )
        bases = self.world.arm_bases()
        cal.arm_bases = {n: bases[i].tolist() for i, n in enumerate(self.arm_names)}
        return cal

    def write_files(
        self, workdir: Path, fps: int = 30, leaders: bool = True, overwrite: bool = False
    ) -> Path:
        """robot.yaml (calibration.yaml beside it, episodes in ``episodes.zarr``); its path.
        An existing robot.yaml is kept (it may hold calibrated grippers) unless ``overwrite``."""
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        if (workdir / "robot.yaml").exists() and not overwrite:
            return workdir / "robot.yaml"
        self.calibration().save(workdir / "calibration.yaml")
        cfg = self.config(fps=fps, leaders=leaders)
        cfg.calibration_file = Path("calibration.yaml")
        cfg.episode_store = workdir / "episodes.zarr"
        cfg.dump(workdir / "robot.yaml")
        return workdir / "robot.yaml"

    # ------------------------------------------------------------ drivers
    def hardware(self, config: RobotConfig, calibration: Calibration | None = None) -> Hardware:
        """``gendp-robot``'s hardware for ``config`` on this rig (drivers backed by the world).

        The calibration is the config's file when it exists, else the rig's truth."""
        from gendp_robot.hardware import load_calibration

        net = sim_network_for(config, self.world, self.true_grippers, **self.bus)
        cams = SimRealSense(self.world, [sim_serial(i) for i in range(len(self.world.specs))])
        cal = calibration or load_calibration(config) or self.calibration()
        self.last = Hardware(
            config, cams, net.port_factory, cal, fake_network=net, fake_cameras=cams
        )
        return self.last

    def puppet_gripper_stops(self, arm: str) -> GripperMapping:
        """The puppet gripper servo's angles (rad) at the simulated fingers' mechanical stops
        (their joint limits): what ``calibrate-grippers`` measures on this rig. The stops lie
        inside the nominal opening 0..1 (``vx300s.FINGER_JOINT_LIMITS``), so the measured
        range is a little narrower than the true servo mapping's."""
        from gendp_protocols.robot import vx300s

        g = self.true_grippers[arm][0]
        span = vx300s.FINGER_OPEN_M - vx300s.FINGER_CLOSED_M
        lo, hi = ((x - vx300s.FINGER_CLOSED_M) / span for x in vx300s.FINGER_JOINT_LIMITS)
        rad = lambda x: g.closed_rad + x * (g.open_rad - g.closed_rad)  # noqa: E731
        return GripperMapping(open_rad=rad(hi), closed_rad=rad(lo))

    def puppet_servos(self, hw: Hardware | None = None) -> dict[str, list]:
        """Arm name -> its puppet's primary servos (the simulated joints' servos)."""
        hw = hw or self.last
        out = {}
        for a in hw.config.arms:
            chain = hw.fake_network.chains[a.puppet.port]
            out[a.name] = [chain.servos[i] for i in a.puppet.ids]
        return out

    def sim_joints(self) -> np.ndarray:
        """(A, 7) the simulated arms' measured joints and gripper openings."""
        return np.stack([self.world.joint_state(i) for i in range(len(self.world.arms))])
