"""The ALOHA bridge on fake hardware against a real server subprocess over zenoh.

A random-weight checkpoint whose normalizer spans +-0.03 rad around the fake arms' ready
pose: its chunks pass the 0.1 m gate and are executed at 50 Hz. Killing the server must
leave the arms holding still.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_robot import cli
from gendp_robot.calibration import Calibration, CameraExtrinsics, default_arm_bases, look_at
from gendp_robot.config import fake_config
from gendp_robot.estop import EStop
from gendp_robot.hardware import FAKE_START_RAD, fake_hardware
from gendp_robot.runner import PolicyRunner, wait_for

from tests.conftest import free_port
from tests.e2e.server_fixture import ServerProcess, make_checkpoint, server_factory  # noqa: F401

pytestmark = pytest.mark.timeout(400)

IMAGE = (120, 160)


def bridge_config():
    cfg = fake_config(num_cameras=2, num_arms=2, robot_id="aloha-e2e")
    for c in cfg.cameras:
        c.height, c.width = IMAGE
    return cfg


def calibration(cfg) -> Calibration:
    cal = Calibration()
    for i, c in enumerate(cfg.cameras):
        eye = np.array([0.0, -0.6 if i == 0 else 0.6, 0.6])
        T = look_at(eye, np.zeros(3))
        cal.cameras[c.name] = CameraExtrinsics(
            serial=c.serial,
            K=np.eye(3).tolist(),
            dist=[0.0] * 5,
            T_world_camera=T.tolist(),
            reprojection_rms_px=0.0,
            corners=0,
        )
    bases = default_arm_bases([a.name for a in cfg.arms])
    cal.arm_bases = {k: v.tolist() for k, v in bases.items()}
    return cal


def bridge_checkpoint(path: Path, cfg) -> Path:
    """A random-weight checkpoint for ``cfg``'s cameras whose actions stay within +-0.03 rad
    of the fake arms' ready pose (see the module docstring)."""
    centre = np.tile(np.append(FAKE_START_RAD, 0.5), 2)
    return make_checkpoint(
        path,
        image_size=IMAGE,
        cameras=tuple(c.name for c in cfg.cameras),
        action_limits=(centre - 0.03, centre + 0.03),
    )


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    root = tmp_path_factory.mktemp("robot_e2e")
    ckpt = bridge_checkpoint(root / "ckpt", bridge_config())
    proc = ServerProcess(ckpt, free_port(), root / "server.log", server_id="robot-e2e")
    proc.start()
    try:
        proc.wait_ready()
        yield proc
    finally:
        if proc.proc is not None and proc.proc.poll() is None:
            proc.kill()


def test_run_command_with_fake_hardware(server: ServerProcess, tmp_path: Path, capsys) -> None:
    cfg = bridge_config()
    cfg.robot_id = "aloha-cli"
    cfg.zenoh = loopback(server.port)
    cfg.calibration_file = tmp_path / "calibration.yaml"
    calibration(cfg).save(cfg.calibration_file)
    path = tmp_path / "robot.yaml"
    cfg.dump(path)
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGUSR1)}
    try:
        assert cli.main(["--config", str(path), "--fake", "run", "--duration", "10"]) == 0
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    out = capsys.readouterr().out
    assert "server robot-e2e:" in out
    chunks = int(out.split(" chunks (")[0].rsplit(", ", 1)[1])
    admitted = int(out.split(" chunks (")[1].split(" admitted")[0])
    assert chunks >= 2 and admitted >= 1
    assert "control loop: " in out and "start jitter p50" in out


def test_stalled_camera_holds_the_arms_until_it_is_back(server: ServerProcess) -> None:
    cfg = bridge_config()
    cfg.robot_id = "aloha-stall"
    session = None
    hw = fake_hardware(cfg, calibration=calibration(cfg))
    rig, cams = hw.arms(), hw.cameras()
    rig.connect(leaders=False)
    cams.start()
    try:
        session = open_session(loopback(server.port))
        client = PolicyClient(session, cfg.robot_id, accept_action_spaces=["joint_pos", "ee_pose"])
        runner = PolicyRunner(cfg, rig, cams, client, hw.T_world_base(), EStop())
        th = threading.Thread(target=lambda: runner.run(180.0, 60.0), daemon=True)
        th.start()
        assert wait_for(
            lambda: runner.executor is not None and runner.executor.executed_ticks > 20, 60.0
        ), server.log_tail()
        hw.fake_cameras.opened[cfg.cameras[1].serial].unplugged = True
        # windows are generous: on a box with both cores busy a 50 Hz loop runs late
        assert wait_for(lambda: runner.executor.paused == "camera_stale", 20.0)
        sent = runner.observations
        assert wait_for(
            lambda: runner.executor.refusals.snapshot().get("hold_camera_stale", 0) > 10, 20.0
        )
        assert runner.observations == sent  # nothing sent from a stalled camera
        held = runner.executor.command.copy()
        time.sleep(0.3)
        assert np.array_equal(runner.executor.command, held)  # holding still
        # plugged back in only once the capture has tried (and failed) to restart it
        assert wait_for(lambda: cams.captures[1].error is not None, 30.0)
        hw.fake_cameras.opened[cfg.cameras[1].serial].unplugged = False
        assert wait_for(lambda: runner.executor.paused is None, 30.0)
        assert cams.captures[1].reconnects >= 1
        assert wait_for(lambda: runner.observations > sent, 20.0)
        runner.estop.trigger_hard("test over")
        th.join(30.0)
        client.close()
    finally:
        cams.stop()
        rig.close()
        if session is not None:
            session.close()


def test_real_time_chunking_through_the_robot_bridge(
    tmp_path: Path,
    server_factory,  # noqa: F811
) -> None:
    """``control.scheduler_mode: inpaint``: every request carries the committed prefix (the
    actions the arms run until its chunk can arrive), the server freezes its chunks' first
    steps to it, and the arms execute them at 50 Hz; a mode the server does not serve is
    refused before anything moves."""
    cfg = bridge_config()
    cfg.robot_id = "aloha-rtc"
    ckpt = bridge_checkpoint(tmp_path / "ckpt", cfg)
    flags = ["--prefix-mode", "inpaint", "--max-obs-age-s", "30"]
    server = server_factory(ckpt, free_port(), server_id="robot-rtc", extra_args=flags)
    session = None
    hw = fake_hardware(cfg, calibration=calibration(cfg))
    rig, cams = hw.arms(), hw.cameras()
    rig.connect(leaders=False)
    cams.start()
    try:
        session = open_session(loopback(server.port))
        client = PolicyClient(session, cfg.robot_id, accept_action_spaces=["joint_pos"])
        q_start = rig.read_puppets()
        cfg.control.scheduler_mode = "rtc"  # not what this server serves
        with pytest.raises(ValueError, match="--prefix-mode rtc"):
            PolicyRunner(cfg, rig, cams, client, hw.T_world_base(), EStop()).run(5.0, 60.0)
        assert np.abs(rig.read_puppets() - q_start).max() < 0.002  # nothing moved
        cfg.control.scheduler_mode = "inpaint"
        runner = PolicyRunner(cfg, rig, cams, client, hw.T_world_base(), EStop())
        summary = runner.run(12.0, 60.0)
        client.close()
    finally:
        cams.stop()
        rig.close()
        if session is not None:
            session.close()
    pre = summary.prefixes
    assert summary.execution == "inpaint" and pre is not None, server.log_tail()
    # the first request has nothing to commit to; every later one carries a prefix
    assert pre["sent"] >= 2 and pre["committed_steps"] >= 1, (pre, summary.frame_uses)
    assert pre["chunks_with_prefix"] >= 1 and pre["prefix_steps"] >= 1, pre
    assert summary.chunks_admitted >= 3 and summary.executed_ticks > 50
    assert not summary.torque_disabled and summary.hardware_fault is None


def test_run_against_server_then_server_lost_holds(server: ServerProcess) -> None:
    """Runs last in this module: it kills the server."""
    cfg = bridge_config()
    port = server.port
    session = None
    try:
        hw = fake_hardware(cfg, calibration=calibration(cfg))
        rig, cams = hw.arms(), hw.cameras()
        rig.connect(leaders=False)
        cams.start()
        session = open_session(loopback(port))
        client = PolicyClient(session, cfg.robot_id, accept_action_spaces=["joint_pos", "ee_pose"])
        q_start = rig.read_puppets()
        runner = PolicyRunner(cfg, rig, cams, client, hw.T_world_base(), EStop())
        result = {}
        th = threading.Thread(target=lambda: result.update(summary=runner.run(12.0, 60.0)))
        th.start()
        assert wait_for(
            lambda: runner.executor is not None and runner.executor.executed_ticks > 50, 60.0
        ), server.log_tail()
        moved = np.abs(runner.executor.present_state() - q_start).max()
        assert moved > 0.002  # the policy's chunks move the arms
        server.kill()
        assert wait_for(
            lambda: runner.executor.refusals.snapshot().get("hold_server_lost", 0) > 5, 10.0
        )
        held = runner.executor.command.copy()
        time.sleep(0.5)
        assert np.array_equal(runner.executor.command, held)
        assert np.abs(runner.executor.present_state() - held).max() < 0.01
        th.join(30.0)
        s = result["summary"]
        assert s.chunks_received >= 3 and s.chunks_admitted >= 3
        assert (
            s.chunks_admitted
            + sum(
                v
                for k, v in s.refusals.items()
                if not k.startswith("hold_") and k not in ("joint_limit", "max_joint_step")
            )
            == s.chunks_received
        )
        assert s.server.action_space == "joint_pos" and s.server.action_dim == 14
        # the request cadence: some frames ask, the one before each goes as history, frames
        # while a request is in flight or the plan is long enough are not sent
        uses = s.frame_uses or {}
        assert uses.get("request", 0) >= 3 and uses.get("skip", 0) > 0, uses
        assert s.observations == uses.get("request", 0) + uses.get("history", 0)
        print(
            f"e2e: {s.observations} observations, {s.chunks_received} chunks, control loop {s.timing.line()}"
        )
        cams.stop()
        rig.close()
        client.close()
    finally:
        if session is not None:
            session.close()
