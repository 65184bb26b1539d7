"""End to end over zenoh loopback: a client sends an observation with a committed prefix
(protocol 1.2) and gets a chunk that reproduces it; without one, today's chunk.

A real server in this process (peer mode, multicast scouting off, tcp/127.0.0.1 on a free
port) serves a random-weight checkpoint with ``prefix.mode = inpaint``; the client is
``PolicyClient`` with its ``ActionScheduler`` building the prefix from the chunk it holds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.scheduling import ActionScheduler
from gendp_client.session import loopback, open_session
from gendp_server import cli
from gendp_server.service.config import PrefixSettings
from gendp_server.service.server import build_service

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint
from tests.service.test_frame_path import _settings

pytestmark = pytest.mark.timeout(300)


def test_client_prefix_is_honoured_over_zenoh(tmp_path: Path) -> None:
    checkpoint = make_checkpoint(tmp_path)
    port = free_port()
    settings = _settings(checkpoint, port).model_copy(
        update={"prefix": PrefixSettings(mode="inpaint")}
    )
    server = build_service(settings)
    server.start()
    try:
        src = FrameSource("robot-p")
        with open_session(loopback(port)) as session:
            client = PolicyClient(session, "robot-p")
            info = client.wait_ready(60)
            sched = ActionScheduler.for_server(info, mode="latest", expiry_s=None)
            first = client.infer(src.next(), timeout_s=60)
            assert first.prefix_steps == 0  # no prefix sent: an unconditioned chunk
            sched.add(first)
            assert client.delay.count == 1
            obs = src.next()
            now = first.start_time_ns + int(2.5 * first.dt * 1e9)
            obs = obs.model_copy(update={"capture_time_ns": now})
            sent = client.with_prefix(obs, sched, now_ns=now)
            p = sent.committed_prefix
            assert p is not None and p.committed_steps is not None
            chunk = client.infer(sent, timeout_s=60)
            client.close()
        assert chunk.prefix_steps > 0
        # every chunk step inside the committed span equals the prefix interpolated there
        times = np.array([chunk.action_time_ns(i) for i in range(len(chunk.actions))])
        # integer nanoseconds: a float64 of a wall-clock time in ns is off by up to 128 ns,
        # which moved a grid-aligned step across the span's edge on some clock values
        p_times = np.array([p.action_time_ns(k) for k in range(len(p.actions))], np.int64)
        tol = round(0.01 * p.dt * 1e9)  # the server's alignment tolerance
        inside = (times >= p_times[0] - tol) & (times <= p_times[p.committed_steps - 1] + tol)
        assert inside.sum() == chunk.prefix_steps
        want = np.stack(
            [np.interp(times[inside], p_times, p.actions[:, j]) for j in range(p.actions.shape[1])],
            axis=1,
        )
        np.testing.assert_allclose(chunk.actions[inside], want, atol=1e-4)
        # the scheduler executes the committed prefix, then the new chunk
        sched.add(chunk)
        assert p.committed_steps >= 2
        np.testing.assert_allclose(sched.action_at(int(p_times[0])), p.actions[0], atol=1e-5)
        after = int(p_times[p.committed_steps - 1]) + tol
        i = int(np.searchsorted(times, after))
        np.testing.assert_allclose(sched.action_at(int(times[i])), chunk.actions[i], atol=1e-5)
    finally:
        server.stop()


def test_prefix_flags_reach_the_settings(tmp_path: Path) -> None:
    args = cli._parser().parse_args(
        ["serve", "--checkpoint", str(tmp_path), "--prefix-mode", "rtc", "--prefix-beta", "3",
         "--prefix-decay-steps", "4"]
    )  # fmt: skip
    st = cli._settings(args, need_checkpoint=True)
    assert (st.prefix.mode, st.prefix.beta, st.prefix.decay_steps) == ("rtc", 3.0, 4)
    default = cli._settings(
        cli._parser().parse_args(["serve", "--checkpoint", str(tmp_path)]), True
    )
    assert default.prefix.mode == "inpaint"
