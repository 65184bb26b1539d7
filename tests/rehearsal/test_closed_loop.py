"""``gendp-robot run`` closed loop on the simulated ALOHA against a real server subprocess.

The server serves a random-weight tiny checkpoint (dt 40 ms) for the rig's 2 cameras at 64x48 whose
joint normalizer spans +-0.04 rad around ALOHA's start pose (where the simulated arm
starts): its chunks pass the 0.1 m gate and are executed by the bridge's 50 Hz executor
on the simulated joints. A random policy does not do the task: the strict end-state check
is evaluated and reported, not required. Faults in the loop: a camera unplugged (hold,
reconnect, go on), the server killed (hold), then the safe stop to the sleep pose.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_protocols.robot import vx300s
from gendp_rehearsal.session import Rehearsal
from gendp_robot.config import SLEEP_POSE_RAD, RobotConfig
from gendp_robot.estop import EStop
from gendp_robot.runner import PolicyRunner, wait_for

from tests.e2e.server_fixture import ServerProcess

from .conftest import CENTRE, FPS, SPAN_RAD, make_world, rig_server

pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    with rig_server(tmp_path_factory.mktemp("rehearsal_server"), "rehearsal-server") as proc:
        yield proc


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory: pytest.TempPathFactory, server: ServerProcess):
    world = make_world(seed=1)
    world.start()
    try:
        r = Rehearsal(world, tmp_path_factory.mktemp("rehearsal_rig"), fps=FPS)
        cfg = r.config()
        cfg.zenoh = loopback(server.port)
        cfg.dump(r.config_path)
        yield r
    finally:
        world.stop()
    assert world.error is None, world.error


def _in_box(rehearsal: Rehearsal, cfg: RobotConfig) -> bool:
    ee = rehearsal.world.arm_bases()[0] @ vx300s.forward_kinematics(
        rehearsal.rig.sim_joints()[0, :6]
    )
    lo, hi = np.array(cfg.safety.workspace_min_m), np.array(cfg.safety.workspace_max_m)
    return bool(np.all(ee[:3, 3] >= lo) and np.all(ee[:3, 3] <= hi))


def test_gendp_robot_run_on_the_simulated_rig(rehearsal: Rehearsal, server, capsys) -> None:
    q0 = rehearsal.rig.sim_joints()[0].copy()
    t0 = time.monotonic()
    argv = ["run", "--duration", "8", "--connect-timeout", "90"]
    assert rehearsal.robot(argv) == 0, server.log_tail()
    wall = time.monotonic() - t0
    out = capsys.readouterr().out
    m = re.search(r"(\d+) observations, (\d+) chunks \((\d+) admitted\), (\d+) executed ticks", out)
    assert m, out
    observations, chunks, admitted, ticks = map(int, m.groups())
    assert observations >= 5 and chunks >= 2 and admitted >= 1 and ticks >= 20, out
    timing = re.search(r"control loop: (.*)", out).group(1)
    q = rehearsal.rig.sim_joints()[0]
    # the chunks moved the simulated arm, within the policy's box (+ the approach from
    # where it started) and the workspace
    assert np.abs(q[:6] - q0[:6]).max() > 0.002
    assert np.abs(q[:6] - CENTRE[:6]).max() < SPAN_RAD + 0.05, q
    cfg = rehearsal.config()
    assert _in_box(rehearsal, cfg)
    judged = rehearsal.world.judge_end_state()
    assert judged == {"strict": False, "gendp_criterion": False}  # a random policy
    refusals = re.search(r"refusals/holds: (.*)", out).group(1)
    print(
        f"rehearsal run: {wall:.1f} s, {observations} obs, {chunks} chunks ({admitted} "
        f"admitted), {ticks} ticks; control loop {timing}; refusals/holds {refusals}; "
        f"end state {judged}; sim rtf {rehearsal.world.achieved_rtf():.3f}"
    )


def test_evaluate_judges_each_seed_through_gendp_robot_run(
    rehearsal: Rehearsal, server, tmp_path
) -> None:
    """``gendp-rehearsal evaluate``'s loop: reset to each seed, ``gendp-robot run --json``,
    the task's checks on the scene it left, the table ``gendp-sim eval`` writes."""
    from gendp_rehearsal.evaluate import evaluate

    # 6 s a seed: on a loaded machine the first chunk can take a second or two to arrive,
    # and at least 20 of the ticks after it must execute chunk actions
    table = evaluate(rehearsal, "insert_pencil", [3, 4], "train", 6.0, tmp_path, 90.0)
    assert table["episodes"] == 2 and table["failed_runs"] == []
    assert table["success"]["n"] == 2 and len(table["success"]["ci95"]) == 2
    assert set(table["milestones"]) == {"lifted", "upright", "in_hole", "released"}
    rows = table["per_episode"]
    assert [r["seed"] for r in rows] == [3, 4]
    task = rehearsal.world.env.task
    assert [r["instance_index"] for r in rows] == [
        task.instance_for_episode("train", s)[0] for s in (3, 4)
    ]
    for r in rows:  # each seed ran its own session through the bridge, chunks executed
        run = r["run"]
        assert run["chunks_admitted"] >= 1 and run["executed_ticks"] >= 20, run
        assert run["timing"]["ticks"] > 100 and run["timing"]["tick_p99_ms"] > 0
        assert run["frame_uses"]["request"] >= 1
        assert 0 < run["frame_age_ms"]["p50"] <= run["latency_ms"]["p50"]
        assert r["workspace_samples"] > 10 and r["outside_workspace"] == 0
    assert table["executor"]["ticks"] == sum(r["run"]["timing"]["ticks"] for r in rows)
    assert (tmp_path / "REPORT.md").read_text().startswith("# insert_pencil (train)")
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 2


def test_faults_in_the_loop_camera_unplugged_server_killed_then_safe_stop(
    rehearsal: Rehearsal, server: ServerProcess
) -> None:
    """Runs last in this module: it kills the server."""
    cfg = rehearsal.config()
    hw = rehearsal.rig.hardware(cfg)
    rig, cams = hw.arms(), hw.cameras()
    rig.connect(leaders=False)
    cams.start()
    session = open_session(cfg.zenoh)
    client = PolicyClient(session, cfg.robot_id, accept_action_spaces=["joint_pos"])
    estop = EStop()
    runner = PolicyRunner(cfg, rig, cams, client, hw.T_world_base(), estop)
    result: dict = {}
    th = threading.Thread(target=lambda: result.update(summary=runner.run(240.0, 90.0)))
    th.start()
    in_box = []
    watching = threading.Event()

    def watch_box() -> None:  # the arm never leaves the workspace box
        while not watching.is_set():
            in_box.append(_in_box(rehearsal, cfg))
            time.sleep(0.05)

    watcher = threading.Thread(target=watch_box, daemon=True)
    watcher.start()
    try:
        assert wait_for(
            lambda: runner.executor is not None and runner.executor.executed_ticks > 20, 90.0
        ), server.log_tail()

        # a camera unplugged mid-episode: no observation sent, the arm holds, the capture
        # restarts the device once it is back, observations go on
        device = hw.fake_cameras.opened[cfg.cameras[1].serial]
        device.unplugged = True
        # (the other camera may be late now and then on a loaded machine: wait until this
        # one's newest frame is surely too old before counting)
        too_old = cfg.cameras[1].max_frame_age_s + 0.2
        assert wait_for(lambda: cams.captures[1].frame_age_s() > too_old, 20.0)
        assert wait_for(lambda: runner.executor.paused == "camera_stale", 20.0)
        time.sleep(0.3)  # an observation assembled just before is published by now
        sent = runner.observations
        assert wait_for(
            lambda: runner.executor.refusals.snapshot().get("hold_camera_stale", 0) > 10, 20.0
        )
        assert runner.observations == sent
        held = runner.executor.command.copy()
        time.sleep(0.3)
        assert np.array_equal(runner.executor.command, held)
        assert wait_for(lambda: cams.captures[1].error is not None, 30.0)
        device.unplugged = False
        assert wait_for(lambda: runner.executor.paused is None, 30.0)
        assert cams.captures[1].reconnects >= 1
        assert wait_for(lambda: runner.observations > sent, 20.0)

        # the server killed mid-episode: the arm holds still where it is
        server.kill()
        assert wait_for(
            lambda: runner.executor.refusals.snapshot().get("hold_server_lost", 0) > 5, 20.0
        )
        held = runner.executor.command.copy()
        time.sleep(0.5)
        assert np.array_equal(runner.executor.command, held)
        sim_held = rehearsal.rig.sim_joints()[0, :6]
        assert np.abs(sim_held - held[:6]).max() < 0.02  # the simulated arm is there

        # then the operator's safe stop: to the sleep pose, torque off once resting
        estop.trigger("test: server lost")
        th.join(60.0)
        assert not th.is_alive()
        s = result["summary"]
        assert s.torque_disabled and not rig.puppet_torque().any()
        q = rehearsal.rig.sim_joints()[0, :6]
        assert np.abs(q - np.asarray(SLEEP_POSE_RAD)).max() < 0.06, q
        assert s.stale_camera_skips > 0 and s.chunks_admitted >= 1
        watching.set()
        watcher.join(2.0)
        assert in_box and all(in_box)
        print(
            f"rehearsal faults: {s.observations} obs, {s.chunks_received} chunks, refusals "
            f"{s.refusals}, control loop {s.timing.line()}"
        )
    finally:
        watching.set()
        if th.is_alive():
            estop.trigger_hard("test failed")
            th.join(10.0)
        client.close()
        session.close()
        cams.stop()
        rig.close()
