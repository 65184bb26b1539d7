"""Real-time chunking on the client: the scheduler commits to a prefix, sends it, executes it,
then the new chunk from its first step after the prefix; the delay is p90 of round trips."""

from __future__ import annotations

import numpy as np
import pytest
from gendp_client.scheduling import ActionScheduler, DelayEstimator
from gendp_protocols import ActionChunk

S = 1_000_000_000
DT = 0.1


def _chunk(capture_ns: int, actions: np.ndarray, seq: int = 0) -> ActionChunk:
    return ActionChunk(
        robot_id="r",
        obs_seq=seq,
        obs_capture_time_ns=capture_ns,
        start_time_ns=capture_ns,
        dt=DT,
        actions=actions.astype(np.float32),
        action_space="joint_pos",
        expires_time_ns=capture_ns + 5 * S,
    )


def test_delay_estimator_is_a_high_percentile_of_recent_round_trips() -> None:
    d = DelayEstimator(window=10, percentile=90, default_s=0.25)
    assert d.estimate_s() == 0.25
    for ms in [100] * 8 + [400, 500]:
        d.record(ms / 1000)
    assert 0.39 < d.estimate_s() < 0.5
    for _ in range(10):
        d.record(0.1)  # the old ones leave the window
    assert d.estimate_s() == pytest.approx(0.1)
    d.record_chunk(_chunk(S, np.zeros((3, 7))), S + 200_000_000)
    assert d.count == 10


def test_commit_prefix_then_execute_it_then_the_new_chunk() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    assert sched.commit_prefix(S, 0.3) is None  # nothing scheduled: send no prefix
    old = np.arange(15)[:, None] * np.ones((1, 7))  # action k = k
    sched.add(_chunk(S, old))
    now = S + 250_000_000  # between old steps 2 and 3
    p = sched.commit_prefix(now, 0.3)
    assert p is not None
    # from the old chunk's last step at or before now (2) to its first at or after now+0.3 (6)
    assert p.start_time_ns == S + 200_000_000 and p.dt == pytest.approx(DT)
    assert p.committed_steps == 5 and p.delay_ms == pytest.approx(300)
    np.testing.assert_allclose(p.actions[:, 0], np.arange(2, 15))  # + the plan's tail
    assert sched.committed_until_ns == S + 600_000_000
    # the new chunk (captured at now) arrives; it disagrees with the prefix everywhere
    new = 100 + np.arange(15)[:, None] * np.ones((1, 7))
    sched.add(_chunk(now, new, seq=1))
    for t in (now, S + 400_000_000, S + 600_000_000):
        np.testing.assert_allclose(sched.action_at(t)[0], (t - S) / 1e8, atol=1e-4)  # prefix
    t = S + 650_000_000  # after the prefix: the new chunk (its step 4 is at now + 0.4 s)
    np.testing.assert_allclose(sched.action_at(t)[0], 100 + (t - now) / 1e8, atol=1e-4)
    assert sched.committed_until_ns is None
    assert sched.counters["prefix_actions"] == 3


def test_without_a_prefix_the_scheduler_is_unchanged() -> None:
    sched = ActionScheduler(mode="latest", expiry_s=None)
    sched.add(_chunk(S, np.zeros((15, 7))))
    sched.add(_chunk(S + 250_000_000, np.ones((15, 7)), seq=1))
    assert sched.action_at(S + 300_000_000)[0] == 1.0
