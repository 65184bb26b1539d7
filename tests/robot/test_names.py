"""Camera-name mismatches get a clear error naming both sides (issue 18 item 10)."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from gendp_protocols.episodes import EpisodeStore
from gendp_robot import cli
from gendp_robot.config import fake_config
from gendp_robot.estop import EStop
from gendp_robot.hardware import fake_hardware
from gendp_robot.keys import KeyReader
from gendp_robot.names import CameraNameMismatch, check_camera_names
from gendp_robot.teleop import TeleopRecorder

from .test_safety import BASES


def sim_like_store(path: Path) -> None:
    """A store whose cameras are named like the sim's (camera_0, camera_1)."""
    cfg = fake_config(num_cameras=2, num_arms=2)
    cfg.control.teleop_start_pose = False
    for i, c in enumerate(cfg.cameras):
        c.name, c.width, c.height = f"camera_{i}", 160, 120
    hw = fake_hardware(cfg)
    rig, cams = hw.arms(), hw.cameras()
    rig.connect()
    cams.start()
    try:
        TeleopRecorder(cfg, rig, cams, EpisodeStore(path), KeyReader(), EStop(), BASES).run(
            0.5, autostart=True
        )
    finally:
        cams.stop()
        rig.close()


def test_run_replay_with_other_camera_names_says_which_and_how(tmp_path, capsys) -> None:
    store = tmp_path / "sim.zarr"
    sim_like_store(store)
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGUSR1, signal.SIGUSR2)}
    try:
        code = cli.main(["--fake", "run", "--replay", str(store), "--duration", "1"])
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    assert code == 2
    err = capsys.readouterr().err
    assert "['cam0', 'cam1']" in err and "['camera_0', 'camera_1']" in err
    assert "cam0 -> camera_0" in err and "Traceback" not in err


def test_server_camera_names_checked_the_same_way() -> None:
    check_camera_names(["a", "b"], ["b", "a"], "server s")
    with pytest.raises(CameraNameMismatch, match=r"only in server s: \['c'\]"):
        check_camera_names(["a", "b"], ["a", "c"], "server s")
    with pytest.raises(CameraNameMismatch, match="needs one camera per server s camera"):
        check_camera_names(["a"], ["a", "c"], "server s")
