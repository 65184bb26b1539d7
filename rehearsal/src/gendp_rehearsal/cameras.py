"""RealSense-shaped cameras backed by the workcell's renders.

The fake driver of :mod:`gendp_robot.fake.realsense` is reused: serials, device list,
sensor options read back, an own hardware clock per device (boot offset, drift), frames
at the configured rate with exposure jitter and USB latency, a frame queue of one (a
consumer that falls behind gets the newest frame), unplug by ``device.unplugged``. What
changes: each frame is a SAPIEN render of the simulated scene as it was at the frame's
exposure instant (the world keeps the last second of states; the render process poses
its copy from the one of that instant), and the intrinsics are the simulated camera's.
"""

from __future__ import annotations

import numpy as np
from gendp_robot.cameras.driver import DeviceInfo, Intrinsics
from gendp_robot.config import CameraConfig
from gendp_robot.fake.realsense import FakeRealSense, FakeRealSenseDevice

from gendp_rehearsal.world import SimWorld


class SimCameraScene:
    """The scene of one fake device: ``render(t_s)`` renders the world's camera as the scene
    was at that exposure instant (``t_s`` after the device started streaming)."""

    def __init__(self, world: SimWorld, camera: int) -> None:
        self.world, self.camera = world, camera
        self.device: FakeRealSenseDevice | None = None

    def render(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        t0 = None if self.device is None else self.device._t0_ns
        at = None if t0 is None else t0 + round(t_s * 1e9)
        return self.world.render(self.camera, at_ns=at)


class SimRealSenseDevice(FakeRealSenseDevice):
    """A fake device whose frames and intrinsics are the simulated camera's."""

    def __init__(self, config: CameraConfig, world: SimWorld, camera: int, seed: int, **kw):
        scene = SimCameraScene(world, camera)
        super().__init__(config, scene, seed, **kw)
        scene.device = self
        self.world, self.camera = world, camera

    def intrinsics(self) -> Intrinsics:
        K, _ = self.world.camera_truth(self.camera)
        return Intrinsics(K=K, width=self.config.width, height=self.config.height)


class SimRealSense(FakeRealSense):
    """Driver with one device per simulated camera; ``serials[i]`` is camera ``i`` of the
    world (in the world's camera order)."""

    def __init__(self, world: SimWorld, serials: list[str], **device_kw: float) -> None:
        if len(serials) > len(world.specs):
            raise ValueError(
                f"{len(serials)} camera serials for {len(world.specs)} simulated cameras"
            )
        super().__init__(serials, **device_kw)
        self.world = world

    def devices(self) -> list[DeviceInfo]:
        return [
            DeviceInfo(serial=s, name="Intel RealSense D415 (SAPIEN)", firmware="5.16.0.1")
            for s in self.serials
        ]

    def open(self, config: CameraConfig) -> SimRealSenseDevice:
        if config.serial not in self.serials:
            raise LookupError(
                f"camera {config.name}: serial {config.serial} not connected (found {self.serials})"
            )
        index = self.serials.index(config.serial)
        w, h = self.world.env.width, self.world.env.height
        if (config.width, config.height) != (w, h):
            raise ValueError(
                f"camera {config.name}: configured {config.width}x{config.height}, the "
                f"simulated cameras render {w}x{h}"
            )
        dev = SimRealSenseDevice(config, self.world, index, index, **self.device_kw)
        self.opened[config.serial] = dev
        return dev
