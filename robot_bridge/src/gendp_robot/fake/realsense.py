"""A fake RealSense driver: synthetic or replayed RGBD with realistic timestamps.

Each device has its own hardware clock (a boot offset and a drift in ppm against the
host), frames at ``fps`` with exposure jitter, and a USB latency (base + exponential tail)
between exposure and arrival on the host. Like librealsense with a frame queue of one, a
consumer that falls behind gets the newest frame and sees a gap in frame numbers.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from gendp_robot import clock
from gendp_robot.cameras.driver import DeviceInfo, Intrinsics, RawFrames
from gendp_robot.config import CameraConfig


def default_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """A D415-like colour intrinsic matrix at this size."""
    f = 605.0 * width / 640.0
    K = np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1]], dtype=np.float64)
    return Intrinsics(K=K, width=width, height=height)


class SyntheticScene:
    """A table plane with a box that slides back and forth; deterministic per camera seed.

    ``render(t_s) -> (color (H, W, 3) uint8, depth (H, W) uint16 mm)``.
    """

    def __init__(self, width: int, height: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.w, self.h = width, height
        yy, xx = np.mgrid[0:height, 0:width]
        base = np.stack([xx * 255 // width, yy * 255 // height, np.full_like(xx, 90)], -1)
        self.color = (base + rng.integers(0, 20, base.shape)).astype(np.uint8)
        self.depth = (800 + 0.3 * (yy - height / 2)).astype(np.uint16)
        self.noise = rng.integers(0, 4, (height, width)).astype(np.uint16)

    def render(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        color, depth = self.color.copy(), self.depth + self.noise
        cx = int((0.5 + 0.3 * np.sin(t_s)) * self.w)
        x0, x1 = max(cx - 40, 0), min(cx + 40, self.w)
        y0, y1 = self.h // 2 - 40, self.h // 2 + 40
        color[y0:y1, x0:x1] = (200, 40, 40)
        depth[y0:y1, x0:x1] = 700
        return color, depth


class BoardScene:
    """A ChArUco board seen from a fixed camera pose (for calibrating against the fake)."""

    def __init__(
        self, board_cfg, K: np.ndarray, T_board_camera: np.ndarray, width: int, height: int
    ):
        from gendp_robot.calibration import render_board_view

        self.color = render_board_view(board_cfg, K, T_board_camera, (height, width))
        self.depth = np.full((height, width), 600, dtype=np.uint16)

    def render(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        return self.color.copy(), self.depth.copy()


class ReplayScene:
    """Frames of one camera from an episode store, looped: (color, depth mm) by time."""

    def __init__(self, store_path: Path, camera: str, episode: int = 0, fps: float = 30.0) -> None:
        from gendp_protocols.episodes import EpisodeStore

        store = EpisodeStore(store_path)
        infos = {e.index: e for e in store.episodes()}
        if episode not in infos:
            raise LookupError(f"episode store {store_path}: no finished episode {episode}")
        self.frames = []
        for t in range(infos[episode].length):
            cam = store.read_observation(episode, t).camera(camera)
            depth = (
                cam.depth
                if cam.depth.dtype == np.uint16
                else (cam.depth_m() * 1000).astype(np.uint16)
            )
            self.frames.append((cam.color, depth))
        self.fps = fps

    def render(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        color, depth = self.frames[int(t_s * self.fps) % len(self.frames)]
        return color.copy(), depth.copy()


class FakeRealSenseDevice:
    def __init__(
        self,
        config: CameraConfig,
        scene: SyntheticScene | ReplayScene,
        seed: int,
        latency_ms: float = 8.0,
        latency_tail_ms: float = 3.0,
        drift_ppm: float = 30.0,
    ) -> None:
        self.serial = config.serial
        self.config = config
        self.scene = scene
        self._rng = np.random.default_rng(seed)
        self.latency_ms, self.latency_tail_ms = latency_ms, latency_tail_ms
        self.drift = drift_ppm * 1e-6
        self.boot_offset_ms = float(self._rng.uniform(1e5, 1e7))
        self.options: dict[str, float | str] = {
            "color.exposure": 156.0,
            "color.gain": 64.0,
            "color.white_balance": 4600.0,
            "color.auto_exposure": 1.0,
            "depth.visual_preset": "default",
            "depth.scale_m": 0.001,
        }
        self.true_capture_ns: OrderedDict[int, int] = OrderedDict()
        self._t0_ns: int | None = None
        self._next = 0
        self._streaming = threading.Event()
        self.unplugged = False  # fault injection: no frames, start() fails

    def start(self) -> None:
        if self.unplugged:
            raise RuntimeError(f"camera {self.serial}: no device connected")
        self._t0_ns = clock.time_ns()
        self._next = 0
        self._streaming.set()

    def apply_settings(self, config: CameraConfig) -> dict[str, float | str]:
        self.options.update(
            {
                "color.exposure": float(config.color.exposure),
                "color.gain": float(config.color.gain),
                "color.white_balance": float(config.color.white_balance),
                "color.auto_exposure": 0.0,
                "depth.visual_preset": config.depth.visual_preset,
            }
        )
        return dict(self.options)

    def intrinsics(self) -> Intrinsics:
        return default_intrinsics(self.config.width, self.config.height)

    def _capture_ns(self, k: int) -> int:
        return self._t0_ns + round(k * 1e9 / self.config.fps)

    def wait_frames(self, timeout_s: float) -> RawFrames:
        if not self._streaming.is_set():
            raise RuntimeError(f"camera {self.serial}: wait_frames before start")
        deadline = clock.monotonic() + timeout_s
        if self.unplugged:
            clock.sleep(timeout_s)
            raise TimeoutError(f"camera {self.serial}: no frames in {timeout_s} s")
        now = clock.time_ns()
        # Newest frame already exposed (queue of one): skip frames the consumer missed.
        latest = max(self._next, int((now - self._t0_ns) * self.config.fps // 1e9))
        k = latest
        capture = self._capture_ns(k) + round(self._rng.normal(0, 0.2) * 1e6)
        arrival = capture + round(
            (self.latency_ms + self._rng.exponential(self.latency_tail_ms)) * 1e6
        )
        wait = (arrival - clock.time_ns()) * 1e-9
        if clock.monotonic() + max(wait, 0) > deadline:
            clock.sleep(max(deadline - clock.monotonic(), 0))
            raise TimeoutError(f"camera {self.serial}: no frames in {timeout_s} s")
        if wait > 0:
            clock.sleep(wait)
        self._next = k + 1
        color, depth = self.scene.render((capture - self._t0_ns) * 1e-9)
        device_ms = self.boot_offset_ms + (capture - self._t0_ns) * 1e-6 * (1 + self.drift)
        self.true_capture_ns[k] = capture
        while len(self.true_capture_ns) > 300:
            self.true_capture_ns.popitem(last=False)
        return RawFrames(
            color=color,
            depth=depth,
            timestamp_ms=device_ms,
            domain="hardware_clock",
            frame_number=k,
            host_receive_ns=clock.time_ns(),
        )

    def stop(self) -> None:
        self._streaming.clear()


class FakeRealSense:
    """Driver with fake devices by serial; ``replay`` (an episode store) replaces synthetic frames.

    ``scenes`` gives a device (by serial) a scene of its own (e.g. a :class:`BoardScene`).

    ``replay_cameras`` maps a configured camera name to the camera name in the store
    (the same name by default).
    """

    def __init__(
        self,
        serials: list[str],
        replay: Path | None = None,
        replay_episode: int = 0,
        replay_cameras: dict[str, str] | None = None,
        scenes: dict[str, SyntheticScene | ReplayScene | BoardScene] | None = None,
        **device_kw: float,
    ) -> None:
        self.serials = list(serials)
        self.replay = replay
        self.replay_episode = replay_episode
        self.replay_cameras = replay_cameras or {}
        self.scenes = scenes or {}
        self.device_kw = device_kw
        self.opened: dict[str, FakeRealSenseDevice] = {}

    def devices(self) -> list[DeviceInfo]:
        return [
            DeviceInfo(serial=s, name="Intel RealSense D415 (fake)", firmware="5.16.0.1")
            for s in self.serials
        ]

    def open(self, config: CameraConfig) -> FakeRealSenseDevice:
        if config.serial not in self.serials:
            raise LookupError(
                f"camera {config.name}: serial {config.serial} not connected (found {self.serials})"
            )
        seed = self.serials.index(config.serial)
        if config.serial in self.scenes:
            scene = self.scenes[config.serial]
        elif self.replay is not None:
            scene = ReplayScene(
                Path(self.replay),
                self.replay_cameras.get(config.name, config.name),
                self.replay_episode,
                config.fps,
            )
        else:
            scene = SyntheticScene(config.width, config.height, seed)
        dev = FakeRealSenseDevice(config, scene, seed, **self.device_kw)
        self.opened[config.serial] = dev
        return dev
