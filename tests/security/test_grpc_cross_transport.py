"""No cross-transport sessions: a robot id is served over one transport at a time.

The probe of issue 20 against a real ``gendp-server serve`` on loopback with gRPC in
plaintext (the default beside a plain zenoh): a zenoh robot streams while a gRPC client
claims its id, with a new episode id on every frame. The gRPC frames are refused with
``conflict`` naming zenoh, and the zenoh robot's chunks and episode are untouched. And the
other way round: a gRPC robot's id cannot be fed over zenoh. Settings-level checks of the
safe defaults (listen address, insecure override) are at the end.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest
from gendp_client.grpc_client import GrpcPolicyClient
from gendp_client.policy_client import PolicyClient, ServerError
from gendp_client.session import loopback, open_session
from gendp_protocols.errors import CONFLICT
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc import gendp_v1_pb2_grpc as pb_grpc
from gendp_protocols.rpc.convert import info_from_pb
from gendp_server.service.config import load_settings
from gendp_server.service.grpc_security import (
    GrpcSecurityError,
    check_exposure,
    grpc_listen_host,
)
from gendp_server.service.transport_claims import TransportClaims

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, ServerProcess, make_checkpoint
from tests.grpc.conftest import Collector, wait_for
from tests.security.conftest import SERVER, Lab

ZEN, GRP = "xt-zen", "xt-grpc"


@pytest.fixture(scope="module")
def plain_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    root = tmp_path_factory.mktemp("xt")
    proc = ServerProcess(
        make_checkpoint(root / "ckpt"),
        free_port(),
        root / "server.log",
        server_id="xt-server",
        extra_args=["--robots", f"{ZEN},{GRP}"],
    )
    proc.start()
    try:
        proc.wait_ready(timeout_s=120)
        yield proc
    finally:
        assert proc.terminate() == 0, proc.log_tail()


def _target(proc: ServerProcess) -> str:
    assert proc.ready_event is not None
    return f"127.0.0.1:{proc.ready_event['grpc_port']}"


def _counters(proc: ServerProcess) -> dict[str, int]:
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(_target(proc)))
    return dict(info_from_pb(stub.GetInfo(pb.GetInfoRequest(), timeout=10)).counters)


def test_grpc_follows_zenoh_onto_loopback(plain_server: ServerProcess) -> None:
    listening = [e for e in plain_server.events() if e.get("event") == "grpc_listening"]
    assert [e["address"] for e in listening] == [_target(plain_server)]


def test_grpc_client_claiming_a_zenoh_robots_id_is_refused(plain_server: ServerProcess) -> None:
    before = _counters(plain_server)
    zcol, gcol = Collector(), Collector()
    with open_session(loopback(plain_server.port)) as session:
        robot = PolicyClient(session, ZEN, on_chunk=zcol.on_chunk, on_error=zcol.on_error)
        robot.connect(timeout_s=30)
        source = FrameSource(ZEN)
        sent: list[int] = []
        stop = threading.Event()

        def stream() -> None:  # the real robot, 10 Hz, one episode
            while not stop.is_set():
                obs = source.next()
                robot.publish(obs)
                sent.append(obs.seq)
                time.sleep(0.1)

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        assert wait_for(lambda: len(zcol.chunks) >= 2, 60), zcol.errors
        attacker = GrpcPolicyClient(
            _target(plain_server), ZEN, on_chunk=gcol.on_chunk, on_error=gcol.on_error
        )
        evil = FrameSource(ZEN, seed=11)
        attacker.connect(timeout_s=30)
        for i in range(15):  # a new episode id on every frame
            evil.episode_id = f"evil-{i}"
            attacker.publish(evil.next())
            time.sleep(0.1)
        with pytest.raises(ServerError) as e:
            attacker.infer(evil.next(), timeout_s=30)
        assert e.value.error.code == CONFLICT
        assert wait_for(lambda: len(gcol.errors) >= 3, 30), gcol.errors
        n_zen = len(zcol.chunks)
        assert wait_for(lambda: len(zcol.chunks) >= n_zen + 2, 60)  # still served
        stop.set()
        streamer.join(5)
        last = sent[-1]
        assert wait_for(lambda: zcol.chunks[-1].obs_seq == last, 30), (zcol.chunks[-1], last)
        attacker.close()
        robot.close()
    assert not gcol.chunks, "the gRPC side got chunks for the zenoh robot's id"
    assert {err.code for err in gcol.errors} == {CONFLICT}
    assert all("over zenoh" in err.message for err in gcol.errors), gcol.errors[0]
    # nothing of the attacker's reaches the robot: at most a frame of its own that waited
    # past max_obs_age_s on a crowded machine is answered stale, naming that frame
    assert all(e.code == "stale" and e.seq in sent for e in zcol.errors), zcol.errors
    seqs = [c.obs_seq for c in zcol.chunks]
    assert set(seqs) <= set(sent) and seqs == sorted(seqs)
    after = _counters(plain_server)
    assert after.get("episodes", 0) - before.get("episodes", 0) == 1  # the robot's own ep0
    refused = after.get(f"frames_rejected_{CONFLICT}", 0) - before.get(
        f"frames_rejected_{CONFLICT}", 0
    )
    assert refused == len(gcol.errors) + 1  # every stream frame seen and the unary call


def test_zenoh_frames_for_a_grpc_robots_id_are_refused(plain_server: ServerProcess) -> None:
    gcol, zcol = Collector(), Collector()
    robot = GrpcPolicyClient(
        _target(plain_server), GRP, on_chunk=gcol.on_chunk, on_error=gcol.on_error
    )
    robot.connect(timeout_s=30)
    source = FrameSource(GRP)
    robot.publish(source.next())
    assert wait_for(lambda: len(gcol.chunks) >= 1, 60), gcol.errors
    with open_session(loopback(plain_server.port)) as session:
        intruder = PolicyClient(session, GRP, on_chunk=zcol.on_chunk, on_error=zcol.on_error)
        intruder.connect(timeout_s=30)
        evil = FrameSource(GRP, seed=5, episode_id="evil")
        for _ in range(40):  # until its error subscription is up and an error came back
            intruder.publish(evil.next())
            if wait_for(lambda: zcol.errors, 0.2):
                break
        with pytest.raises(ServerError) as e:
            intruder.infer(evil.next(), timeout_s=30)
        assert e.value.error.code == CONFLICT and "over grpc" in e.value.error.message
        intruder.close()
    robot.publish(source.next())
    assert wait_for(lambda: len(gcol.chunks) >= 2, 60), gcol.errors
    robot.close()
    assert zcol.errors and {err.code for err in zcol.errors} == {CONFLICT}
    assert not zcol.chunks and not gcol.errors
    assert {c.robot_id for c in gcol.chunks} == {GRP}


def test_a_claim_expires_with_the_session_idle_time() -> None:
    claims = TransportClaims(idle_s=60.0)
    claims.admit("r", "zenoh", now=0.0)
    with pytest.raises(ValueError, match="over zenoh"):
        claims.admit("r", "grpc", now=59.0)
    claims.admit("r", "zenoh", now=59.0)  # the holder refreshes its claim
    with pytest.raises(ValueError, match="over zenoh"):
        claims.admit("r", "grpc", now=118.0)
    claims.admit("r", "grpc", now=119.5)  # silent for 60 s: the other transport may take it
    assert claims.holder("r", now=120.0) == "grpc"


# ---------------------------------------------------------------- safe defaults (settings)


def _secured(lab: Lab, listen: str, **grpc: object) -> object:
    cert, key = lab.identity(f"server-{SERVER}")
    return load_settings(
        checkpoint=Path("."),
        zenoh={
            "listen": [listen],
            "tls_root_ca": lab.ca(),
            "tls_certificate": cert,
            "tls_private_key": key,
        },
        grpc=grpc,
    )


def test_grpc_listen_host_follows_zenoh() -> None:
    def host(**kw: object) -> str:
        return grpc_listen_host(load_settings(checkpoint=Path("."), **kw))

    assert host() == "0.0.0.0"  # the server's zenoh default listens on every interface
    assert host(zenoh={"listen": ["tcp/127.0.0.1:7447"]}) == "127.0.0.1"
    assert host(zenoh={"listen": ["tls/10.0.0.2:7447"]}) == "10.0.0.2"
    assert host(zenoh={"mode": "client", "listen": [], "connect": ["tcp/r:7447"]}) == "127.0.0.1"
    assert host(zenoh_enabled=False) == "127.0.0.1"
    assert host(zenoh={"listen": ["tcp/127.0.0.1:7447"]}, grpc_host="0.0.0.0") == "0.0.0.0"


def test_plaintext_grpc_beside_secured_zenoh(lab: Lab, caplog: pytest.LogCaptureFixture) -> None:
    st = _secured(lab, "tls/0.0.0.0:7447")
    with pytest.raises(GrpcSecurityError, match="grpc.insecure"):
        check_exposure(st, grpc_listen_host(st))
    check_exposure(st, "127.0.0.1")  # loopback stays allowed
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gendp_server.service.grpc"):
        check_exposure(_secured(lab, "tls/0.0.0.0:7447", insecure=True), "0.0.0.0")
    lines = [r for r in caplog.records if r.name == "gendp_server.service.grpc"]
    assert len(lines) == 1 and lines[0].levelno == logging.WARNING
    assert lines[0].getMessage() == "grpc_security" and lines[0].insecure_override is True
    cert, key = lab.identity(f"server-{SERVER}")
    tls = _secured(lab, "tls/0.0.0.0:7447", tls_certificate=cert, tls_private_key=key,
                   tls_root_ca=lab.ca())  # fmt: skip
    check_exposure(tls, "0.0.0.0")
    # without zenoh security nothing changes for plaintext gRPC (the pre-existing default)
    check_exposure(load_settings(checkpoint=Path(".")), "0.0.0.0")
