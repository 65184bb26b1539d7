"""Capture from the fake RealSense: settings, intrinsics, host-clock timestamps, latest frame."""

from __future__ import annotations

import time

import numpy as np
import pytest
from gendp_robot import clock
from gendp_robot.cameras.capture import CameraRig
from gendp_robot.cameras.clock import ClockOffsetEstimator
from gendp_robot.config import CameraConfig
from gendp_robot.fake.realsense import FakeRealSense


def test_clock_offset_from_windowed_minimum() -> None:
    rng = np.random.default_rng(0)
    est = ClockOffsetEstimator(window=60)
    offset_ns = 1_700_000_000_000_000_000
    errors = []
    for k in range(200):
        device_ms = 5e6 + k * 33.333
        true_host = offset_ns + round(device_ms * 1e6)
        receive = true_host + round((4.0 + rng.exponential(3.0)) * 1e6)
        errors.append(est.update(device_ms, receive) - true_host)
    late = np.array(errors[60:]) * 1e-6
    # Bias = the smallest latency in the window (>= 4 ms base), never the mean latency.
    assert np.all(late >= 4.0) and np.all(late < 4.5)
    est.update(10.0, offset_ns)  # device clock went backwards: a reset
    assert est.resets == 1


def test_capture_applies_settings_and_stamps_host_time() -> None:
    cfgs = [CameraConfig(name=f"cam{i}", serial=f"SN{i}", width=160, height=120) for i in range(2)]
    driver = FakeRealSense(["SN0", "SN1"], latency_ms=5.0, latency_tail_ms=2.0)
    rig = CameraRig(driver, cfgs)
    rig.start()
    try:
        time.sleep(0.7)
        frames = rig.frames()
        for cap, frame in zip(rig.captures, frames):
            s = cap.stats()
            assert s.settings["color.exposure"] == 200.0
            assert s.settings["color.gain"] == 64.0
            assert s.settings["color.white_balance"] == 2800.0
            assert s.settings["color.auto_exposure"] == 0.0
            assert s.settings["depth.visual_preset"] == "high_density"
            assert s.frames >= 10
            assert frame.color.shape == (120, 160, 3) and frame.depth.shape == (120, 160)
            assert frame.depth.dtype == np.uint16
            assert frame.K[0, 0] > 0 and frame.K[2, 2] == 1.0
            # Host-clock capture time: within the base USB latency of the true exposure.
            dev = driver.opened[cap.config.serial]
            true = list(dev.true_capture_ns.values())
            err_ms = (
                frame.capture_time_ns - min(true, key=lambda t: abs(t - frame.capture_time_ns))
            ) * 1e-6
            assert -1.0 <= err_ms <= 5.0 + 3.0
            assert abs(frame.capture_time_ns - time.time_ns()) < 0.5e9
        # only the latest frame is kept: a new one replaces it
        first = rig.frames()[0].capture_time_ns
        time.sleep(0.1)
        assert rig.frames()[0].capture_time_ns > first
    finally:
        rig.stop()


def test_unknown_serial_is_named() -> None:
    driver = FakeRealSense(["SN0"])
    with pytest.raises(LookupError, match="SN9"):
        CameraRig(driver, [CameraConfig(name="cam", serial="SN9")])


def test_extrinsics_must_cover_every_camera() -> None:
    driver = FakeRealSense(["SN0", "SN1"])
    cfgs = [CameraConfig(name="a", serial="SN0"), CameraConfig(name="b", serial="SN1")]
    with pytest.raises(ValueError, match="b"):
        CameraRig(driver, cfgs, {"a": np.eye(4)})


def test_frames_show_one_instant_across_free_running_cameras() -> None:
    """Two 15 fps cameras a quarter period (17 ms) out of phase: the newest frame of each is
    17 or 50 ms apart depending on which delivered last; the aligned set (each camera's
    frame nearest the oldest newest) is always the 17 ms pair."""
    cfgs = [CameraConfig(name=f"cam{i}", serial=f"SN{i}", width=64, height=48, fps=15)
            for i in range(2)]  # fmt: skip
    driver = FakeRealSense(["SN0", "SN1"], latency_ms=2.0, latency_tail_ms=0.5)
    period_ms = 1e3 / 15
    rig = CameraRig(driver, cfgs[:1])
    rig.captures[0].start()
    # the second camera starts exposing a quarter period later; on a loaded machine the
    # sleep can overshoot towards half a period (where the two orders look alike), so the
    # phase the fake devices really have is checked and the second camera started again
    # until it lies well inside the first half period
    period_ns = round(period_ms * 1e6)
    first_ns = rig.captures[0].device._t0_ns
    for _ in range(20):
        now = clock.time_ns()
        k = (now - first_ns) // period_ns + 1
        time.sleep((first_ns + k * period_ns + period_ns // 4 - now) * 1e-9)
        second = CameraRig(driver, cfgs[1:])
        second.captures[0].start()
        phase_ms = ((second.captures[0].device._t0_ns - first_ns) * 1e-6) % period_ms
        if 5.0 < phase_ms < period_ms / 2 - 10.0:
            break
        second.stop()
    else:
        rig.stop()
        pytest.fail(f"no start a quarter period apart in 20 tries (last {phase_ms:.1f} ms)")
    rig.captures += second.captures
    try:
        for c in rig.captures:
            c.wait_first(2.0)
        time.sleep(0.3)
        aligned, newest = [], []
        for _ in range(40):
            time.sleep(0.013)
            a = [f.capture_time_ns for f in rig.frames()]
            n = [f.capture_time_ns for f in rig.frames(align=False)]
            aligned.append(abs(a[0] - a[1]) * 1e-6)
            newest.append(abs(n[0] - n[1]) * 1e-6)
        # aligned: the nearer phase, at most half a period (plus the stamps' jitter)
        assert max(aligned) <= period_ms / 2, aligned
        # newest-of-each: three quarters of a period whenever the later phase is behind
        assert max(newest) > period_ms / 2 + 5.0, newest
    finally:
        rig.stop()
