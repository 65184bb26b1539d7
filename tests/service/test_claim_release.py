"""A transport claim ends with its robot (issue 25, item 4).

A real server in this process: zenoh on a loopback port, gRPC on a free port, the real
pipeline of a random checkpoint. Its session idle time is :data:`LONG_IDLE_S`, far beyond
every deadline here, so a robot that is served over the other transport within
:data:`SERVED_S` was let in by its disconnect signal (the zenoh robot's liveliness token
disappearing, the gRPC stream closing), never by the idle expiry. The idle expiry itself,
where no signal comes (a zenoh publisher that declares no token; a gRPC robot making unary
calls only), is checked on a second server whose idle time is :data:`SHORT_IDLE_S`: the
other transport is served no earlier than that after the holder's last admitted frame.

The deadlines are generous polling bounds (a busy 2-core box); nothing waits a fixed time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from gendp_client.grpc_client import GrpcPolicyClient
from gendp_client.policy_client import PolicyClient, ServerError
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import decode, encode
from gendp_protocols.errors import CONFLICT
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk
from gendp_server.service.config import ServerSettings
from gendp_server.service.server import PolicyServer, build_service
from gendp_server.service.transport_claims import TransportClaims

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint, stream_frames
from tests.grpc.conftest import Collector, wait_for

pytestmark = pytest.mark.timeout(300)

LONG_IDLE_S = 600.0
"""The main server's session idle time: no claim expires during a test."""
SHORT_IDLE_S = 4.0
"""The idle-expiry server's session idle time."""
SERVED_S = 60.0
"""How long a robot may take to be served after the other transport's robot left."""
CLOCK_SLACK_S = 0.25
"""Wall-clock measurements against the server's monotonic idle time."""


class ReleaseLog(logging.Handler):
    """The server's ``claim_released`` events: (robot_id, transport, reason)."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.events: list[tuple[str, str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.getMessage() == "claim_released":
            r = vars(record)
            self.events.append((r["robot_id"], r["transport"], r["reason"]))


@dataclass
class Served:
    server: PolicyServer
    port: int
    """The server's zenoh port on 127.0.0.1."""
    log: ReleaseLog

    @property
    def target(self) -> str:
        assert self.server.grpc is not None and self.server.grpc.port is not None
        return f"127.0.0.1:{self.server.grpc.port}"

    def holder(self, robot_id: str) -> str | None:
        return self.server.claims.holder(robot_id)

    def released(self, robot_id: str) -> list[tuple[str, str]]:
        """(transport, reason) of every claim of ``robot_id`` ended by a disconnect."""
        return [(t, why) for r, t, why in list(self.log.events) if r == robot_id]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("claim_release"))


def _serve(checkpoint: Path, server_id: str, idle_s: float) -> Iterator[Served]:
    port = free_port()
    settings = ServerSettings(
        checkpoint=checkpoint,
        server_id=server_id,
        device="cpu",
        zenoh=loopback(port, listen=True),
        grpc_port=0,
        grpc_host="127.0.0.1",
        metrics_port=None,
        warmup_iterations=0,
        max_obs_age_s=30.0,
        session_idle_s=idle_s,
    )
    logger = logging.getLogger("gendp_server.service")
    level, handler = logger.level, ReleaseLog()
    logger.setLevel(logging.INFO)
    logger.addHandler(handler)
    server = build_service(settings)
    server.start()
    try:
        yield Served(server, port, handler)
    finally:
        server.stop()
        logger.removeHandler(handler)
        logger.setLevel(level)


@pytest.fixture(scope="module")
def served(checkpoint: Path) -> Iterator[Served]:
    yield from _serve(checkpoint, "claims", LONG_IDLE_S)


@pytest.fixture(scope="module")
def short_idle(checkpoint: Path) -> Iterator[Served]:
    yield from _serve(checkpoint, "claims-idle", SHORT_IDLE_S)


def _zenoh_robot(session: zenoh.Session, robot_id: str, col: Collector) -> PolicyClient:
    client = PolicyClient(session, robot_id, on_chunk=col.on_chunk, on_error=col.on_error)
    client.connect(timeout_s=30)
    return client


def _grpc_robot(s: Served, robot_id: str, col: Collector) -> GrpcPolicyClient:
    client = GrpcPolicyClient(s.target, robot_id, on_chunk=col.on_chunk, on_error=col.on_error)
    client.connect(timeout_s=30)
    return client


def _stream_until_served(client: object, col: Collector, episode_id: str) -> float:
    """Stream at 10 Hz until a chunk comes back (at most :data:`SERVED_S`); returns the
    seconds that took. Refusals meanwhile must be ``conflict`` and nothing else."""
    t0 = time.monotonic()
    n = len(col.chunks)
    source = FrameSource(client.robot_id, episode_id=episode_id)  # type: ignore[attr-defined]
    stream_frames([(client, source)], 0.0, hz=10, until=lambda: len(col.chunks) > n,
                  max_seconds=SERVED_S)  # fmt: skip
    took = time.monotonic() - t0
    assert len(col.chunks) > n, f"not served within {SERVED_S} s: {col.errors[-3:]}"
    assert {e.code for e in col.errors} <= {CONFLICT}, col.errors
    return took


def _infer_refused(client: PolicyClient | GrpcPolicyClient, holder: str) -> None:
    """A unary request for ``client``'s robot is refused: another transport holds it."""
    with pytest.raises(ServerError) as e:
        client.infer(FrameSource(client.robot_id, episode_id="probe").next(), timeout_s=30)
    assert e.value.error.code == CONFLICT, e.value.error
    assert f"over {holder}" in e.value.error.message, e.value.error


# ---------------------------------------------------------------- (1), (2): both ways


def test_zenoh_robot_closes_its_session_then_grpc_is_served(served: Served) -> None:
    robot = "cr-z2g"
    zcol, gcol = Collector(), Collector()
    with open_session(loopback(served.port)) as session:
        z = _zenoh_robot(session, robot, zcol)
        _stream_until_served(z, zcol, "ep-zenoh")
        assert served.holder(robot) == "zenoh"
        z.close()
    g = _grpc_robot(served, robot, gcol)
    try:
        took = _stream_until_served(g, gcol, "ep-grpc")
        assert served.holder(robot) == "grpc"
    finally:
        g.close()
    assert took < SERVED_S < LONG_IDLE_S  # the token's disappearance, not the idle expiry
    assert served.released(robot)[:1] == [("zenoh", "token_gone")], served.released(robot)
    assert {c.robot_id for c in gcol.chunks} == {robot} and not zcol.errors


def test_grpc_stream_closes_then_zenoh_is_served(served: Served) -> None:
    robot = "cr-g2z"
    gcol, zcol = Collector(), Collector()
    g = _grpc_robot(served, robot, gcol)
    try:
        _stream_until_served(g, gcol, "ep-grpc")
        assert served.holder(robot) == "grpc"
    finally:
        g.close()  # cancels the stream
    with open_session(loopback(served.port)) as session:
        z = _zenoh_robot(session, robot, zcol)
        try:
            took = _stream_until_served(z, zcol, "ep-zenoh")
            assert served.holder(robot) == "zenoh"
        finally:
            z.close()
    assert took < SERVED_S < LONG_IDLE_S  # the stream's end, not the idle expiry
    assert served.released(robot)[:1] == [("grpc", "stream_closed")], served.released(robot)
    assert not gcol.errors


# ---------------------------------------------------------------- (3): no signal, idle expiry


def test_zenoh_publisher_without_token_keeps_its_claim_until_idle(short_idle: Served) -> None:
    """Raw puts on the obs key (no PolicyClient, so no liveliness token): when they stop,
    nothing tells the server, and gRPC is served only after the idle time."""
    robot = "cr-raw"
    keys = Keys()
    source = FrameSource(robot, episode_id="ep-raw")
    put_ns: dict[int, int] = {}
    answered: list[int] = []
    lock = threading.Lock()

    def on_chunk(sample: zenoh.Sample) -> None:
        chunk = decode(sample.payload.to_bytes(), expect=ActionChunk)
        with lock:
            answered.append(chunk.obs_seq)

    with open_session(loopback(short_idle.port)) as session:
        sub = session.declare_subscriber(keys.actions(robot), on_chunk)
        deadline = time.monotonic() + SERVED_S
        while time.monotonic() < deadline and len(answered) < 2:
            obs = source.next()
            put_ns[obs.seq] = time.time_ns()
            session.put(keys.obs(robot), encode(obs))
            time.sleep(0.1)
        assert answered, f"no chunk within {SERVED_S} s"
        assert short_idle.holder(robot) == "zenoh"
        with lock:
            # this frame was admitted (it was answered), no earlier than it was put
            last_admitted_ns = put_ns[max(answered)]
        gcol = Collector()
        g = _grpc_robot(short_idle, robot, gcol)
        try:
            _stream_until_served(g, gcol, "ep-grpc")
            served_ns = gcol.received_ns[0]
            assert short_idle.released(robot) == []  # no signal: nothing was released
        finally:
            g.close()
        sub.undeclare()
    waited_s = (served_ns - last_admitted_ns) / 1e9
    assert waited_s >= SHORT_IDLE_S - CLOCK_SLACK_S, (waited_s, gcol.errors[:2])


def test_unary_grpc_calls_keep_their_claim_until_idle(short_idle: Served) -> None:
    """A gRPC robot that only calls ``Infer``: a call returning (and the channel closing)
    releases nothing; zenoh is served only after the idle time."""
    robot = "cr-unary"
    g = GrpcPolicyClient(short_idle.target, robot)
    g.connect(timeout_s=30)
    source = FrameSource(robot, episode_id="ep-unary")
    last_start_ns = 0
    try:
        for _ in range(3):
            last_start_ns = time.time_ns()
            g.infer(source.next(), timeout_s=30)
        assert short_idle.holder(robot) == "grpc"
    finally:
        g.close()
    zcol = Collector()
    with open_session(loopback(short_idle.port)) as session:
        z = _zenoh_robot(session, robot, zcol)
        try:
            _stream_until_served(z, zcol, "ep-zenoh")
            assert short_idle.released(robot) == []
        finally:
            z.close()
    waited_s = (zcol.received_ns[0] - last_start_ns) / 1e9
    assert waited_s >= SHORT_IDLE_S - CLOCK_SLACK_S, (waited_s, zcol.errors[:2])
    assert all("over grpc" in e.message for e in zcol.errors), zcol.errors[:2]


# ---------------------------------------------------------------- (4): only its own claim


def test_a_zenoh_robot_leaving_releases_only_its_own_claim(served: Served) -> None:
    """Zenoh robots A and B stream; a zenoh client for E, an id gRPC holds, is refused and
    leaves; then A leaves. gRPC A is served; B stays zenoh's and E stays gRPC's."""
    a, b, e = "cr-za", "cr-zb", "cr-ge"
    acol, bcol, ecol, intruder_col, ga_col = (Collector() for _ in range(5))
    ge = _grpc_robot(served, e, ecol)
    try:
        _stream_until_served(ge, ecol, "ep-e")
        with open_session(loopback(served.port)) as session:
            za, zb = _zenoh_robot(session, a, acol), _zenoh_robot(session, b, bcol)
            _stream_until_served(za, acol, "ep-a")
            _stream_until_served(zb, bcol, "ep-b")
            intruder = _zenoh_robot(session, e, intruder_col)
            _infer_refused(intruder, "grpc")
            intruder.close()  # E's zenoh token goes first: E's gRPC claim must stay
            za.close()  # A's token next (the same subscriber sees both, in this order)
            ga = _grpc_robot(served, a, ga_col)
            try:
                _stream_until_served(ga, ga_col, "ep-a-grpc")
                assert served.holder(a) == "grpc"
                gb = GrpcPolicyClient(served.target, b)
                try:
                    gb.connect(timeout_s=30)
                    _infer_refused(gb, "zenoh")
                finally:
                    gb.close()
                assert served.holder(b) == "zenoh" and served.holder(e) == "grpc"
                assert served.released(b) == [] and served.released(e) == []
                _stream_until_served(zb, bcol, "ep-b")  # B is still served
                late = _zenoh_robot(session, e, Collector())
                _infer_refused(late, "grpc")
                late.close()
            finally:
                ga.close()
            zb.close()
        _stream_until_served(ge, ecol, "ep-e")  # E is still served over gRPC
    finally:
        ge.close()
    assert not acol.errors and not bcol.errors and not ecol.errors


def test_a_grpc_stream_closing_releases_only_its_own_claim(served: Served) -> None:
    """gRPC robots C and D stream; a gRPC stream for F, an id zenoh holds, is refused and
    closes; then C's stream closes. Zenoh C is served; D stays gRPC's and F zenoh's."""
    c, d, f = "cr-gc", "cr-gd", "cr-zf"
    ccol, dcol, fcol, intruder_col, zc_col = (Collector() for _ in range(5))
    with open_session(loopback(served.port)) as session:
        zf = _zenoh_robot(session, f, fcol)
        try:
            _stream_until_served(zf, fcol, "ep-f")
            gc, gd = _grpc_robot(served, c, ccol), _grpc_robot(served, d, dcol)
            try:
                _stream_until_served(gc, ccol, "ep-c")
                _stream_until_served(gd, dcol, "ep-d")
                intruder = _grpc_robot(served, f, intruder_col)
                source = FrameSource(f, episode_id="evil")
                deadline = time.monotonic() + SERVED_S
                while not intruder_col.errors and time.monotonic() < deadline:
                    intruder.publish(source.next())
                    wait_for(lambda: bool(intruder_col.errors), 0.1)
                assert intruder_col.errors, "the intruding stream got no answer"
                assert {x.code for x in intruder_col.errors} == {CONFLICT}
                intruder.close()  # its stream admitted nothing: F's zenoh claim stays
                gc.close()
                zc = _zenoh_robot(session, c, zc_col)
                try:
                    _stream_until_served(zc, zc_col, "ep-c-zenoh")
                    assert served.holder(c) == "zenoh"
                    zd = _zenoh_robot(session, d, Collector())
                    _infer_refused(zd, "grpc")
                    zd.close()
                    assert served.holder(d) == "grpc" and served.holder(f) == "zenoh"
                    assert served.released(d) == [] and served.released(f) == []
                    _stream_until_served(gd, dcol, "ep-d")  # D is still served
                    _stream_until_served(zf, fcol, "ep-f")  # and F
                finally:
                    zc.close()
            finally:
                gd.close()
        finally:
            zf.close()
    assert not intruder_col.chunks
    assert not ccol.errors and not dcol.errors and not fcol.errors


def test_a_release_ends_only_its_own_transports_claim() -> None:
    claims = TransportClaims(idle_s=60.0)
    claims.admit("r", "zenoh", now=0.0)
    assert not claims.release("r", "grpc", now=1.0)  # gRPC's disconnect: zenoh keeps r
    assert claims.holder("r", now=1.0) == "zenoh"
    assert not claims.release("other", "zenoh", now=1.0)
    assert claims.release("r", "zenoh", now=1.0)
    claims.admit("r", "grpc", now=1.5)  # at once, not after 60 s
    assert claims.holder("r", now=1.5) == "grpc"
    claims.admit("s", "zenoh", now=0.0)
    assert not claims.release("s", "zenoh", now=61.0)  # had expired already
