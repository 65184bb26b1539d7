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
