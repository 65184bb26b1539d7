"""Teleoperated recording into the episode store, then replay of cameras and arms from it."""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from gendp_protocols.episodes import EpisodeStore
from gendp_robot import cli
from gendp_robot.arms import control_table as ct
from gendp_robot.cameras.capture import CameraRig
from gendp_robot.config import SLEEP_POSE_RAD
from gendp_robot.estop import EStop
from gendp_robot.fake.realsense import FakeRealSense
from gendp_robot.hardware import fake_hardware
from gendp_robot.keys import KeyReader
from gendp_robot.replay import replay_actions
from gendp_robot.runner import build_executor
from gendp_robot.teleop import TeleopRecorder

from .test_safety import BASES


def move_leaders_by_hand(hw, amplitude_rad: float = 0.25, hz: float = 0.5) -> None:
    """The operator: leader waists swing, grippers open and close (torque is off on leaders)."""
    t0 = time.monotonic()
    for arm in hw.config.arms:
        chain = hw.fake_network.chains[arm.leader.port]
        waist, gripper = chain.servos[arm.leader.ids[0]], chain.servos[arm.leader.ids[6]]
        w0, g0 = waist.position, gripper.position
        waist.hand = lambda t, w0=w0: (
            w0 + amplitude_rad / ct.RAD_PER_TICK * math.sin(2 * math.pi * hz * (t - t0))
        )
        gripper.hand = lambda t, g0=g0: (
            g0 + 0.2 / ct.RAD_PER_TICK * math.sin(2 * math.pi * hz * (t - t0))
        )


def press(keys: KeyReader, schedule: list[tuple[float, str]]) -> threading.Thread:
    def run() -> None:
        t0 = time.monotonic()
        for at, key in schedule:
            time.sleep(max(0.0, t0 + at - time.monotonic()))
            keys.put(key)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_record_then_replay_round_trip(fake_cfg, tmp_path: Path, capsys) -> None:
    fake_cfg.control.record_every = 5  # 10 Hz episodes from the 50 Hz loop
    fake_cfg.control.teleop_start_pose = False  # the start ceremony has its own test
    hw = fake_hardware(fake_cfg)
    rig, cams = hw.arms(), hw.cameras()
    rig.connect()
    cams.start()
    move_leaders_by_hand(hw)
    store_path = tmp_path / "episodes.zarr"
    store = EpisodeStore(store_path)
    keys = KeyReader()
    rec = TeleopRecorder(fake_cfg, rig, cams, store, keys, EStop(), BASES, task="swing")
    # s: start; s: stop (success); s ... f: failed; s ... d: discard; q: quit
    press(
        keys, [(0.1, "s"), (1.6, "s"), (1.8, "s"), (2.4, "f"), (2.6, "s"), (2.9, "d"), (3.1, "q")]
    )
    try:
        summary = rec.run(duration_s=10.0)
    finally:
        cams.stop()
    assert [s for _, s in summary.finished] == [True, False]
    assert summary.discarded == 1
    episodes = EpisodeStore(store_path, mode="r").episodes()
    assert [e.success for e in episodes] == [True, False]  # the discarded one is not listed
    ep = episodes[0]
    assert 12 <= ep.length <= 16  # ~1.5 s at 10 Hz
    assert ep.meta["task"] == "swing" and ep.meta["source"] == "teleop"
    assert sorted(ep.cameras) == ["cam0", "cam1"]
    actions = store.actions(ep.index)
    proprio = store.proprio(ep.index)
    assert actions.shape == (ep.length, 14) and proprio.shape == (ep.length, 14)
    assert np.ptp(actions[:, 0]) > 0.1  # the leader waist swung
    # the puppet followed the leader while recording (50 Hz mirroring, one step behind plus
    # the fake bus's transfer and 1 ms latency-timer time per read; a late tick on a busy
    # machine adds a step now and then, so the typical error is checked, not the worst)
    lag = np.abs(proprio[:, 0] - actions[:, 0])
    assert np.median(lag) < 0.05 and lag.max() < 0.2
    times = store.capture_times(ep.index)
    # never backwards; on a busy machine a camera may hand the same frame to two steps
    assert np.all(np.diff(times) >= 0) and np.mean(np.diff(times) > 0) > 0.8
    assert np.median(np.diff(times)) * 1e-9 == pytest.approx(0.1, abs=0.04)

    # Replay the arms: the recorded leader actions through the safe executor.
    rig.set_puppet_torque(True)
    estop = EStop()
    ex = build_executor(fake_cfg, rig, BASES, estop, expiry_s=None)
    ex.start()
    try:
        states, _ = replay_actions(ex, actions.astype(np.float64), dt=0.1, approach_s=0.6)
    finally:
        ex.stop()
    # tracking, read half a step after each action's time (a late read on a busy machine
    # lands further along the swing, hence the looser worst case)
    for j in (0, 6):
        err = np.abs(states[:, j] - actions[:, j])
        assert np.median(err) < 0.02 and err.max() < 0.08
    assert ex.refusals.snapshot().get("ee_jump", 0) == 0

    # The replay command does the same on fresh fake arms.
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGUSR1)}
    try:
        assert (
            cli.main(
                [
                    "--fake",
                    "replay",
                    "--store",
                    str(store_path),
                    "--episode",
                    "0",
                    "--approach-s",
                    "0.6",
                ]
            )
            == 0
        )
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
    out = capsys.readouterr().out
    assert f"replayed episode 0: {ep.length} steps at 10.0 Hz" in out
    errs = json.loads(out.split("per joint: ")[1].splitlines()[0])
    assert max(errs) < 0.08

    # Replay the cameras: the fake RealSense serves the stored frames.
    driver = FakeRealSense(
        [c.serial for c in fake_cfg.cameras], replay=store_path, replay_episode=ep.index
    )
    replay_cams = CameraRig(driver, fake_cfg.cameras)
    replay_cams.start()
    try:
        frame = replay_cams.frames()[0]
        stored = [store.read_observation(ep.index, t).camera("cam0") for t in range(ep.length)]
        assert any(np.array_equal(frame.color, s.color) for s in stored)
        assert any(np.array_equal(frame.depth, s.depth) for s in stored)
    finally:
        replay_cams.stop()
        rig.close()


def test_estop_key_during_teleop_discards_and_goes_to_sleep(fake_cfg, tmp_path: Path) -> None:
    fake_cfg.control.teleop_start_pose = False
    hw = fake_hardware(fake_cfg)
    rig, cams = hw.arms(), hw.cameras()
    rig.connect()
    cams.start()
    keys = KeyReader()
    estop = EStop(hold_s=0.2)
    rec = TeleopRecorder(fake_cfg, rig, cams, EpisodeStore(tmp_path / "e.zarr"), keys, estop, BASES)
    press(keys, [(0.05, "s"), (0.5, "x")])
    try:
        summary = rec.run(duration_s=30.0)
        assert estop.triggered and estop.reason == "key 'x'" and not estop.hard
        assert rec.torque_disabled and not rig.puppet_torque().any()
        q = rig.read_puppets().reshape(-1, 7)[:, :6]
        assert np.abs(q - np.asarray(SLEEP_POSE_RAD)).max() < 0.06  # resting, not dropped
        assert summary.discarded == 1 and summary.finished == []
        assert EpisodeStore(tmp_path / "e.zarr", mode="r").episodes() == []
    finally:
        cams.stop()
        rig.close()


def test_autostart_finishes_with_unknown_success(fake_cfg, tmp_path: Path) -> None:
    fake_cfg.control.teleop_start_pose = False
    hw = fake_hardware(fake_cfg)
    rig, cams = hw.arms(), hw.cameras()
    rig.connect()
    cams.start()
    store = EpisodeStore(tmp_path / "a.zarr")
    rec = TeleopRecorder(fake_cfg, rig, cams, store, KeyReader(), EStop(), BASES)
    try:
        summary = rec.run(duration_s=0.6, autostart=True)
    finally:
        cams.stop()
        rig.close()
    assert [s for _, s in summary.finished] == [None]
    (ep,) = EpisodeStore(tmp_path / "a.zarr", mode="r").episodes()
    assert ep.success is None and 4 <= ep.length <= 7


def test_recorded_steps_show_one_instant_on_a_regular_grid(fake_cfg, tmp_path) -> None:
    """6 fps cameras (a frame every 167 ms) under a 10 Hz recording of a fast leader swing:
    the newest frame is up to a period older than the tick that records it. Each step is
    an instant on the 100 ms grid: the leader (the action) and puppet read then, each
    camera's frame nearest it. Stored at the recording tick, a step paired a picture with
    where the arm went later."""
    for c in fake_cfg.cameras:
        c.fps, c.max_frame_age_s = 6, 0.5
    fake_cfg.control.record_every = 5
    fake_cfg.control.teleop_start_pose = False
    hw = fake_hardware(fake_cfg)
    rig, cams = hw.arms(), hw.cameras()
    rig.connect()
    cams.start()
    hz, amp = 0.7, 0.5
    wall_minus_mono = time.time_ns() - time.monotonic_ns()
    t0 = time.monotonic()
    move_leaders_by_hand(hw, amplitude_rad=amp, hz=hz)
    store = EpisodeStore(tmp_path / "episodes.zarr")
    keys = KeyReader()
    rec = TeleopRecorder(fake_cfg, rig, cams, store, keys, EStop(), BASES, task="swing")
    press(keys, [(0.6, "s"), (3.6, "s"), (3.8, "q")])  # the cameras streaming for a while
    try:
        rec.run(duration_s=10.0)
    finally:
        cams.stop()
        rig.close()
    ep = store.episodes()[0]
    times = store.capture_times(ep.index)
    steps = np.diff(times) * 1e-9
    assert np.median(steps) == pytest.approx(0.1, abs=1e-6)  # the grid, not frame times
    assert np.mean(np.abs(steps - 0.1) < 1e-6) > 0.9  # (a late tick may restart it)
    for cam in ("cam0", "cam1"):
        frame_t = np.array(
            [
                store.read_observation(ep.index, k).camera(cam).capture_time_ns
                for k in range(ep.length)
            ]
        )
        # the frame nearest the instant: within half a period (83 ms) and the stamp's error
        assert np.abs(frame_t - times).max() * 1e-9 < 0.5 / 6 + 0.015
    t = (times - wall_minus_mono) * 1e-9 - t0  # on the hand's clock
    waist = store.actions(ep.index)[:, 0]
    # the leader waist is c + b sin(2 pi hz t): fit c and b at the stored times
    A = np.stack([np.ones_like(t), np.sin(2 * math.pi * hz * t)], axis=1)
    coef, *_ = np.linalg.lstsq(A, waist, rcond=None)
    residual = np.abs(waist - A @ coef)
    assert abs(coef[1]) == pytest.approx(amp, rel=0.2)
    # at the step's instant: the bus read and the 20 ms tick grid (~0.03 rad at 2.2 rad/s);
    # beside the newest frame's time it would be that frame's age, 0-167 ms (~0.15 rad)
    assert np.median(residual) < 0.05, residual
    # the puppet follows: the same swing, a few ticks behind (on a starved machine the
    # 50 Hz ticks come late, so the lag is fitted rather than the difference bounded)
    puppet = store.proprio(ep.index)[:, 0]
    w = 2 * math.pi * hz * t
    (c, p, q), *_ = np.linalg.lstsq(
        np.stack([np.ones_like(t), np.sin(w), np.cos(w)], axis=1), puppet, rcond=None
    )
    assert math.hypot(p, q) == pytest.approx(abs(coef[1]), rel=0.2)
    if coef[1] < 0:  # the leader's swing is -|b| sin: the puppet's phase against that
        p, q = -p, -q
    lag_s = math.atan2(-q, p) / (2 * math.pi * hz)  # puppet = A sin(w (t - lag))
    assert -0.01 < lag_s < 0.2, lag_s
