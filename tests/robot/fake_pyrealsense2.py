"""A stand-in for the ``pyrealsense2`` module, at the level of the objects that
``gendp_robot.cameras.realsense`` calls: context / devices / sensors and their options,
pipeline + config, frameset, align, frames and stream profiles.

``FakeRealSenseUSB`` is the bus: the devices plugged in (``unplug`` / ``plug`` a serial).
A D405 has only a depth sensor (``first_color_sensor`` raises, as librealsense does);
its colour options live there. ``wait_for_frames`` raises ``RuntimeError`` like
librealsense when no frame arrives in time (e.g. the device was unplugged).
"""

from __future__ import annotations

import enum
import threading
import time
import types

import numpy as np


class stream(enum.Enum):  # noqa: N801 - pyrealsense2 names
    color = 2
    depth = 1


class format(enum.Enum):  # noqa: N801, A001
    rgb8 = 5
    z16 = 1


class option(enum.Enum):  # noqa: N801
    enable_auto_exposure = 10
    enable_auto_white_balance = 11
    exposure = 3
    gain = 4
    white_balance = 9
    visual_preset = 27
    global_time_enabled = 71


class camera_info(enum.Enum):  # noqa: N801
    name = 0
    serial_number = 1
    firmware_version = 2
    usb_type_descriptor = 3


COLOR_OPTIONS = {
    option.enable_auto_exposure: 1.0,
    option.enable_auto_white_balance: 1.0,
    option.exposure: 156.0,
    option.gain: 64.0,
    option.white_balance: 4600.0,
    option.global_time_enabled: 1.0,
}
DEPTH_OPTIONS = {option.visual_preset: 0.0, option.global_time_enabled: 1.0}


class Sensor:
    def __init__(self, options: dict, depth_scale: float | None = None) -> None:
        self.options = dict(options)
        self.depth_scale = depth_scale
        self.writes: list[tuple[option, float]] = []

    def supports(self, opt) -> bool:
        return opt in self.options

    def set_option(self, opt, value) -> None:
        if opt not in self.options:
            raise RuntimeError(f"option {opt} not supported by this sensor")
        self.options[opt] = float(value)
        self.writes.append((opt, float(value)))

    def get_option(self, opt) -> float:
        if opt not in self.options:
            raise RuntimeError(f"option {opt} not supported by this sensor")
        return self.options[opt]

    def get_depth_scale(self) -> float:
        return self.depth_scale


class Device:
    def __init__(self, serial: str, model: str, width: int = 160, height: int = 120) -> None:
        self.serial, self.model = serial, model
        self.width, self.height = width, height
        d405 = "D405" in model
        depth_options = dict(DEPTH_OPTIONS)
        if d405:  # one module: colour options on the depth sensor, no visual preset
            depth_options = {**COLOR_OPTIONS}
        self.depth = Sensor(depth_options, depth_scale=0.0001 if d405 else 0.001)
        self.color = None if d405 else Sensor(COLOR_OPTIONS)
        self.info = {
            camera_info.name: f"Intel RealSense {model}",
            camera_info.serial_number: serial,
            camera_info.firmware_version: "5.16.0.1",
            camera_info.usb_type_descriptor: "3.2",
        }

    def supports(self, key) -> bool:
        return key in self.info

    def get_info(self, key) -> str:
        return self.info[key]

    def first_depth_sensor(self) -> Sensor:
        return self.depth

    def first_color_sensor(self) -> Sensor:
        if self.color is None:
            raise RuntimeError("No color sensor found on this device")
        return self.color


class FakeRealSenseUSB:
    def __init__(self, devices: list[Device], fps: float = 30.0) -> None:
        self.devices = {d.serial: d for d in devices}
        self.plugged = set(self.devices)
        self.fps = fps
        self.starts: dict[str, int] = {s: 0 for s in self.devices}
        self.lock = threading.Lock()

    def unplug(self, serial: str) -> None:
        with self.lock:
            self.plugged.discard(serial)

    def plug(self, serial: str) -> None:
        with self.lock:
            self.plugged.add(serial)

    def module(self) -> types.ModuleType:
        """A ``pyrealsense2``-shaped module bound to this bus."""
        usb = self
        m = types.ModuleType("pyrealsense2")
        m.stream, m.format, m.option, m.camera_info = stream, format, option, camera_info

        class context:  # noqa: N801
            def query_devices(self):
                return [usb.devices[s] for s in sorted(usb.plugged)]

        class config:  # noqa: N801
            def __init__(self) -> None:
                self.serial = None
                self.streams = {}

            def enable_device(self, serial: str) -> None:
                self.serial = serial

            def enable_stream(self, st, width, height, fmt, fps) -> None:
                self.streams[st] = (width, height, fmt, fps)

        class Intr:
            def __init__(self, w: int, h: int) -> None:
                self.width, self.height = w, h
                self.fx = self.fy = 605.0 * w / 640
                self.ppx, self.ppy = w / 2 - 0.5, h / 2 - 0.5
                self.coeffs = [0.0] * 5

        class VideoProfile:
            def __init__(self, w: int, h: int) -> None:
                self.w, self.h = w, h

            def as_video_stream_profile(self):
                return self

            def get_intrinsics(self):
                return Intr(self.w, self.h)

        class Profile:
            def __init__(self, dev: Device, cfg: config) -> None:
                self.dev, self.cfg = dev, cfg

            def get_device(self) -> Device:
                return self.dev

            def get_stream(self, st):
                w, h, _, _ = self.cfg.streams[st]
                return VideoProfile(w, h)

        class Frame:
            def __init__(self, data, t_ms: float, number: int) -> None:
                self.data, self.t_ms, self.number = data, t_ms, number

            def get_data(self):
                return self.data

            def get_timestamp(self) -> float:
                return self.t_ms

            def get_frame_timestamp_domain(self) -> int:
                return 0  # hardware clock

            def get_frame_number(self) -> int:
                return self.number

        class Frameset:
            def __init__(self, color: Frame, depth: Frame) -> None:
                self.color, self.depth = color, depth
                self.aligned = False

            def get_color_frame(self) -> Frame:
                return self.color

            def get_depth_frame(self) -> Frame:
                return self.depth

        class align:  # noqa: N801
            def __init__(self, to) -> None:
                self.to = to

            def process(self, frames: Frameset) -> Frameset:
                frames.aligned = True
                return frames

        class pipeline:  # noqa: N801
            def __init__(self) -> None:
                self.dev: Device | None = None
                self.number = 0
                self.boot_ms = 1e6

            def start(self, cfg: config) -> Profile:
                with usb.lock:
                    if cfg.serial not in usb.plugged:
                        raise RuntimeError(f"No device connected (serial {cfg.serial})")
                    usb.starts[cfg.serial] += 1
                self.dev = usb.devices[cfg.serial]
                self.t0 = time.monotonic()
                return Profile(self.dev, cfg)

            def stop(self) -> None:
                if self.dev is None:
                    raise RuntimeError("stop() cannot be called before start()")
                self.dev = None

            def wait_for_frames(self, timeout_ms: int = 5000) -> Frameset:
                if self.dev is None:
                    raise RuntimeError("wait_for_frames cannot be called before start()")
                dev = self.dev
                deadline = time.monotonic() + timeout_ms / 1000
                next_t = self.t0 + (self.number + 1) / usb.fps
                while True:
                    with usb.lock:
                        plugged = dev.serial in usb.plugged
                    now = time.monotonic()
                    if plugged and now >= next_t:
                        break
                    if now >= deadline:
                        raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
                    time.sleep(min(0.005, max(next_t - now, 0.001)))
                self.number = int((time.monotonic() - self.t0) * usb.fps)
                t_ms = self.boot_ms + (time.monotonic() - self.t0) * 1000
                color = np.full((dev.height, dev.width, 3), self.number % 255, np.uint8)
                depth = np.full((dev.height, dev.width), 6000, np.uint16)  # in device units
                return Frameset(Frame(color, t_ms, self.number), Frame(depth, t_ms, self.number))

        m.context, m.config, m.align, m.pipeline = context, config, align, pipeline
        return m
