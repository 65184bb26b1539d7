"""Teleoperation on a real workcell's first day (issue 18 items 1, 2, 8): dropped status
packets, the start ceremony, gripper calibration and the recorded gripper range."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from gendp_protocols.episodes import EpisodeStore
from gendp_robot import cli
from gendp_robot.arms import control_table as ct
from gendp_robot.arms.arm import normalize_gripper
from gendp_robot.config import GRIPPER_PRESETS, START_POSE_RAD, RobotConfig
from gendp_robot.estop import EStop
from gendp_robot.hardware import fake_hardware
from gendp_robot.keys import KeyReader
from gendp_robot.runner import wait_for
from gendp_robot.teleop import TeleopRecorder

from .test_safety import BASES


def gripper_ticks(rad: float) -> float:
    return float(ct.rad_to_ticks(np.array([rad]))[0])


def record(cfg, tmp_path: Path, seconds: float, before=None):
    hw = fake_hardware(cfg)
    rig, cams = hw.arms(), hw.cameras()
    rig.connect()
    cams.start()
    if before is not None:
        before(hw)
    store = EpisodeStore(tmp_path / "e.zarr")
    rec = TeleopRecorder(cfg, rig, cams, store, KeyReader(), EStop(), BASES)
    try:
        summary = rec.run(duration_s=seconds, autostart=True)
    finally:
        cams.stop()
        rig.close()
    return rec, summary, EpisodeStore(tmp_path / "e.zarr", mode="r").episodes()


@pytest.mark.parametrize("fault", ["drop 1%", "drop 5%", "burst"])
def test_dropped_status_packets_do_not_lose_the_episode(fake_cfg, tmp_path, fault) -> None:
    fake_cfg.control.teleop_start_pose = False

    def inject(hw) -> None:
        chains = list(hw.fake_network.chains.values())
        if fault == "burst":
            timer = threading.Timer(0.5, lambda: setattr(chains[0], "drop_replies", 4))
            timer.start()
        else:
            for i, c in enumerate(chains):
                c.drop_probability = 0.01 if fault == "drop 1%" else 0.05
                c._rng.seed(i)

    rec, summary, episodes = record(fake_cfg, tmp_path, 1.5, inject)
    assert not rec.estop.triggered
    assert [s for _, s in summary.finished] == [None] and summary.discarded == 0
    (ep,) = episodes
    assert ep.length >= 10  # ~15 at 10 Hz; a missed tick does not drop a recorded step
    assert rec.guard.errors >= 1 or fault == "drop 1%"


def test_start_pose_then_closed_leader_gripper_starts_teleop(fake_cfg, tmp_path) -> None:
    fake_cfg.safety.stop_speed_rad_s = 1.5
    hw = fake_hardware(fake_cfg)
    rig, cams = hw.arms(), hw.cameras()
    rig.connect()
    cams.start()
    rec = TeleopRecorder(
        fake_cfg, rig, cams, EpisodeStore(tmp_path / "e.zarr"), KeyReader(), EStop(), BASES
    )
    th = threading.Thread(target=rec.run, kwargs={"duration_s": 20.0}, daemon=True)
    try:
        q0 = rig.read_puppets()
        th.start()
        time.sleep(0.2)
        # not chasing the leader: moving at the bounded start speed
        assert np.abs(rig.read_puppets() - q0).max() < 1.5 * 0.2 + 0.1
        assert wait_for(lambda: rec.phase == "wait_grip", 10.0)
        start = np.asarray(START_POSE_RAD)
        assert np.abs(rig.read_puppets().reshape(2, 7)[:, :6] - start).max() < 0.03
        assert np.abs(rig.read_leaders().reshape(2, 7)[:, :6] - start).max() < 0.03
        for leader in rig.leaders:
            assert not leader.torque_enabled().any()  # limp for the operator's hand
        time.sleep(0.3)
        assert rec.phase == "wait_grip"  # open grippers: still waiting
        for a in fake_cfg.arms:
            servo = hw.fake_network.chains[a.leader.port].servos[a.leader.ids[6]]
            closed = gripper_ticks(a.leader_gripper.closed_rad + 0.05)
            servo.hand = lambda t, c=closed: c
        assert wait_for(lambda: rec.phase == "follow", 2.0)
    finally:
        rec.loop.stop()
        th.join(5.0)
        cams.stop()
        rig.close()


def test_leader_gripper_outside_its_range_refuses_the_episode(fake_cfg, tmp_path) -> None:
    """ALOHA 2 leaders read with the ALOHA 1 mapping: the gripper reads ~1.5 'open'."""
    fake_cfg.control.teleop_start_pose = False

    def aloha2_leaders(hw) -> None:
        for a in fake_cfg.arms:
            servo = hw.fake_network.chains[a.leader.port].servos[a.leader.ids[6]]
            servo.hand = lambda t: gripper_ticks(GRIPPER_PRESETS["aloha2"]["leader_open_rad"])

    rec, summary, episodes = record(fake_cfg, tmp_path, 1.0, aloha2_leaders)
    assert episodes == [] and summary.discarded == 1
    assert summary.out_of_range and "calibrate-grippers" in summary.out_of_range[0]
    assert "arm left: leader gripper reads 1.5" in summary.out_of_range[0]


def test_calibrate_grippers_measures_and_saves_limits(fake_cfg, tmp_path, monkeypatch) -> None:
    """The rig is an ALOHA 2; the config still has the ALOHA 1 preset."""
    hw = fake_hardware(fake_cfg)
    truth = GRIPPER_PRESETS["aloha2"]
    monkeypatch.setattr(cli, "_hardware", lambda args, c: hw)
    chains = hw.fake_network.chains

    def operator(arm, state: str) -> None:
        a = next(x for x in fake_cfg.arms if x.name == arm.name)
        chain = a.puppet if arm.role == "puppet" else a.leader
        rad = truth[f"{arm.role}_{state}_rad"]
        chains[chain.port].servos[chain.ids[6]].hand = lambda t, r=rad: gripper_ticks(r)

    path = tmp_path / "robot.yaml"
    fake_cfg.dump(path)
    assert (
        cli.main(
            ["--config", str(path), "--fake", "calibrate-grippers", "--sample-s", "0.1"],
            prompt=operator,
        )
        == 0
    )
    cfg = RobotConfig.load(path)
    for a in cfg.arms:
        for role in ("puppet", "leader"):
            m = getattr(a, f"{role}_gripper")
            assert m.open_rad == pytest.approx(truth[f"{role}_open_rad"], abs=2 * ct.RAD_PER_TICK)
            assert m.closed_rad == pytest.approx(
                truth[f"{role}_closed_rad"], abs=2 * ct.RAD_PER_TICK
            )
    # With the measured mapping the open leader gripper reads 1 (was ~1.5).
    open_leader = normalize_gripper(truth["leader_open_rad"], cfg.arms[0].leader_gripper)
    assert float(open_leader) == pytest.approx(1.0, abs=0.01)
