"""Streaming over gRPC against a real server subprocess: 30 Hz, two robots, zenoh and gRPC
side by side from the same server, unary Infer, deadlines and a generic health probe."""

from __future__ import annotations

import time

import grpc
import numpy as np
import pytest
from gendp_client.grpc_client import GrpcPolicyClient
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_client.transport import TransportConfig, make_policy_client
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc import gendp_v1_pb2_grpc as pb_grpc
from gendp_protocols.rpc.convert import info_from_pb, observation_to_pb
from grpc_health.v1 import health_pb2, health_pb2_grpc

from tests.e2e.server_fixture import FrameSource, stream_frames
from tests.grpc.conftest import Collector, wait_for

pytestmark = pytest.mark.timeout(120)


def _answered(col: Collector, seq: int) -> bool:
    """``seq`` got its chunk, or (a frame that waited past max_obs_age_s on a crowded
    machine) a ``stale`` Error naming it."""
    with col.lock:
        return (bool(col.chunks) and col.chunks[-1].obs_seq == seq) or any(
            e.code == "stale" and e.seq == seq for e in col.errors
        )


def _check_stream(col: Collector, sent: list[int], robot: str, seconds: float) -> None:
    seqs = [c.obs_seq for c in col.chunks]
    assert len(seqs) >= 0.2 * seconds * 30 / 2, f"{robot}: {len(seqs)} chunks for {len(sent)}"
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), seqs  # never older, no repeats
    assert set(seqs) <= set(sent) and _answered(col, sent[-1]), (seqs[-5:], sent[-5:])
    starts = [c.start_time_ns for c in col.chunks]
    assert all(b > a for a, b in zip(starts, starts[1:])), "chunk times must increase"
    for c in col.chunks:
        assert c.robot_id == robot and c.actions.shape == (15, 14) and c.action_space == "joint_pos"
        assert np.isfinite(c.actions).all() and c.expires_time_ns > c.start_time_ns
    assert all(e.code == "stale" and e.seq in sent for e in col.errors), col.errors


def test_streaming_30hz_two_robots_over_grpc(grpc_server) -> None:
    cols = {r: Collector() for r in ("arm-g1", "arm-g2")}
    clients = []
    for robot, col in cols.items():
        client = GrpcPolicyClient(
            grpc_server.grpc_target, robot, on_chunk=col.on_chunk, on_error=col.on_error
        )
        info = client.connect(timeout_s=15)
        assert info.server_id == "grpc-server" and info.state == "ready"
        clients.append((client, FrameSource(robot, seed=len(clients) * 7)))
    seconds = 3.0
    sent = stream_frames(
        clients,
        seconds,
        until=lambda: all(len(c.chunks) >= 0.2 * seconds * 30 / 2 for c in cols.values()),
    )
    for robot in cols:
        assert wait_for(lambda r=robot: _answered(cols[r], sent[r][-1]), 10), robot
    for client, _ in clients:
        client.close()
    for robot, col in cols.items():
        _check_stream(col, sent[robot], robot, seconds)
    # both robots were served in the same batches at least sometimes, each got its own chunks
    batch = [c.timings["batch_size"] for col in cols.values() for c in col.chunks]
    assert max(batch) >= 2, batch


def test_zenoh_and_grpc_robots_at_once_each_answered_on_its_own_transport(grpc_server) -> None:
    zcol, gcol = Collector(), Collector()
    with open_session(loopback(grpc_server.port)) as session:
        zclient = PolicyClient(session, "arm-z", on_chunk=zcol.on_chunk, on_error=zcol.on_error)
        zclient.connect(timeout_s=15)
        gclient = make_policy_client(
            TransportConfig(kind="grpc", grpc_target=grpc_server.grpc_target),
            "arm-g1",
            on_chunk=gcol.on_chunk,
            on_error=gcol.on_error,
        )
        assert isinstance(gclient, GrpcPolicyClient)
        gclient.connect(timeout_s=15)
        clients = [(zclient, FrameSource("arm-z")), (gclient, FrameSource("arm-g1", seed=3))]
        sent = stream_frames(clients, 2.0)
        assert wait_for(lambda: zcol.chunks and zcol.chunks[-1].obs_seq == sent["arm-z"][-1], 10)
        assert wait_for(lambda: gcol.chunks and gcol.chunks[-1].obs_seq == sent["arm-g1"][-1], 10)
        # unary over both transports for the same robot session state
        chunk = gclient.infer(FrameSource("arm-g1", episode_id="ep0", seed=5).next(), 10)
        assert chunk.robot_id == "arm-g1"
        gclient.close()
        zclient.close()
    assert {c.robot_id for c in zcol.chunks} == {"arm-z"}
    assert {c.robot_id for c in gcol.chunks} == {"arm-g1"}
    # a frame that waited past max_obs_age_s on a loaded box is answered stale, nothing else
    assert all(e.code == "stale" for e in zcol.errors + gcol.errors), zcol.errors + gcol.errors


def test_unary_infer_getinfo_and_deadlines(grpc_server) -> None:
    client = GrpcPolicyClient(grpc_server.grpc_target, "arm-m")
    info = client.connect(timeout_s=15)
    assert tuple(info.image_size) == (120, 160) and info.action_dim == 14
    source = FrameSource("arm-m")
    obs = source.next()
    chunk = client.infer(obs, timeout_s=10)
    assert chunk.obs_seq == obs.seq and chunk.obs_capture_time_ns == obs.capture_time_ns
    assert client.latest_chunk() is chunk

    channel = grpc.insecure_channel(grpc_server.grpc_target)
    stub = pb_grpc.PolicyServiceStub(channel)
    md = (("gendp-robot-id", "arm-m"),)
    before = info_from_pb(stub.GetInfo(pb.GetInfoRequest())).counters
    for _ in range(5):
        with pytest.raises(grpc.RpcError) as e:
            stub.Infer(observation_to_pb(source.next()), timeout=0.002, metadata=md)
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    with pytest.raises(TimeoutError):
        client.infer(source.next(), timeout_s=0.002)
    # the dropped requests never reach the model: the server keeps answering promptly
    t = time.monotonic()
    assert client.infer(source.next(), timeout_s=10).robot_id == "arm-m"
    assert time.monotonic() - t < 5
    after = client.refresh_info().counters
    assert after.get("infer_deadline_dropped", 0) >= before.get("infer_deadline_dropped", 0) + 1
    channel.close()
    client.close()


def test_generic_health_probe_reports_serving_when_ready(grpc_server) -> None:
    with grpc.insecure_channel(grpc_server.grpc_target) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        for service in ("", "gendp.v1.PolicyService"):
            resp = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
            assert resp.status == health_pb2.HealthCheckResponse.SERVING, service
        with pytest.raises(grpc.RpcError) as e:
            health.Check(health_pb2.HealthCheckRequest(service="no.such.Service"), timeout=5)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
