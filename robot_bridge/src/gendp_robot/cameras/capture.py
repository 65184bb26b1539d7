"""One capture thread per camera, keeping only the latest frame, stamped on the host clock.

Camera health: a capture error or ``reconnect_after_timeouts`` timeouts in a row restart
the device (stop, start, settings again), retried every ``reconnect_backoff_s`` until it
comes back. ``CameraRig.frames()`` refuses a frame older than the camera's
``max_frame_age_s`` (:class:`StaleCameraError` naming the camera and serial): an unplugged
camera does not keep feeding its last image into observations.

One instant per observation: cameras that are not hardware-synchronized expose on their
own phase, so the newest frames of two 30 fps cameras can be a whole frame (33 ms) apart,
and a moving gripper lands twice in the fused point cloud while the arm state matches
neither. Each capture keeps its last ``RECENT_S`` of frames, and ``CameraRig.frames()``
gives, for each camera, the frame nearest the *oldest* camera's newest capture time (what
Diffusion Policy's real-robot loop does with its per-camera ring buffers): the set spans
at most about half a frame period, at the cost of at most one frame of age.
``frames(at_ns=t)`` gives each camera's frame nearest ``t`` instead (the recorder's steps
on a regular grid).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
from gendp_protocols.messages import CameraFrame

from gendp_robot import clock
from gendp_robot.cameras.clock import ClockOffsetEstimator
from gendp_robot.cameras.driver import CameraDevice, CameraDriver, Intrinsics
from gendp_robot.config import CameraConfig

log = logging.getLogger(__name__)

RECENT_S = 0.3  # seconds of frames each capture keeps for aligning capture times


class StaleCameraError(RuntimeError):
    """A camera's newest frame is too old (stalled, unplugged, reconnecting)."""

    def __init__(self, stale: list[tuple[str, str, float]]) -> None:
        self.stale = stale  # (name, serial, age s)
        super().__init__(
            "; ".join(
                f"camera {n} (serial {s}): newest frame {age:.2f} s old" for n, s, age in stale
            )
        )


@dataclass
class CaptureStats:
    frames: int
    rate_hz: float
    dropped: int  # frame-number gaps
    latency_ms_p50: float  # host receive - estimated capture
    settings: dict[str, float | str]
    frame_age_ms: float = float("nan")  # now - newest frame's capture time
    reconnects: int = 0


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
        self._recent: deque[CameraFrame] = deque(maxlen=max(4, math.ceil(RECENT_S * config.fps)))
        self._latency: deque[int] = deque(maxlen=120)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.reconnects = 0
        self.reconnect_after_timeouts = 2
        self.reconnect_backoff_s = 1.0

    def start(self) -> None:
        self.device.start()
        self.settings = self.device.apply_settings(self.config)
        self.intrinsics = self.device.intrinsics()
        log.info("camera %s (%s) settings: %s", self.name, self.config.serial, self.settings)
        self._thread = threading.Thread(target=self._run, name=f"capture-{self.name}", daemon=True)
        self._thread.start()

    def _reconnect(self, why: str) -> None:
        """Restart the device until it streams again (or the capture is stopped)."""
        log.error("camera %s (serial %s): %s; reconnecting", self.name, self.config.serial, why)
        while not self._stop.is_set():
            try:
                self.device.stop()
            except Exception:  # noqa: BLE001 - a vanished device may fail to stop
                pass
            try:
                self.device.start()
                self.settings = self.device.apply_settings(self.config)
            except Exception as e:  # noqa: BLE001 - not back yet
                self.error = e
                clock.wait(self._stop, self.reconnect_backoff_s)
                continue
            self.error = None
            self.reconnects += 1
            self._clock = ClockOffsetEstimator()  # a restarted device may reset its clock
            self._last_number = None
            with self._lock:
                self._recent.clear()
            log.warning("camera %s (serial %s): reconnected", self.name, self.config.serial)
            return

    def _run(self) -> None:
        timeouts = 0
        while not self._stop.is_set():
            try:
                raw = self.device.wait_frames(timeout_s=1.0)
            except TimeoutError as e:
                timeouts += 1
                log.warning("camera %s: %s", self.name, e)
                if timeouts >= self.reconnect_after_timeouts:
                    self._reconnect(f"{timeouts} timeouts in a row")
                    timeouts = 0
                continue
            except Exception as e:  # noqa: BLE001 - a USB error: restart the device
                self.error = e
                self._reconnect(f"capture failed ({e})")
                continue
            timeouts = 0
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
                self._recent.append(frame)
                self._count += 1
                self._times.append(t_ns)
                self._latency.append(raw.host_receive_ns - t_ns)
                self._new.notify_all()

    def latest(self) -> CameraFrame | None:
        with self._lock:
            return self._latest

    def nearest(self, t_ns: int) -> CameraFrame | None:
        """Of the frames of the last ``RECENT_S``, the one captured nearest ``t_ns``."""
        with self._lock:
            if not self._recent:
                return None
            return min(self._recent, key=lambda f: abs(f.capture_time_ns - t_ns))

    def frame_age_s(self, now_ns: int | None = None) -> float:
        with self._lock:
            if self._latest is None:
                return float("inf")
            t = self._latest.capture_time_ns
        return ((clock.time_ns() if now_ns is None else now_ns) - t) * 1e-9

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
                frame_age_ms=(
                    (clock.time_ns() - self._latest.capture_time_ns) * 1e-6
                    if self._latest is not None
                    else float("nan")
                ),
                reconnects=self.reconnects,
            )

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.device.stop()


class CameraRig:
    """All configured cameras; ``frames()`` gives one aligned frame of each, in config order."""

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

    def frames(
        self, check_age: bool = True, align: bool = True, at_ns: int | None = None
    ) -> list[CameraFrame]:
        """One frame of each camera; raises :class:`StaleCameraError` if a camera's newest
        is older than its ``max_frame_age_s`` (or missing). ``align``: each camera's frame
        nearest the oldest newest capture time (the set shows one instant, see the module
        docstring); otherwise each camera's newest. ``at_ns``: each camera's frame nearest
        that time (the bridge's clock, :mod:`gendp_robot.clock`, within the last
        ``RECENT_S``)."""
        out = [c.latest() for c in self.captures]
        if check_age:
            now = clock.time_ns()
            stale = [
                (c.name, c.config.serial, c.frame_age_s(now))
                for c in self.captures
                if c.frame_age_s(now) > c.config.max_frame_age_s
            ]
            if stale:
                raise StaleCameraError(stale)
        missing = [c.name for c, f in zip(self.captures, out) if f is None]
        if missing:
            raise RuntimeError(f"no frame yet from cameras {missing}")
        if at_ns is not None or (align and len(out) > 1):
            t_ref = min(f.capture_time_ns for f in out) if at_ns is None else at_ns
            out = [c.nearest(t_ref) or f for c, f in zip(self.captures, out)]
        return out

    def stop(self) -> None:
        for c in self.captures:
            c.stop()
