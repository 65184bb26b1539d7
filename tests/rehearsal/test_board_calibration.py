"""Checklist step 7 (cameras): ``gendp-robot calibrate`` against a ChArUco board laid on
the simulated table, each camera's extrinsics compared with its true pose.

The board is drawn from boxes in the SAPIEN scene and rendered by the workcell's cameras
at 640x480 (the size the checklist calibrates at; 64x48 has too few pixels per marker
bit); frames come through the bridge's capture path. Then ``--touch-points 4``: the
operator drives the puppet's tip onto 4 board corners through the leader, and the fitted
arm base is compared with the true one.
"""

from __future__ import annotations

import json

import pytest
from gendp_rehearsal.session import Rehearsal
from gendp_rehearsal.world import SimWorld
from gendp_robot.calibration import Calibration
from gendp_sim.cameras import default_rig

pytestmark = pytest.mark.timeout(300)


def test_calibrate_against_a_board_in_the_scene(tmp_path) -> None:
    # rendered in this process: the cameras stop before the touch points' mirror loop runs
    world = SimWorld(
        "insert_pencil",
        seed=0,
        width=640,
        height=480,
        cameras=default_rig()[:2],
        render_process=False,
    )
    world.start()
    try:
        rehearsal = Rehearsal(world, tmp_path / "rig", fps=3)
        # without a board (or without --out) calibrate is refused: the truth file stays
        assert rehearsal.robot(["calibrate", "--out", str(tmp_path / "x.yaml")]) == 2
        result = rehearsal.calibrate_cameras(touch_points=4)
        assert result["rc"] == 0, result
        assert world.board is None  # taken away again
        for name, err in result["cameras"].items():
            assert err is not None, f"{name}: board not found"
            assert err["corners"] >= 10 and err["reprojection_rms_px"] < 0.5, err
            # rendered, not drawn: the error is the calibration's (a few mm, tenths of a degree)
            assert err["position_error_mm"] < 10 and err["rotation_error_deg"] < 1.0, err
        # the arm base from 4 touched corners (the fit's own residual gate, 5 mm, passed)
        base = result["arm_bases"]["left"]
        assert base["position_error_mm"] < 10 and base["rotation_error_deg"] < 2.0, base
        truth = Calibration.load(rehearsal.config().calibration_file)
        assert truth.arm_bases and set(truth.cameras) == set(world.camera_names)
        print("rehearsal board calibration:", json.dumps(result))
    finally:
        world.stop()
    assert world.error is None, world.error
