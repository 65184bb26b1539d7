"""ActionScheduler with explicit times: interpolation, dropping the past, expiry, blending."""

from __future__ import annotations

import numpy as np
import pytest
from gendp_client.scheduling import ActionScheduler, IncompatibleChunk
from gendp_protocols import ActionChunk, ServerInfo

S = 1_000_000_000  # ns per second
T0 = 1_000 * S


def chunk(
    values: np.ndarray | list[float],
    start_s: float,
    capture_s: float | None = None,
    dt: float = 0.1,
    dim: int = 7,
    space: str = "joint_pos",
    expires_s: float | None = None,
) -> ActionChunk:
    """A chunk whose action i is ``values[i]`` in every dimension."""
    v = np.asarray(values, dtype=np.float32)
    actions = np.repeat(v[:, None], dim, axis=1)
    capture = start_s - dt if capture_s is None else capture_s
    return ActionChunk(
        robot_id="r",
        obs_seq=0,
        obs_capture_time_ns=T0 + round(capture * S),
        start_time_ns=T0 + round(start_s * S),
        dt=dt,
        actions=actions,
        action_space=space,
        expires_time_ns=None if expires_s is None else T0 + round(expires_s * S),
    )


def at(s: float) -> int:
    return T0 + round(s * S)


def test_interpolates_linearly_between_steps_at_50hz() -> None:
    sched = ActionScheduler(mode="latest")
    sched.add(chunk([0.0, 1.0, 3.0, 6.0], start_s=0.0))
    ticks = [i * 0.02 for i in range(16)]  # 50 Hz over 0.3 s
    got = [sched.action_at(at(t))[0] for t in ticks]
    want = np.interp(ticks, [0.0, 0.1, 0.2, 0.3], [0.0, 1.0, 3.0, 6.0])
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert sched.action_at(at(0.05)).shape == (7,)
    assert sched.action_at(at(0.05)).dtype == np.float32


def test_holds_before_the_first_action_and_after_the_last() -> None:
    sched = ActionScheduler(mode="latest")
    assert sched.action_at(at(0.0)) is None
    assert sched.last_hold_reason == "no_chunk"
    sched.add(chunk([1.0, 2.0], start_s=0.5, capture_s=0.4))
    assert sched.action_at(at(0.45)) is None
    assert sched.last_hold_reason == "not_started"
    assert sched.action_at(at(0.6))[0] == pytest.approx(2.0)
    assert sched.action_at(at(0.61)) is None  # past the last action: dropped
    assert sched.last_hold_reason == "exhausted"
    assert sched.num_chunks == 0
    assert sched.hold_counts() == {"no_chunk": 1, "not_started": 1, "exhausted": 1}


def test_drops_chunks_whose_time_has_passed_and_keeps_newer() -> None:
    sched = ActionScheduler(mode="ensemble")
    sched.add(chunk([1.0, 1.0, 1.0], start_s=0.0))  # ends at 0.2
    sched.add(chunk([5.0] * 6, start_s=0.1))  # ends at 0.6
    assert sched.num_chunks == 2
    assert sched.action_at(at(0.3))[0] == pytest.approx(5.0)  # the old one is gone
    assert sched.num_chunks == 1
    assert sched.counters["dropped_exhausted"] == 1


def test_holds_when_the_newest_chunk_is_stale() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=0.5)
    sched.add(chunk(np.arange(20.0), start_s=0.1, capture_s=0.0))  # covers 0.1 .. 2.0
    assert sched.action_at(at(0.45)) is not None
    assert sched.action_at(at(0.55)) is None  # observation is 0.55 s old
    assert sched.last_hold_reason == "stale"
    sched.add(chunk(np.arange(20.0), start_s=0.6, capture_s=0.5))  # fresh information
    assert sched.action_at(at(0.7))[0] == pytest.approx(1.0)


def test_expiry_disabled_runs_the_chunk_to_its_end() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    sched.add(chunk(np.arange(20.0), start_s=0.1, capture_s=0.0))
    assert sched.action_at(at(1.9))[0] == pytest.approx(18.0)


def test_honours_expires_time_of_a_chunk_not_yet_started() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    sched.add(chunk([1.0] * 10, start_s=0.0, expires_s=0.25))
    assert sched.action_at(at(0.3)) is None  # never started before its expiry
    assert sched.last_hold_reason == "expired"
    assert sched.counters["dropped_expired"] == 1

    sched.add(chunk([2.0] * 10, start_s=1.0, capture_s=0.95, expires_s=1.05))
    assert sched.action_at(at(1.02))[0] == pytest.approx(2.0)  # started in time
    assert sched.action_at(at(1.5))[0] == pytest.approx(2.0)  # so it runs on


def test_ensemble_weights_follow_act() -> None:
    k = 0.5
    sched = ActionScheduler(mode="ensemble", ensemble_k=k, expiry_s=None)
    values = [0.0, 10.0, 40.0]  # oldest first, all cover t = 0.3
    for i, v in enumerate(values):
        sched.add(chunk([v] * 10, start_s=0.1 * i, capture_s=0.1 * i - 0.05))
    w = np.exp(-k * np.arange(3))
    want = float((w * values).sum() / w.sum())
    assert sched.action_at(at(0.3))[0] == pytest.approx(want, rel=1e-6)
    # the oldest gets the largest weight: the blend sits below the plain mean
    assert want < np.mean(values)


def test_ensemble_orders_by_observation_time_not_arrival() -> None:
    k = 1.0
    sched = ActionScheduler(mode="ensemble", ensemble_k=k, expiry_s=None)
    sched.add(chunk([100.0] * 10, start_s=0.2, capture_s=0.15))  # newer obs, arrives first
    sched.add(chunk([0.0] * 10, start_s=0.0, capture_s=0.0))  # older obs, arrives late
    w = np.exp(-k * np.arange(2))
    want = float((w * [0.0, 100.0]).sum() / w.sum())
    assert sched.action_at(at(0.3))[0] == pytest.approx(want, rel=1e-6)


def test_ensemble_with_one_chunk_is_the_chunk() -> None:
    sched = ActionScheduler(mode="ensemble")
    sched.add(chunk([2.0, 4.0], start_s=0.0))
    assert sched.action_at(at(0.05))[0] == pytest.approx(3.0)


def test_latest_chunk_wins_where_it_covers_the_time() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    sched.add(chunk([1.0] * 10, start_s=0.0, capture_s=-0.1))
    sched.add(chunk([7.0] * 10, start_s=0.3, capture_s=0.2))
    assert sched.action_at(at(0.25))[0] == pytest.approx(1.0)  # newest not started yet
    assert sched.action_at(at(0.35))[0] == pytest.approx(7.0)
    # a late-arriving chunk for an older observation does not take over
    sched.add(chunk([-3.0] * 10, start_s=0.1, capture_s=0.0))
    assert sched.action_at(at(0.4))[0] == pytest.approx(7.0)


def test_refuses_other_action_space_or_dimension() -> None:
    sched = ActionScheduler()
    sched.add(chunk([0.0], start_s=0.0, dim=14))
    with pytest.raises(IncompatibleChunk, match="action_space"):
        sched.add(chunk([0.0], start_s=0.0, dim=20, space="ee_pose"))
    with pytest.raises(IncompatibleChunk, match="actions: chunk has dimension 7"):
        sched.add(chunk([0.0], start_s=0.0, dim=7))
    assert sched.counters["refused"] == 2
    assert sched.num_chunks == 1


def test_for_server_fixes_space_dim_and_horizon() -> None:
    info = ServerInfo(server_id="s", state="ready", action_space="ee_pose", action_dim=20)
    sched = ActionScheduler.for_server(info, mode="latest", expiry_s=None, tail=0)
    assert (sched.action_space, sched.action_dim, sched.horizon) == ("ee_pose", 20, 8)
    sched.add(chunk(np.arange(16.0), start_s=0.0, dim=20, space="ee_pose"))
    assert sched.action_at(at(0.7))[0] == pytest.approx(7.0)
    assert sched.action_at(at(0.75)) is None  # only the first 8 actions are executed
    with pytest.raises(IncompatibleChunk):
        sched.add(chunk([0.0], start_s=0.0, dim=14))
    # by default the rest of the server's chunk (16 - 8) is the tail
    assert ActionScheduler.for_server(info).tail == info.chunk_horizon - info.action_horizon


def test_tail_goes_on_along_the_plan_while_the_next_chunk_is_late() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None, horizon=4, tail=3)
    sched.add(chunk(np.arange(10.0), start_s=0.0))  # 0..3 executed, 4..6 the tail
    assert sched.action_at(at(0.3))[0] == pytest.approx(3.0)
    assert sched.planned_until_ns() == at(0.3)  # the cadence sees the executed part only
    assert sched.action_at(at(0.45))[0] == pytest.approx(4.5)  # late: the tail
    assert sched.counters["tail_actions"] == 1
    # a new chunk covering the time takes over from the tail at once
    sched.add(chunk([20.0] * 8, start_s=0.4, capture_s=0.35))
    assert sched.action_at(at(0.5))[0] == pytest.approx(20.0)
    # past its executed part the newest chunk's tail, never the older one's
    assert sched.action_at(at(0.75))[0] == pytest.approx(20.0)
    assert sched.counters["tail_actions"] == 2
    assert sched.action_at(at(1.2)) is None  # past every tail: hold
    assert sched.hold_counts() == {"exhausted": 1}


def test_tail_never_blends_into_an_executed_part() -> None:
    sched = ActionScheduler(mode="ensemble", ensemble_k=0.0, expiry_s=None, horizon=4, tail=4)
    sched.add(chunk([0.0] * 8, start_s=0.0, capture_s=-0.1))
    sched.add(chunk([10.0] * 8, start_s=0.2, capture_s=0.1))
    # at 0.45 the first chunk is in its tail, the second executes: the second alone
    assert sched.action_at(at(0.45))[0] == pytest.approx(10.0)
    # at 0.25 both execute: the ensemble of the two
    assert sched.action_at(at(0.25))[0] == pytest.approx(5.0)
    with pytest.raises(ValueError, match="tail"):
        ActionScheduler(tail=2)  # a tail needs a horizon


def test_reset_forgets_chunks() -> None:
    sched = ActionScheduler(mode="latest")
    sched.add(chunk([1.0] * 4, start_s=0.0))
    sched.reset()
    assert sched.action_at(at(0.1)) is None
    assert sched.last_hold_reason == "no_chunk"


def test_bad_settings_name_the_setting() -> None:
    with pytest.raises(ValueError, match="mode"):
        ActionScheduler(mode="average")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="expiry_s"):
        ActionScheduler(expiry_s=0)
    with pytest.raises(ValueError, match="action_space"):
        ActionScheduler(action_space="torque")
