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


def _first_chunk_in_hand(delay_s: float) -> tuple[ActionScheduler, ChunkRequests]:
    """History at 0, the request at 0.08 s, its 8-step chunk (plan until 0.64 s) answered."""
    sched = ActionScheduler(mode="latest", expiry_s=None)
    req = ChunkRequests(DT, obs_horizon=2, chunk_span_s=7 * DT, threshold=0.5)
    assert [req.use(k * 80 * MS, sched, delay_s) for k in (0, 1)] == ["history", "request"]
    sched.add(_chunk(80 * MS))
    req.answered(80 * MS)
    return sched, req


def test_first_request_follows_its_history_frame_then_waits_for_the_answer() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    req = ChunkRequests(DT, obs_horizon=2, chunk_span_s=7 * DT, timeout_s=1.0)
    # nothing planned: a request is due, but never without the frame before it
    assert req.use(0, sched, 0.1) == "history"
    assert req.use(80 * MS, sched, 0.1) == "request"
    # in flight: the next frames are not sent (no plan, but one request at a time)
    assert [req.use(k * 80 * MS, sched, 0.1) for k in (2, 3)] == ["skip", "skip"]


def test_cadence_over_a_chunk_history_then_request_when_half_used() -> None:
    """A chunk spans 7 steps (0.56 s); threshold 0.5 -> lead 0.28 s: with a 0.1 s delay the
    request is due once 0.28 s or less of the plan is left, the frame before it is history."""
    sched, req = _first_chunk_in_hand(0.1)
    assert req.lead_s(0.1) == pytest.approx(0.28)
    # plan ends at 0.64 s: left 0.48, 0.40, 0.32 -> skip, skip, history; 0.24 -> request
    got = [req.use(k * 80 * MS, sched, 0.1) for k in range(2, 7)]
    assert got == ["skip", "skip", "history", "request", "skip"]
    assert req.counts == {"request": 2, "skip": 3, "history": 2}


def test_the_history_frame_is_sent_while_the_request_is_still_in_flight() -> None:
    """A delay longer than a frame: the answer to the request in flight is expected
    ``delay`` after it, with a chunk span of plan, so the frame before the next request is
    sent as history although no answer has arrived yet."""
    sched = ActionScheduler(mode="latest", expiry_s=None)
    req = ChunkRequests(DT, obs_horizon=2, chunk_span_s=7 * DT, threshold=0.5)
    delay = 0.3  # lead = max(0.28, 0.38) = 0.38
    assert [req.use(k * 80 * MS, sched, delay) for k in (0, 1)] == ["history", "request"]
    sched.add(_chunk(80 * MS))  # plan until 0.64 s, but not answered yet: still in flight
    # expected answer at 0.38 s; 0.40 s leaves 0.24 <= 0.38 -> the frame at 0.32 is history
    got = [req.use(k * 80 * MS, sched, delay) for k in (2, 3, 4)]
    assert got == ["skip", "skip", "history"]
    req.answered(80 * MS)
    assert req.use(5 * 80 * MS, sched, delay) == "request"  # its history frame went at 0.32


def test_a_request_never_goes_without_its_history_frame() -> None:
    """The delay estimate jumped: a request is due at once although the frame before was
    not sent; this frame goes as history and the request follows one frame later."""
    sched, req = _first_chunk_in_hand(0.1)
    assert [req.use(k * 80 * MS, sched, 0.1) for k in (2, 3)] == ["skip", "skip"]
    # 0.32 s left, the estimate now 0.4 s (lead 0.48): due, but 0.24 s was not sent
    assert [req.use(k * 80 * MS, sched, 0.4) for k in (4, 5)] == ["history", "request"]


def test_a_long_delay_asks_earlier() -> None:
    """lead = delay + one frame when that is longer than threshold x span."""
    sched, req = _first_chunk_in_hand(0.4)
    assert req.lead_s(0.4) == pytest.approx(0.48)
    assert req.use(160 * MS, sched, 0.4) == "request"  # 0.48 s left (0.08 s sent before)


def test_an_unanswered_request_times_out_and_is_asked_again() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    req = ChunkRequests(DT, obs_horizon=2, chunk_span_s=7 * DT, timeout_s=0.3)
    assert [req.use(k * 80 * MS, sched, 0.1) for k in (0, 1)] == ["history", "request"]
    # in flight until 0.38 s; at 0.32 the next frame (0.40) will be due: history
    assert [req.use(k * 80 * MS, sched, 0.1) for k in (2, 3, 4)] == ["skip", "skip", "history"]
    assert req.use(400 * MS, sched, 0.1) == "request"  # 0.32 s without an answer
    req.answered(80 * MS)  # a late answer to the first request does not end the second
    assert req.use(480 * MS, sched, 0.1) == "skip"


def test_for_server_and_bad_settings() -> None:
    with pytest.raises(ValueError, match="threshold"):
        ChunkRequests(DT, 2, 0.5, threshold=1.5)
    with pytest.raises(ValueError, match="timeout_s"):
        ChunkRequests(DT, 2, 0.5, timeout_s=0)
