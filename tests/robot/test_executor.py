"""The 50 Hz executor on the fake arms: execution, refusals, holds, emergency stop."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from gendp_protocols.messages import ActionChunk
from gendp_robot.config import SLEEP_POSE_RAD
from gendp_robot.estop import EStop
from gendp_robot.runner import build_executor, wait_for

from .test_safety import BASES


def make_chunk(
    q0: np.ndarray, deltas: np.ndarray, dt: float = 0.1, lead_s: float = 0.05, **kw
) -> ActionChunk:
    """Chunk of len(deltas) steps: q0 + delta_i on the waist of the left arm."""
    now = time.time_ns()
    a = np.tile(q0, (len(deltas), 1))
    a[:, 0] += deltas
    fields = dict(
        robot_id="r",
        obs_seq=1,
        obs_capture_time_ns=now,
        start_time_ns=now + round(lead_s * 1e9),
        dt=dt,
        actions=a.astype(np.float32),
        action_space="joint_pos",
    )
    fields.update(kw)
    return ActionChunk(**fields)


@pytest.fixture
def executor(fake_cfg, rig):
    estop = EStop(hold_s=0.2)
    alive = {"server": True}
    ex = build_executor(fake_cfg, rig, BASES, estop, server_alive=lambda: alive["server"])
    ex.alive = alive
    ex.start()
    yield ex
    ex.stop()


def test_executes_interpolated_chunk(executor) -> None:
    q0 = executor.present_state()
    deltas = np.linspace(0.02, 0.16, 8)
    assert executor.admit_now(make_chunk(q0, deltas))
    time.sleep(0.1 + 0.1 * 4)
    mid = executor.command.copy()
    assert 0.02 < mid[0] - q0[0] < 0.16  # interpolating, not jumping to the end
    assert wait_for(lambda: abs(executor.present_state()[0] - (q0[0] + 0.16)) < 0.01, 2.0)
    assert executor.executed_ticks >= 30  # 0.7 s of chunk at 50 Hz
    assert np.allclose(executor.present_state()[1:], q0[1:], atol=0.01)


def test_jump_chunk_refused_and_arm_holds(executor, caplog) -> None:
    q0 = executor.present_state()
    deltas = np.array([0.01, 0.02, 1.2, 1.2])  # waist swings the gripper ~0.5 m in one step
    assert not executor.admit_now(make_chunk(q0, deltas))
    assert executor.refusals.snapshot()["ee_jump"] == 1
    assert "ee_jump" in caplog.text
    time.sleep(0.3)
    assert np.allclose(executor.present_state(), q0, atol=0.005)
    assert executor.refusals.snapshot().get("hold_no_chunk", 0) > 5


def test_step_past_joint_change_limit_is_clamped(executor) -> None:
    q0 = executor.present_state()
    # A 0.09 rad step (small enough for the 0.1 m gate) due at the chunk's first control
    # tick: the limiter caps it at 0.05 rad per tick, and the next tick completes it.
    c = make_chunk(q0, np.full(10, 0.09), dt=0.02)
    assert executor.admit_now(c)
    assert wait_for(lambda: executor.refusals.snapshot().get("max_joint_step", 0) >= 1, 1.0)
    assert wait_for(lambda: abs(executor.command[0] - (q0[0] + 0.09)) < 1e-6, 1.0)
    assert executor.refusals.snapshot()["max_joint_step"] == 1


def test_expired_chunk_holds(executor) -> None:
    q0 = executor.present_state()
    now = time.time_ns()
    c = make_chunk(q0, np.linspace(0.05, 0.4, 8), lead_s=0.2, expires_time_ns=now + 50_000_000)
    assert executor.admit_now(c)  # admitted, but it expires before its first action is due
    time.sleep(0.6)
    holds = executor.scheduler.hold_counts()
    assert holds.get("expired", 0) > 0
    assert executor.executed_ticks == 0
    assert np.allclose(executor.present_state(), q0, atol=0.005)


def test_stale_chunk_holds(executor) -> None:
    q0 = executor.present_state()
    old = time.time_ns() - 3_000_000_000  # observation 3 s old: past chunk_expiry_s = 1 s
    c = make_chunk(q0, np.linspace(0.05, 0.4, 8), obs_capture_time_ns=old)
    executor.admit_now(c)
    time.sleep(0.3)
    assert executor.scheduler.hold_counts().get("stale", 0) > 0
    assert executor.executed_ticks == 0
    assert np.allclose(executor.present_state(), q0, atol=0.005)


def test_lost_server_holds_mid_chunk(executor) -> None:
    q0 = executor.present_state()
    assert executor.admit_now(make_chunk(q0, np.linspace(0.02, 0.3, 15)))
    time.sleep(0.4)
    executor.alive["server"] = False
    assert wait_for(lambda: executor.refusals.snapshot().get("hold_server_lost", 0) >= 2, 2.0)
    held = executor.command.copy()
    time.sleep(0.4)
    assert np.array_equal(executor.command, held)
    assert abs(executor.present_state()[0] - held[0]) < 0.005
    assert held[0] - q0[0] < 0.2  # stopped well before the chunk's end
    assert executor.refusals.snapshot()["hold_server_lost"] > 10
    assert executor.scheduler.num_chunks == 0  # chunks of a lost server are dropped


def at_sleep(q: np.ndarray, tol: float = 0.06) -> bool:
    sleep = np.asarray(SLEEP_POSE_RAD)
    return bool(np.all(np.abs(q.reshape(-1, 7)[:, :6] - sleep) <= tol))


def watch(executor, stop_when, timeout_s: float = 20.0) -> list[tuple[float, np.ndarray, bool]]:
    """(time, present state, torque on) samples until ``stop_when()``."""
    samples = []
    deadline = time.monotonic() + timeout_s
    while not stop_when() and time.monotonic() < deadline:
        samples.append((time.monotonic(), executor.present_state(), not executor.torque_disabled))
        time.sleep(0.05)
    samples.append((time.monotonic(), executor.present_state(), not executor.torque_disabled))
    return samples


def test_estop_signal_moves_to_sleep_pose_then_disables_torque(executor, rig) -> None:
    estop = executor.estop
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGUSR1, signal.SIGUSR2)}
    try:
        estop.install_signal_handlers()
        q0 = executor.present_state()
        assert not at_sleep(q0)
        assert executor.admit_now(make_chunk(q0, np.linspace(0.02, 0.3, 15)))
        time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGUSR1)
        assert wait_for(lambda: estop.triggered, 1.0)
        assert estop.reason == "signal SIGUSR1" and not estop.hard
        samples = watch(executor, lambda: executor.torque_disabled)
        assert executor.torque_disabled, "the safe stop never reached the sleep pose"
        # Torque was on the whole way; it went off only once the arms rested in sleep.
        assert all(on for _, _, on in samples[:-1])
        assert at_sleep(samples[-1][1])
        assert not rig.puppet_torque().any()  # read back from the servos
        # Bounded speed: no joint faster than the stop speed (plus servo lag and sampling).
        speed = executor.stopper.step_rad * 50.0
        for (t0, a, _), (t1, b, _) in zip(samples, samples[1:]):
            assert np.abs(b - a).max() <= speed * (t1 - t0) + 0.05
        executor.join(1.0)
        assert not executor.running
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def test_second_stop_is_a_hard_stop(executor, rig) -> None:
    estop = executor.estop
    estop.trigger("key x")
    time.sleep(0.5)
    assert not executor.torque_disabled  # the safe stop is moving the arms
    estop.trigger("key x")
    assert estop.hard
    assert wait_for(lambda: executor.torque_disabled, 1.0)
    assert not at_sleep(executor.present_state())  # torque off where the arm was
    assert not rig.puppet_torque().any()


def test_bus_errors_skip_ticks_then_safe_stop(executor, fake_hw, rig) -> None:
    # rig's fake chains belong to fake_hw's network
    chain = fake_hw.fake_network.chains[fake_hw.config.arms[0].puppet.port]
    chain.drop_replies = 2  # two lost status packets: a read and its retry
    assert wait_for(lambda: executor.bus_errors >= 1, 1.0)
    time.sleep(0.2)
    assert executor.running and not executor.estop.triggered
    assert executor.refusals.snapshot()["bus_error"] >= 1
    chain.drop_replies = 10_000  # the cable is gone
    assert wait_for(lambda: executor.estop.triggered, 5.0)
    assert "bus errors in a row" in executor.estop.reason and not executor.estop.hard
    time.sleep(0.5)
    assert not executor.torque_disabled  # never torque off without knowing where the arm is
    chain.drop_replies = 0  # the cable is back: the safe stop finishes
    assert wait_for(lambda: executor.torque_disabled, 20.0)
    assert at_sleep(executor.present_state())
    assert not rig.puppet_torque().any()


@pytest.mark.parametrize("drop", [0.01, 0.05])
def test_random_drops_never_stop_execution(fake_cfg, rig, fake_hw, drop: float) -> None:
    for chain in fake_hw.fake_network.chains.values():
        chain.drop_probability = drop
    # Each lost reply costs the SDK's ~34 ms timeout, so ticks run late: no chunk expiry
    # here, this test is about the drops.
    ex = build_executor(fake_cfg, rig, BASES, EStop(), expiry_s=None)
    ex.start()
    try:
        q0 = ex.present_state()
        assert ex.admit_now(make_chunk(q0, np.linspace(0.02, 0.16, 8)))
        # A late tick near the chunk's end may skip its last interpolated step, so
        # progress is checked, not the exact end point.
        assert wait_for(lambda: ex.present_state()[0] - q0[0] > 0.12, 5.0)
        assert ex.executed_ticks >= 20
        assert ex.running and not ex.estop.triggered
    finally:
        ex.stop()


def test_overload_stops_the_run_naming_the_motor(executor, fake_hw) -> None:
    arm = fake_hw.config.arms[1]
    elbow = fake_hw.fake_network.chains[arm.puppet.port].servos[arm.puppet.ids[2]]
    elbow.latch_error(0x20)
    assert wait_for(lambda: executor.hardware_fault is not None, 3.0)
    assert "right puppet id 4 (elbow): overload" in executor.hardware_fault
    assert "power-cycle" in executor.hardware_fault
    assert executor.estop.triggered and "overload" in executor.estop.reason


@pytest.mark.parametrize("execute_tail", [True, False])
def test_a_late_next_chunk_runs_on_the_tail_not_a_hold(fake_cfg, rig, execute_tail) -> None:
    """A 12-step chunk of which 4 are the executed horizon: with no newer chunk the arm goes
    on along steps 4..11 (the tail) instead of stopping at step 3."""
    fake_cfg.control.execute_tail = execute_tail
    ex = build_executor(fake_cfg, rig, BASES, EStop(), horizon=4, tail=8)
    ex.start()
    try:
        q0 = ex.present_state()
        deltas = np.linspace(0.01, 0.12, 12)
        assert ex.admit_now(make_chunk(q0, deltas, dt=0.05))
        time.sleep(0.05 + 0.05 * 12 + 0.2)
        reached = ex.present_state()[0] - q0[0]
        tail = ex.scheduler.counters["tail_actions"]
        holds = ex.scheduler.hold_counts().get("exhausted", 0)
    finally:
        ex.stop()
    if execute_tail:
        assert reached == pytest.approx(0.12, abs=0.015)  # to the chunk's last step
        assert tail >= 15  # 7 steps x 2.5 ticks
    else:
        assert reached == pytest.approx(0.04, abs=0.015)  # held at the horizon's end
        assert tail == 0 and holds > 0
