"""The injected-delay experiment setting (issue 25 item 3): off by default, set by flag or
env, shown in the info reply (zenoh and gRPC), the metrics and each chunk's timings, and
every chunk is sent no sooner than that long after it was built, while the worker serves
on. A real server in this process on zenoh loopback (random-weight checkpoint)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_protocols.messages import ActionChunk, Error, ServerInfo
from gendp_protocols.rpc.convert import info_from_pb, info_to_pb
from gendp_server import cli
from gendp_server.service.config import ServerSettings
from gendp_server.service.server import build_service
from gendp_server.service.worker import DelayedReplies
from pydantic import ValidationError

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint
from tests.service.test_frame_path import _settings

pytestmark = pytest.mark.timeout(300)


def test_delay_setting_flag_env_default(tmp_path: Path, monkeypatch) -> None:
    parse = cli._parser().parse_args
    default = cli._settings(parse(["serve", "--checkpoint", str(tmp_path)]), True)
    assert default.inject_delay_ms == 0.0  # off unless asked for
    st = cli._settings(
        parse(["serve", "--checkpoint", str(tmp_path), "--inject-delay-ms", "250"]), True
    )
    assert st.inject_delay_ms == 250.0
    monkeypatch.setenv("GENDP_SERVER_INJECT_DELAY_MS", "120")
    assert ServerSettings(checkpoint=tmp_path).inject_delay_ms == 120.0
    for bad in (-1.0, float("nan"), 1e9):
        with pytest.raises(ValidationError):
            ServerSettings(checkpoint=tmp_path, inject_delay_ms=bad)


def test_server_info_fields_round_trip_over_grpc() -> None:
    info = ServerInfo(server_id="s", state="ready", prefix_mode="rtc", inject_delay_ms=200.0)
    back = info_from_pb(info_to_pb(info))
    assert (back.prefix_mode, back.inject_delay_ms) == ("rtc", 200.0)
    old = ServerInfo(server_id="s", state="ready")  # a server that does not say
    assert (old.prefix_mode, old.inject_delay_ms) == ("", 0.0)


class _Sink:
    transport = "test"

    def __init__(self) -> None:
        self.got: list[tuple[float, int]] = []
        self.errors: list[Error] = []
        self.cond = threading.Condition()

    def chunk(self, chunk: ActionChunk) -> None:
        if chunk.obs_seq == 99:
            raise RuntimeError("cannot send this one")
        with self.cond:
            self.got.append((time.monotonic(), chunk.obs_seq))
            self.cond.notify_all()

    def error(self, error: Error) -> None:
        with self.cond:
            self.errors.append(error)
            self.cond.notify_all()


def _chunk(seq: int) -> ActionChunk:
    import numpy as np

    return ActionChunk(
        robot_id="r", obs_seq=seq, obs_capture_time_ns=1, start_time_ns=1, dt=0.1,
        actions=np.zeros((4, 7), np.float32), action_space="joint_pos",
    )  # fmt: skip


def test_delayed_replies_hold_each_chunk_in_order_and_flush_on_stop() -> None:
    delayed = DelayedReplies(0.3)
    sink = _Sink()
    t0 = time.monotonic()
    for seq in (1, 99, 2):
        delayed.send(sink, _chunk(seq))  # type: ignore[arg-type]
    with sink.cond:
        assert sink.cond.wait_for(lambda: len(sink.got) == 2 and sink.errors, 30)
    assert [s for _, s in sink.got] == [1, 2]
    assert min(t for t, _ in sink.got) - t0 >= 0.3  # never sooner than the delay
    assert sink.errors[0].seq == 99 and sink.errors[0].field == "deliver"  # that robot only
    delayed.send(sink, _chunk(3))  # type: ignore[arg-type]
    delayed.stop()  # what is still held is sent at once, not lost
    assert [s for _, s in sink.got] == [1, 2, 3]


def test_served_chunks_arrive_after_the_injected_delay(tmp_path: Path) -> None:
    checkpoint = make_checkpoint(tmp_path)
    port = free_port()
    delay_ms = 300.0
    settings = _settings(checkpoint, port).model_copy(update={"inject_delay_ms": delay_ms})
    server = build_service(settings)
    server.start()
    try:
        src = FrameSource("robot-d")
        with open_session(loopback(port)) as session:
            client = PolicyClient(session, "robot-d")
            info = client.wait_ready(60)
            assert info.inject_delay_ms == delay_ms and info.prefix_mode == "inpaint"
            for _ in range(2):
                obs = src.next()
                chunk = client.infer(obs, timeout_s=60)
                round_trip_ms = (time.time_ns() - obs.capture_time_ns) / 1e6
                assert round_trip_ms >= delay_ms
                assert chunk.timings["injected_delay"] == delay_ms
            assert client.delay.estimate_s() * 1e3 >= delay_ms
            client.close()
        gauge = server.metrics.registry.get_sample_value("gendp_inject_delay_seconds")
        assert gauge == pytest.approx(delay_ms / 1e3)
    finally:
        server.stop()
