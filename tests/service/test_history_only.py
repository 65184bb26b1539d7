"""``Observation.history_only`` (protocol 1.1): kept in the history, never answered.

A real server in this process (zenoh on a loopback port and gRPC on a free port) with the
real pipeline of a random checkpoint, wrapped to record which frames each forward saw. A
frame published history-only gets no chunk and no forward, and is the older frame of the
history of the next inferred chunk; a frame without the flag (also one encoded the way a
1.0 client does, with no ``history_only`` key at all) still gets its chunk.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import msgpack
import numpy as np
import pytest
import zenoh
from gendp_client.grpc_client import GrpcPolicyClient
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import encode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk, Observation
from gendp_protocols.rpc.convert import observation_to_pb
from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
from gendp_server.service.config import ServerSettings
from gendp_server.service.pipeline import FrameFeatures
from gendp_server.service.server import PolicyServer, build_service

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint

pytestmark = pytest.mark.timeout(240)

QUIET_S = 1.5
"""How long to watch for a chunk that must not come (a chunk takes well under this)."""


class SeqRecording:
    """The real pipeline; records the seq of every featurized frame and, per forward, the
    seqs of the history it was given (oldest first)."""

    def __init__(self, inner: CheckpointPipeline) -> None:
        self.inner = inner
        self.spec = inner.spec
        self._seq_of: dict[int, tuple[str, int]] = {}
        self.featurized: list[tuple[str, int]] = []
        self.histories: list[list[tuple[str, int]]] = []
        self.lock = threading.Lock()

    def compute_frames(self, observations: list[Observation]) -> list[FrameFeatures]:
        out = self.inner.compute_frames(observations)
        with self.lock:
            for obs, f in zip(observations, out):
                self._seq_of[id(f)] = (obs.robot_id, obs.seq)
                self.featurized.append((obs.robot_id, obs.seq))
        return out

    def predict(self, histories: list[list[FrameFeatures]]) -> np.ndarray:
        with self.lock:
            for h in histories:
                self.histories.append([self._seq_of[id(f)] for f in h])
        return self.inner.predict(histories)

    def forwards_for(self, robot: str) -> list[list[int]]:
        with self.lock:
            return [[s for _, s in h] for h in self.histories if h[-1][0] == robot]


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[PolicyServer, int]]:
    ckpt = make_checkpoint(tmp_path_factory.mktemp("history_only"))
    pipe = SeqRecording(CheckpointPipeline.load(ckpt, "cpu"))
    port, grpc_port = free_port(), free_port()
    settings = ServerSettings(
        checkpoint=ckpt,
        server_id="history-only",
        device="cpu",
        zenoh=loopback(port, listen=True),
        grpc_port=grpc_port,
        grpc_host="127.0.0.1",
        metrics_port=None,
        warmup_iterations=0,
        max_obs_age_s=30.0,
    )
    server = build_service(settings, pipe)  # type: ignore[arg-type]
    server.start()
    try:
        yield server, port
    finally:
        server.stop()


def _pipe(server: PolicyServer) -> SeqRecording:
    assert isinstance(server.pipeline, SeqRecording)
    return server.pipeline


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


class Inbox:
    def __init__(self) -> None:
        self.chunks: list[ActionChunk] = []
        self.lock = threading.Lock()

    def on_chunk(self, chunk: ActionChunk) -> None:
        with self.lock:
            self.chunks.append(chunk)

    def seqs(self) -> list[int]:
        with self.lock:
            return [c.obs_seq for c in self.chunks]


def _check_history_then_infer(server: PolicyServer, client, inbox: Inbox, robot: str) -> None:  # noqa: ANN001
    """Publish a history-only frame, infer interval later; the forward saw both."""
    pipe = _pipe(server)
    spec = pipe.spec
    assert spec.obs_horizon == 2, spec.obs_horizon
    source = FrameSource(robot, episode_id=f"ep-{robot}")
    t0 = time.time_ns()
    interval_ns = int(spec.obs_interval_s * 1e9)

    first = source.next(t0)  # seq 0: the history frame of the first request
    client.publish(first, history_only=True)
    assert _wait(lambda: server.registry.session(robot) is not None, 30), "frame never admitted"
    session = server.registry.session(robot)
    assert _wait(lambda: any(f.seq == first.seq for f in session.ring), 30)
    assert session.pending is None  # nothing waits to be served

    request = source.next(t0 + interval_ns)
    chunk = client.infer(request, timeout_s=60)
    assert chunk.obs_seq == request.seq
    assert pipe.forwards_for(robot) == [[first.seq, request.seq]], pipe.forwards_for(robot)
    time.sleep(QUIET_S)
    assert first.seq not in inbox.seqs(), "a history-only frame was answered with a chunk"

    # a frame without the flag still gets its chunk, streamed
    streamed = source.next(t0 + 2 * interval_ns)
    client.publish(streamed)
    assert _wait(lambda: streamed.seq in inbox.seqs(), 60), inbox.seqs()
    forwards = pipe.forwards_for(robot)
    assert forwards[-1] == [request.seq, streamed.seq], forwards
    # exactly one forward per answered frame; none ends with (or runs for) the history frame
    assert len(forwards) == 2 and all(h[-1] != first.seq for h in forwards), forwards


def test_history_only_over_zenoh(served: tuple[PolicyServer, int]) -> None:
    server, port = served
    robot = "hist-zenoh"
    with open_session(loopback(port)) as session:
        inbox = Inbox()
        client = PolicyClient(session, robot, on_chunk=inbox.on_chunk)
        try:
            client.connect(timeout_s=30)
            _check_history_then_infer(server, client, inbox, robot)
        finally:
            client.close()


def test_history_only_over_grpc(served: tuple[PolicyServer, int]) -> None:
    server, _ = served
    assert server.grpc is not None
    robot = "hist-grpc"
    inbox = Inbox()
    target = f"127.0.0.1:{server.settings.grpc_port}"
    client = GrpcPolicyClient(target, robot, on_chunk=inbox.on_chunk)
    try:
        client.connect(timeout_s=30)
        _check_history_then_infer(server, client, inbox, robot)
    finally:
        client.close()


def _as_v1_0(obs: Observation) -> bytes:
    """``obs`` as a 1.0 client encodes it: version 1.0 and no ``history_only`` key."""
    body = msgpack.unpackb(encode(obs), raw=False)
    del body["history_only"]
    body["v"] = "1.0"
    return msgpack.packb(body, use_bin_type=True)


def test_a_1_0_frame_still_gets_a_chunk_over_zenoh(served: tuple[PolicyServer, int]) -> None:
    server, port = served
    robot = "old-zenoh"
    keys = Keys()
    source = FrameSource(robot, episode_id="ep-old")
    got: list[int] = []
    with open_session(loopback(port)) as session:
        sub = session.declare_subscriber(
            keys.actions(robot),
            lambda s: got.append(msgpack.unpackb(s.payload.to_bytes())["obs_seq"]),
        )
        pub = session.declare_publisher(
            keys.obs(robot), congestion_control=zenoh.CongestionControl.BLOCK
        )
        sent: list[int] = []
        for _ in range(60):  # until the subscriber is matched and a frame arrives
            obs = source.next()
            sent.append(obs.seq)
            pub.put(_as_v1_0(obs))
            if _wait(lambda: bool(got), 1.0):
                break
        assert got and got[0] in sent, (got, sent)
        sub.undeclare()
        pub.undeclare()
    assert any(h[-1] == got[0] for h in _pipe(server).forwards_for(robot))


def test_a_1_0_proto_frame_reads_as_not_history_only() -> None:
    source = FrameSource("old-grpc")
    m = observation_to_pb(source.next())
    m.protocol_version = "1.0"
    m.ClearField("history_only")  # what a client built from the 1.0 proto sends
    from gendp_protocols.rpc.convert import observation_from_pb

    assert observation_from_pb(m).history_only is False
    m.history_only = True
    assert observation_from_pb(m).history_only is True


def test_history_only_survives_the_codec() -> None:
    from gendp_protocols.codec import decode

    obs = FrameSource("codec").next().model_copy(update={"history_only": True})
    assert decode(encode(obs), expect=Observation).history_only is True
    assert decode(_as_v1_0(obs), expect=Observation).history_only is False
