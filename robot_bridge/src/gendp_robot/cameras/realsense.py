"""pyrealsense2 implementation of the camera driver (the only module that imports it)."""

from __future__ import annotations

import numpy as np

from gendp_robot import clock
from gendp_robot.cameras.driver import DeviceInfo, Intrinsics, RawFrames
from gendp_robot.config import CameraConfig

_PRESETS = {"default": 1, "high_accuracy": 3, "high_density": 4, "medium_density": 5}
_DOMAINS = {0: "hardware_clock", 1: "system_time", 2: "global_time"}


def _rs():  # imported lazily so the fakes work where librealsense cannot load
    import pyrealsense2 as rs

    return rs


class RealSenseDevice:
    def __init__(self, config: CameraConfig) -> None:
        rs = _rs()
        self.serial = config.serial
        self.config = config
        self._pipeline = rs.pipeline()
        self._rs_config = rs.config()
        self._rs_config.enable_device(config.serial)
        self._rs_config.enable_stream(
            rs.stream.color, config.width, config.height, rs.format.rgb8, config.fps
        )
        self._rs_config.enable_stream(
            rs.stream.depth, config.width, config.height, rs.format.z16, config.fps
        )
        self._align = rs.align(rs.stream.color)
        self._profile = None
        self._depth_scale = 0.001

    def start(self) -> None:
        self._profile = self._pipeline.start(self._rs_config)
        depth_sensor = self._profile.get_device().first_depth_sensor()
        self._depth_scale = float(depth_sensor.get_depth_scale())

    def _sensors(self):
        """(colour options sensor, depth sensor, rs). A D405 has no separate RGB sensor:
        its colour options (exposure, gain, white balance) live on the depth module."""
        rs = _rs()
        dev = self._profile.get_device()
        depth = dev.first_depth_sensor()
        name = dev.get_info(rs.camera_info.name) if dev.supports(rs.camera_info.name) else ""
        if "D405" in name:
            return depth, depth, rs
        try:
            color = dev.first_color_sensor()
        except RuntimeError:
            color = depth  # no colour sensor on this model
        return color, depth, rs

    def apply_settings(self, config: CameraConfig) -> dict[str, float | str]:
        color, depth, rs = self._sensors()
        for sensor in {id(color): color, id(depth): depth}.values():
            # Our own offset estimate maps the raw hardware clock to the host clock.
            if sensor.supports(rs.option.global_time_enabled):
                sensor.set_option(rs.option.global_time_enabled, 0)
        color.set_option(rs.option.enable_auto_exposure, 0)
        if color.supports(rs.option.enable_auto_white_balance):
            color.set_option(rs.option.enable_auto_white_balance, 0)
        color.set_option(rs.option.exposure, config.color.exposure)
        color.set_option(rs.option.gain, config.color.gain)
        has_wb = color.supports(rs.option.white_balance)
        if has_wb:
            color.set_option(rs.option.white_balance, config.color.white_balance)
        preset = -1
        if depth.supports(rs.option.visual_preset):
            depth.set_option(rs.option.visual_preset, _PRESETS[config.depth.visual_preset])
            preset = int(depth.get_option(rs.option.visual_preset))
        return {
            "color.exposure": color.get_option(rs.option.exposure),
            "color.gain": color.get_option(rs.option.gain),
            "color.white_balance": (
                color.get_option(rs.option.white_balance) if has_wb else "unsupported"
            ),
            "color.auto_exposure": color.get_option(rs.option.enable_auto_exposure),
            "depth.visual_preset": {v: k for k, v in _PRESETS.items()}.get(preset, str(preset)),
            "depth.scale_m": self._depth_scale,
        }

    def intrinsics(self) -> Intrinsics:
        rs = _rs()
        vp = self._profile.get_stream(rs.stream.color).as_video_stream_profile()
        i = vp.get_intrinsics()
        K = np.array([[i.fx, 0, i.ppx], [0, i.fy, i.ppy], [0, 0, 1]], dtype=np.float64)
        return Intrinsics(
            K=K, dist=np.asarray(i.coeffs, dtype=np.float64), width=i.width, height=i.height
        )

    def wait_frames(self, timeout_s: float) -> RawFrames:
        try:
            frames = self._pipeline.wait_for_frames(int(timeout_s * 1000))
        except RuntimeError as e:
            raise TimeoutError(f"camera {self.serial}: no frames in {timeout_s} s ({e})") from e
        received = clock.time_ns()
        frames = self._align.process(frames)
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        depth_raw = np.asanyarray(depth.get_data())
        if abs(self._depth_scale - 0.001) > 1e-9:
            depth_mm = np.clip(depth_raw * (self._depth_scale * 1000.0), 0, 65535).astype(np.uint16)
        else:
            depth_mm = depth_raw.copy()
        return RawFrames(
            color=np.asanyarray(color.get_data()).copy(),
            depth=depth_mm,
            timestamp_ms=float(color.get_timestamp()),
            domain=_DOMAINS.get(int(color.get_frame_timestamp_domain()), "hardware_clock"),
            frame_number=int(color.get_frame_number()),
            host_receive_ns=received,
        )

    def stop(self) -> None:
        if self._profile is not None:
            self._pipeline.stop()
            self._profile = None


class RealSenseDriver:
    def devices(self) -> list[DeviceInfo]:
        rs = _rs()
        out = []
        for dev in rs.context().query_devices():

            def info(key, dev=dev):
                return dev.get_info(key) if dev.supports(key) else ""

            out.append(
                DeviceInfo(
                    serial=info(rs.camera_info.serial_number),
                    name=info(rs.camera_info.name),
                    firmware=info(rs.camera_info.firmware_version),
                    usb=info(rs.camera_info.usb_type_descriptor),
                )
            )
        return out

    def open(self, config: CameraConfig) -> RealSenseDevice:
        serials = [d.serial for d in self.devices()]
        if config.serial not in serials:
            raise LookupError(
                f"camera {config.name}: serial {config.serial} not connected (found {serials})"
            )
        return RealSenseDevice(config)
