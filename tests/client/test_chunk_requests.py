"""The request cadence of asynchronous execution (gendp_client.ChunkRequests): a request when
the plan in hand runs low and none is in flight, the history frames before it, nothing
otherwise; a lost answer does not stop the requests."""

from __future__ import annotations

import numpy as np
import pytest
from gendp_client import ActionScheduler, ChunkRequests
from gendp_protocols import ActionChunk

MS = 1_000_000
DT = 0.08  # frame interval and chunk step


def _chunk(capture_ns: int, n: int = 8) -> ActionChunk:
    return ActionChunk(
        robot_id="r",
        obs_seq=0,
        obs_capture_time_ns=capture_ns,
        start_time_ns=capture_ns,
        dt=DT,
        actions=np.zeros((n, 7), np.float32),
        action_space="joint_pos",
    )


def test_first_frame_requests_then_waits_for_the_answer() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    req = ChunkRequests(DT, obs_horizon=2, chunk_span_s=7 * DT, timeout_s=1.0)
    assert req.use(0, sched, 0.1) == "request"
    # in flight: the next frames are not sent (no plan, but one request at a time)
    assert [req.use(k * 80 * MS, sched, 0.1) for k in (1, 2)] == ["skip", "skip"]


def test_cadence_over_a_chunk_history_then_request_when_half_used() -> None:
    """A chunk spans 7 steps (0.56 s); threshold 0.5 -> lead 0.28 s: with a 0.1 s delay the
    request is due once 0.28 s or less of the plan is left, the frame before it is history."""
    sched = ActionScheduler(mode="latest", expiry_s=None)
    req = ChunkRequests(DT, obs_horizon=2, chunk_span_s=7 * DT, threshold=0.5)
    assert req.lead_s(0.1) == pytest.approx(0.28)
    assert req.use(0, sched, 0.1) == "request"
    sched.add(_chunk(0))
    req.answered(0)
    # plan ends at 0.56 s: left 0.48, 0.40, 0.32 -> skip, skip, history; 0.24 -> request
    got = [req.use(k * 80 * MS, sched, 0.1) for k in range(1, 6)]
    assert got == ["skip", "skip", "history", "request", "skip"]
    assert req.counts == {"request": 2, "skip": 3, "history": 1}


def test_a_long_delay_asks_earlier() -> None:
    """lead = delay + one frame when that is longer than threshold x span."""
    sched = ActionScheduler(mode="latest", expiry_s=None)
    req = ChunkRequests(DT, obs_horizon=2, chunk_span_s=7 * DT, threshold=0.5)
    assert req.lead_s(0.4) == pytest.approx(0.48)
    req.use(0, sched, 0.4)
    sched.add(_chunk(0))
    req.answered(0)
    assert req.use(80 * MS, sched, 0.4) == "request"  # 0.48 s left


def test_an_unanswered_request_times_out_and_is_asked_again() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    req = ChunkRequests(DT, obs_horizon=2, chunk_span_s=7 * DT, timeout_s=0.3)
    assert req.use(0, sched, 0.1) == "request"
    assert req.use(160 * MS, sched, 0.1) == "skip"  # in flight until 0.3 s
    assert req.use(240 * MS, sched, 0.1) == "history"  # the timeout ends before the next
    assert req.use(320 * MS, sched, 0.1) == "request"  # 0.32 s without an answer
    req.answered(0)  # a late answer to the first request does not end the second
    assert req.use(400 * MS, sched, 0.1) == "skip"


def test_for_server_and_bad_settings() -> None:
    from gendp_protocols import ServerInfo

    fields = ServerInfo.model_fields
    assert {"obs_horizon", "obs_interval_s", "action_horizon", "dt"} <= set(fields)
    with pytest.raises(ValueError, match="threshold"):
        ChunkRequests(DT, 2, 0.5, threshold=1.5)
    with pytest.raises(ValueError, match="timeout_s"):
        ChunkRequests(DT, 2, 0.5, timeout_s=0)
