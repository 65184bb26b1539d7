"""One capture thread per camera, keeping only the latest frame, stamped on the host clock."""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
from gendp_protocols.messages import CameraFrame

from gendp_robot.cameras.clock import ClockOffsetEstimator
from gendp_robot.cameras.driver import CameraDevice, CameraDriver, Intrinsics
from gendp_robot.config import CameraConfig

log = logging.getLogger(__name__)


@dataclass
class CaptureStats:
    frames: int
    rate_hz: float
    dropped: int  # frame-number gaps
    latency_ms_p50: float  # host receive - estimated capture
    settings: dict[str, float | str]


class CameraCapture:
    """A thread that waits for frames and keeps the newest (older ones are dropped).

    ``T_world_camera`` (4, 4) comes from the calibration file (identity until calibrated).
    """

    def __init__(
        self,
        device: CameraDevice,
        config: CameraConfig,
        T_world_camera: np.ndarray | None = None,
    ) -> None:
        self.device = device
        self.config = config
        self.name = config.name
        self.T_world_camera = (
            np.eye(4) if T_world_camera is None else np.asarray(T_world_camera, float)
        )
        self.intrinsics: Intrinsics | None = None
        self.settings: dict[str, float | str] = {}
        self._clock = ClockOffsetEstimator()
        self._lock = threading.Lock()
        self._new = threading.Condition(self._lock)
        self._latest: CameraFrame | None = None
        self._count = 0
        self._dropped = 0
        self._last_number: int | None = None
        self._times: deque[int] = deque(maxlen=120)
        self._latency: deque[int] = deque(maxlen=120)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def start(self) -> None:
        self.device.start()
        self.settings = self.device.apply_settings(self.config)
        self.intrinsics = self.device.intrinsics()
        log.info("camera %s (%s) settings: %s", self.name, self.config.serial, self.settings)
        self._thread = threading.Thread(target=self._run, name=f"capture-{self.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self.device.wait_frames(timeout_s=1.0)
            except TimeoutError as e:
                log.warning("camera %s: %s", self.name, e)
                continue
            except Exception as e:  # noqa: BLE001 - reported through .error and latest()
                self.error = e
                log.exception("camera %s: capture failed", self.name)
                return
            if raw.domain == "hardware_clock":
                t_ns = self._clock.update(raw.timestamp_ms, raw.host_receive_ns)
            else:
                t_ns = round(raw.timestamp_ms * 1e6)
            frame = CameraFrame(
                name=self.name,
                capture_time_ns=t_ns,
                color=raw.color,
                depth=raw.depth,
                K=self.intrinsics.K,
                T_world_camera=self.T_world_camera,
            )
            with self._new:
                if self._last_number is not None and raw.frame_number > self._last_number + 1:
                    self._dropped += raw.frame_number - self._last_number - 1
                self._last_number = raw.frame_number
                self._latest = frame
                self._count += 1
                self._times.append(t_ns)
                self._latency.append(raw.host_receive_ns - t_ns)
                self._new.notify_all()

    def latest(self) -> CameraFrame | None:
        if self.error is not None:
            raise RuntimeError(f"camera {self.name} stopped: {self.error}") from self.error
        with self._lock:
            return self._latest

    def wait_first(self, timeout_s: float = 5.0) -> CameraFrame:
        with self._new:
            if not self._new.wait_for(lambda: self._latest is not None, timeout_s):
                raise TimeoutError(f"camera {self.name}: no frame within {timeout_s} s")
            return self._latest

    def stats(self) -> CaptureStats:
        with self._lock:
            times = np.array(self._times, dtype=np.float64)
            lat = np.array(self._latency, dtype=np.float64)
            rate = (len(times) - 1) / ((times[-1] - times[0]) * 1e-9) if len(times) > 2 else 0.0
            return CaptureStats(
                frames=self._count,
                rate_hz=float(rate),
                dropped=self._dropped,
                latency_ms_p50=float(np.median(lat) * 1e-6) if len(lat) else float("nan"),
                settings=dict(self.settings),
            )

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.device.stop()


class CameraRig:
    """All configured cameras; ``frames()`` gives the newest frame of each, in config order."""

    def __init__(
        self,
        driver: CameraDriver,
        configs: list[CameraConfig],
        extrinsics: dict[str, np.ndarray] | None = None,
    ) -> None:
        extrinsics = extrinsics or {}
        missing = [c.name for c in configs if c.name not in extrinsics]
        if extrinsics and missing:
            raise ValueError(f"calibration has no extrinsics for cameras {missing}")
        if not extrinsics:
            log.warning("no calibration loaded: camera poses are identity")
        self.captures = [CameraCapture(driver.open(c), c, extrinsics.get(c.name)) for c in configs]

    def start(self, timeout_s: float = 5.0) -> None:
        for c in self.captures:
            c.start()
        for c in self.captures:
            c.wait_first(timeout_s)

    def frames(self) -> list[CameraFrame]:
        out = [c.latest() for c in self.captures]
        missing = [c.name for c, f in zip(self.captures, out) if f is None]
        if missing:
            raise RuntimeError(f"no frame yet from cameras {missing}")
        return out

    def stop(self) -> None:
        for c in self.captures:
            c.stop()
