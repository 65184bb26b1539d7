"""robot_bridge/README.md's bring-up checklist, rehearsed on the simulated ALOHA.

``gendp-robot``'s own commands (``check``, ``calibrate-grippers``, ``record``) run
unchanged through :class:`gendp_rehearsal.session.Rehearsal`: servo chains backed by the
SAPIEN arm, RealSense-shaped cameras rendering the workcell, a scripted operator at the
leaders. What the checklist cannot rehearse here is listed in rehearsal/README.md.
"""

from __future__ import annotations

import json
import logging
import re
import time

import numpy as np
import pytest
from gendp_protocols.episodes import EpisodeStore
from gendp_protocols.robot import vx300s
from gendp_robot.config import SLEEP_POSE_RAD, START_POSE_RAD, RobotConfig
from gendp_sim.tasks.base import HOME_JITTER_RAD

pytestmark = pytest.mark.timeout(300)


def test_bringup_checklist_on_the_simulated_rig(rehearsal, tmp_path, capsys, caplog) -> None:
    rig = rehearsal.rig
    caplog.set_level(logging.INFO, logger="gendp_robot.teleop")
    t0 = time.monotonic()

    # 2-3. latency timer and servo set-up, read back from the servos
    report_path = tmp_path / "check.json"
    assert rehearsal.robot(["check", "--seconds", "1.5", "--json", str(report_path)]) == 0
    steps = {"check": time.monotonic() - t0}
    report = json.loads(report_path.read_text())
    assert report["failures"] == []
    assert set(report["latency_timer_ms"].values()) == {1.0}
    (puppet,) = [a for a in report["arms"] if a["role"] == "puppet"]
    (leader,) = [a for a in report["arms"] if a["role"] == "leader"]
    assert puppet["operating_modes"] == {"1": 3, "2": 3, "4": 3, "6": 3, "7": 3, "8": 3, "9": 5}
    assert puppet["secondary_ids"] == {"3": 2, "5": 4} == leader["secondary_ids"]
    assert puppet["hardware_errors"] == {} == leader["hardware_errors"]
    assert all(puppet["torque"]) and not any(leader["torque"])
    assert set(leader["operating_modes"].values()) == {3}
    for cam in report["cameras"]:  # rendered frames at about the configured rate
        assert cam["rate_hz"] > 5 and cam["frame_age_ms"] < 1000, cam
    # the puppet held still through the 50 Hz check (torque on, goal = present)
    q_after_check = rig.sim_joints()[0, :6]
    out = capsys.readouterr().out
    assert "check: ok" in out and "Intel RealSense D415 (SAPIEN)" in out

    # 5. gripper calibration: the rig's true limits (its leaders differ from the preset;
    # the puppet's fingers stop at their joint limits)
    assert rehearsal.robot(["calibrate-grippers", "--sample-s", "0.3"]) == 0
    steps["calibrate-grippers"] = time.monotonic() - t0 - sum(steps.values())
    cfg = RobotConfig.load(rehearsal.config_path)
    true_puppet, true_leader = rig.puppet_gripper_stops("left"), rig.true_grippers["left"][1]
    arm = cfg.arms[0]
    for measured, true in ((arm.puppet_gripper, true_puppet), (arm.leader_gripper, true_leader)):
        assert measured.open_rad == pytest.approx(true.open_rad, abs=0.03)
        assert measured.closed_rad == pytest.approx(true.closed_rad, abs=0.03)
    capsys.readouterr()

    # teleop start pose, gripper-close start, one recorded episode, then `x`: safe stop
    argv = ["record", "--task", "insert_pencil", "--duration", "120"]
    assert rehearsal.robot(argv, before_run=lambda op: op.teleop(after="x")) == 0
    steps["record + safe stop"] = time.monotonic() - t0 - sum(steps.values())
    take = rehearsal.operator.take
    assert take.error is None, take
    assert take.expert_steps > 100 and take.ik_failures == 0, take
    # ALOHA's start: both to the start pose, leaders limp, following once the grippers close
    said = [r.getMessage() for r in caplog.records if r.name == "gendp_robot.teleop"]
    order = ["to the start pose", "close the leader grippers", "the puppets follow", "recording"]
    at = [next(i for i, m in enumerate(said) if key in m) for key in order]
    assert at == sorted(at), said
    out = capsys.readouterr().out
    assert re.search(r"finished \[\('aloha-sim-[\w-]+', (True|False)\)\], discarded 0", out), out

    store = EpisodeStore(cfg.episode_store, mode="r")
    (ep,) = store.episodes()
    assert ep.meta["source"] == "teleop" and ep.meta["task"] == "insert_pencil"
    assert ep.meta["record_hz"] == 25.0 and ep.meta["action_space"] == "joint_pos"
    assert list(ep.cameras) == rehearsal.world.camera_names  # the sim's names: camera_0..
    assert ep.success is take.success  # the operator judged the end state and pressed s / f
    actions, proprio = store.actions(ep.index), store.proprio(ep.index)
    assert actions.shape == (ep.length, 7) and ep.length > 100
    # checklist 5: the recorded grippers span 0..1 after the calibration
    assert actions[:, 6].min() < 0.05 and actions[:, 6].max() > 0.95
    # the puppet's fingers open fully and close (on the pencil, if it grasped it)
    assert proprio[:, 6].min() < 0.5 and proprio[:, 6].max() > 0.9
    # the operator took the leaders off the start pose, as a person does (within the sim
    # collector's home jitter, one servo tick of rounding aside), and the puppet went there
    off = np.abs(actions[0, :6] - np.asarray(START_POSE_RAD))
    assert 0.002 < off.max() <= HOME_JITTER_RAD + 0.002, off
    assert np.abs(proprio[0, :6] - actions[0, :6]).max() < 0.01
    # the puppet followed the leader (50 Hz, a tick or two behind on a busy machine)
    lag = np.abs(proprio[:, :6] - actions[:, :6]).max(axis=1)
    assert np.median(lag) < 0.08, np.median(lag)
    obs = store.read_observation(ep.index, ep.length // 2)
    frame = obs.camera("camera_0")
    assert frame.color.shape == (48, 64, 3) and frame.depth.max() > 0
    K, T = rehearsal.world.camera_truth(0)
    assert np.allclose(frame.K, K) and np.allclose(frame.T_world_camera, T, atol=1e-6)
    # the end effector stayed in the workspace box (table + 2 cm and above)
    ee = rehearsal.world.arm_bases()[0] @ vx300s.forward_kinematics(proprio[:, :6])
    lo, hi = np.array(cfg.safety.workspace_min_m), np.array(cfg.safety.workspace_max_m)
    assert np.all(ee[:, :3, 3] > lo - 0.005) and np.all(ee[:, :3, 3] < hi + 0.005)

    # 9. the safe stop: the simulated arm rests in the sleep pose, every puppet servo limp
    q = rig.sim_joints()[0, :6]
    assert np.abs(q - np.asarray(SLEEP_POSE_RAD)).max() < 0.06, q
    assert not any(s.torque for s in rig.puppet_servos()["left"])
    # squeezing the pencil in current-based position mode latched no overload
    assert not any(s.hardware_error for s in rig.puppet_servos()["left"])
    assert np.abs(q_after_check - np.asarray(SLEEP_POSE_RAD)).max() > 0.3  # it did move

    # 9. `check` again and go: the rig comes back from sleep with the servos set up
    assert rehearsal.robot(["check", "--seconds", "0.5"]) == 0
    assert "check: ok" in capsys.readouterr().out
    steps["check again"] = time.monotonic() - t0 - sum(steps.values())

    # more takes: the table reset to another episode, one record session each (`q` to end)
    (row,) = rehearsal.record_episodes("insert_pencil", [1])
    steps["record seed 1"] = time.monotonic() - t0 - sum(steps.values())
    assert row["rc"] == 0 and row["operator_error"] is None, row
    assert row["seed"] == 1 and row["instance_index"] == 1 and row["length"] > 100
    episodes = EpisodeStore(cfg.episode_store, mode="r").episodes()
    assert [e.meta["episode_id"] for e in episodes][1] == row["episode_id"]
    assert episodes[1].success is row["success"]
    sidecar = (rehearsal.workdir / "sim_episodes.jsonl").read_text().splitlines()
    assert json.loads(sidecar[-1])["instance"]["seed"] == row["instance"]["seed"]
    world = rehearsal.world
    print(
        f"rehearsal checklist: {time.monotonic() - t0:.1f} s, episode {ep.length} steps "
        f"(success {ep.success}, milestones {sorted(take.reached)}), sim rtf "
        f"{world.achieved_rtf():.3f}, slipped {world.slipped_s:.2f} s, renders "
        f"{world.renders} at {1e3 * world.render_s / max(world.renders, 1):.1f} ms; "
        + ", ".join(f"{k} {v:.1f} s" for k, v in steps.items())
    )
