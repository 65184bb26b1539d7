"""ChArUco calibration recovers known synthetic camera poses; the CLI writes a loadable file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gendp_robot import cli
from gendp_robot.calibration import (
    BoardConfig,
    Calibration,
    base_from_touch_points,
    default_arm_bases,
    detect_board,
    estimate_camera_pose,
    look_at,
    render_board_view,
)
from gendp_robot.config import fake_config
from gendp_robot.fake.realsense import BoardScene, FakeRealSense, default_intrinsics
from gendp_robot.hardware import Hardware, fake_network_for


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


POSES = [
    (np.array([0.05, -0.25, -0.45]), np.array([0.12, 0.1, 0.0])),
    (np.array([0.30, 0.35, -0.40]), np.array([0.12, 0.1, 0.0])),
    (np.array([0.12, 0.10, -0.55]), np.array([0.10, 0.08, 0.0])),
]


@pytest.mark.parametrize("eye,target", POSES)
def test_recovers_known_camera_pose(eye: np.ndarray, target: np.ndarray) -> None:
    board = BoardConfig()
    K = default_intrinsics().K
    T_true = look_at(eye, target)
    image = render_board_view(board, K, T_true)
    det = detect_board(image, board.board())
    assert det is not None and len(det.ids) >= 10
    T_est, rms = estimate_camera_pose(det, K, np.zeros(5))
    assert np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) < 0.002  # 2 mm
    assert rotation_error_deg(T_est[:3, :3], T_true[:3, :3]) < 0.2
    assert rms < 0.5


def test_no_board_no_detection() -> None:
    rng = np.random.default_rng(0)
    assert (
        detect_board(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), BoardConfig().board())
        is None
    )


def test_base_from_touch_points_recovers_rigid_transform() -> None:
    rng = np.random.default_rng(1)
    T = look_at(np.array([0.3, -0.2, 0.5]), np.zeros(3))
    p_base = rng.uniform(-0.3, 0.3, (5, 3))
    p_world = p_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 1e-4, (5, 3))
    T_est = base_from_touch_points(p_base, p_world)
    assert np.allclose(T_est, T, atol=1e-3)


def test_calibrate_command_against_fake_cameras(tmp_path: Path, monkeypatch) -> None:
    cfg = fake_config(num_cameras=2)
    board = BoardConfig()
    K = default_intrinsics().K
    truth = {c.name: look_at(*POSES[i]) for i, c in enumerate(cfg.cameras)}
    scenes = {c.serial: BoardScene(board, K, truth[c.name], c.width, c.height) for c in cfg.cameras}
    driver = FakeRealSense([c.serial for c in cfg.cameras], scenes=scenes)
    net = fake_network_for(cfg)
    hw = Hardware(cfg, driver, net.port_factory, None, fake_network=net, fake_cameras=driver)
    monkeypatch.setattr(cli, "_hardware", lambda args, c: hw)
    out = tmp_path / "calibration.yaml"
    assert cli.main(["--fake", "calibrate", "--out", str(out)]) == 0
    cal = Calibration.load(out)
    for name, T in cal.camera_poses().items():
        assert np.linalg.norm(T[:3, 3] - truth[name][:3, 3]) < 0.002
        assert rotation_error_deg(T[:3, :3], truth[name][:3, :3]) < 0.2
        assert cal.cameras[name].reprojection_rms_px < 0.5
        assert (tmp_path / "calibration_detections" / f"{name}.png").stat().st_size > 1000
    assert set(cal.arm_bases) == {"left", "right"}
    assert cal.T_world_base(["left", "right"]).shape == (2, 4, 4)


def _touch_setup(tmp_path: Path, monkeypatch, miss_m: float = 0.0):
    """Fake cameras seeing the board, fake arms whose true bases differ from the default
    placement, and an operator who drives each leader until the puppet's tip is on the
    asked point (``miss_m`` off on the third point)."""
    from gendp_protocols.robot import vx300s
    from gendp_robot.arms import control_table as ct
    from gendp_robot.hardware import FAKE_START_RAD
    from gendp_robot.runner import wait_for

    cfg = fake_config(num_cameras=2)
    board = BoardConfig()
    K = default_intrinsics().K
    truth = {c.name: look_at(*POSES[i]) for i, c in enumerate(cfg.cameras)}
    scenes = {c.serial: BoardScene(board, K, truth[c.name], c.width, c.height) for c in cfg.cameras}
    driver = FakeRealSense([c.serial for c in cfg.cameras], scenes=scenes)
    net = fake_network_for(cfg)
    hw = Hardware(cfg, driver, net.port_factory, None, fake_network=net, fake_cameras=driver)
    monkeypatch.setattr(cli, "_hardware", lambda args, c: hw)
    bases = default_arm_bases(["left", "right"])
    true_bases = {}
    for k, (name, T) in enumerate(bases.items()):
        yaw = np.radians(2.0 if k == 0 else -1.5)
        dT = np.eye(4)
        dT[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        dT[:3, 3] = [0.01, -0.006, 0.0] if k == 0 else [-0.008, 0.004, 0.0]
        true_bases[name] = dT @ T

    def operator(arm_name: str, k: int, p_world: np.ndarray) -> None:
        a = next(x for x in cfg.arms if x.name == arm_name)
        T_base_world = np.linalg.inv(true_bases[arm_name])
        p = T_base_world[:3, :3] @ p_world + T_base_world[:3, 3]
        if k == 2:
            p = p - np.array([miss_m, 0.0, 0.0])  # short of the corner
        target = np.eye(4)
        target[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # gripper x pointing down
        target[:3, 3] = p
        q, ok = vx300s.inverse_kinematics(target, FAKE_START_RAD)
        assert ok
        ticks = ct.rad_to_ticks(q)
        leader = net.chains[a.leader.port].servos
        for i, t in zip(a.leader.ids[:6], ticks):
            leader[i].hand = lambda _t, t=float(t): t
        puppet = net.chains[a.puppet.port].servos
        assert wait_for(
            lambda: all(abs(puppet[i].position - t) <= 1 for i, t in zip(a.puppet.ids[:6], ticks)),
            10.0,
        )

    return cfg, true_bases, operator


def test_calibrate_touch_points_measures_arm_bases(tmp_path: Path, monkeypatch, capsys) -> None:
    cfg, true_bases, operator = _touch_setup(tmp_path, monkeypatch)
    out = tmp_path / "calibration.yaml"
    assert (
        cli.main(["--fake", "calibrate", "--out", str(out), "--touch-points", "4"], prompt=operator)
        == 0
    )
    cal = Calibration.load(out)
    for name, T_true in true_bases.items():
        T = np.asarray(cal.arm_bases[name])
        # Servo ticks (1.5 mrad) on coplanar points ~0.5 m from the base: a few mm at the base.
        assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.006
        assert rotation_error_deg(T[:3, :3], T_true[:3, :3]) < 0.5
    assert "residual" in capsys.readouterr().out


def test_calibrate_touch_points_refuses_a_bad_fit(tmp_path: Path, monkeypatch, capsys) -> None:
    cfg, true_bases, operator = _touch_setup(tmp_path, monkeypatch, miss_m=0.03)
    out = tmp_path / "calibration.yaml"
    assert (
        cli.main(["--fake", "calibrate", "--out", str(out), "--touch-points", "4"], prompt=operator)
        == 1
    )
    text = capsys.readouterr().out
    assert "left: base refused, touch residual" in text
    cal = Calibration.load(out)
    default = default_arm_bases(["left", "right"])
    assert np.allclose(cal.arm_bases["left"], default["left"])  # not the bad fit
