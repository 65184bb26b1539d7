"""Malformed and mismatched observations over gRPC, mixed into a good stream: each gets an
Error naming the field (on the stream, and as a status on unary Infer), and good frames keep
being answered."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator

import grpc
import numpy as np
import pytest
from gendp_client.grpc_client import GrpcPolicyClient
from gendp_protocols.messages import Error, Observation
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc.convert import array_to_pb, error_from_pb, observation_to_pb
from gendp_protocols.rpc.status import STATUS_OF_CODE, error_from_rpc

from tests.e2e.server_fixture import FrameSource
from tests.grpc.conftest import MAX_BYTES, Collector, wait_for

pytestmark = pytest.mark.timeout(150)

ROBOT = "arm-m"
INTRUDER = "intruder"


def _mutated(obs: Observation, change: Callable[[pb.Observation], None]) -> bytes:
    m = observation_to_pb(obs)
    change(m)
    return m.SerializeToString()


def _set(path: Callable[[pb.Observation], pb.NdArray], a: np.ndarray):
    def change(m: pb.Observation) -> None:
        path(m).CopyFrom(array_to_pb(np.ascontiguousarray(a)))

    return change


def _depth(obs: Observation, i: int, bad: float) -> np.ndarray:
    d = obs.cameras[i].depth_m().copy()
    d[10:20, 10:20] = bad
    return d


def _small_camera(m: pb.Observation) -> None:
    for name, a in (
        ("color", np.zeros((60, 80, 3), np.uint8)),
        ("depth", np.zeros((60, 80), np.uint16)),
    ):
        getattr(m.cameras[2], name).CopyFrom(array_to_pb(a))


def _field(m: pb.Observation, name: str, value) -> None:
    setattr(m, name, value)


def _raw(m: pb.NdArray, **kw) -> None:
    for k, v in kw.items():
        if k == "shape":
            del m.shape[:]
            m.shape.extend(v)
        else:
            setattr(m, k, v)


# name -> (bytes from a good observation, robot id of the call, code, field)
Kind = tuple[Callable[[Observation], bytes], str, str, str]
KINDS: dict[str, Kind] = {
    "garbage": (lambda o: b"\xff\xff\xff\xff not protobuf", ROBOT, "malformed", "payload"),
    "truncated": (lambda o: observation_to_pb(o).SerializeToString()[:5000], ROBOT, "malformed", "payload"),
    "empty": (lambda o: b"", ROBOT, "invalid_field", "protocol_version"),
    "newer_version": (lambda o: _mutated(o, lambda m: _field(m, "protocol_version", "2.0")), ROBOT, "version_mismatch", "protocol_version"),
    "bad_version": (lambda o: _mutated(o, lambda m: _field(m, "protocol_version", "v-one")), ROBOT, "invalid_field", "protocol_version"),
    "missing_camera": (lambda o: _mutated(o, lambda m: m.cameras.pop()), ROBOT, "camera_mismatch", "cameras"),
    "renamed_camera": (lambda o: _mutated(o, lambda m: _field(m.cameras[0], "name", "wrist")), ROBOT, "camera_mismatch", "cameras"),
    "image_size": (lambda o: _mutated(o, _small_camera), ROBOT, "camera_mismatch", "cameras[2].color"),
    "color_dtype": (lambda o: _mutated(o, _set(lambda m: m.cameras[0].color, o.cameras[0].color.astype(np.float32))), ROBOT, "invalid_field", "cameras[0].color"),
    "unknown_dtype": (lambda o: _mutated(o, lambda m: _raw(m.cameras[1].color, dtype="object")), ROBOT, "invalid_field", "cameras[1].color"),
    "depth_shape": (lambda o: _mutated(o, _set(lambda m: m.cameras[1].depth, o.cameras[1].depth[:, :100])), ROBOT, "invalid_field", "cameras[1].depth"),
    "short_data": (lambda o: _mutated(o, lambda m: _raw(m.cameras[2].depth, data=b"\x00" * 100)), ROBOT, "malformed", "cameras[2].depth"),
    "unknown_codec": (lambda o: _mutated(o, lambda m: _raw(m.cameras[0].color, codec="gzip")), ROBOT, "malformed", "cameras[0].color"),
    "nan_depth": (lambda o: _mutated(o, _set(lambda m: m.cameras[3].depth, _depth(o, 3, np.nan))), ROBOT, "invalid_field", "cameras[3].depth"),
    "inf_depth": (lambda o: _mutated(o, _set(lambda m: m.cameras[0].depth, _depth(o, 0, np.inf))), ROBOT, "invalid_field", "cameras[0].depth"),
    "nan_pose": (lambda o: _mutated(o, _set(lambda m: m.cameras[1].T_world_camera, np.full((4, 4), np.nan))), ROBOT, "invalid_field", "cameras[1].T_world_camera"),
    "missing_K": (lambda o: _mutated(o, lambda m: m.cameras[0].ClearField("K")), ROBOT, "invalid_field", "cameras[0].K"),
    "K_shape": (lambda o: _mutated(o, _set(lambda m: m.cameras[2].K, np.eye(2))), ROBOT, "invalid_field", "cameras[2].K"),
    "inf_joint": (lambda o: _mutated(o, _set(lambda m: m.proprio.joint_pos, np.full(14, np.inf))), ROBOT, "invalid_field", "proprio.joint_pos"),
    "missing_proprio": (lambda o: _mutated(o, lambda m: m.ClearField("proprio")), ROBOT, "invalid_field", "proprio.joint_pos"),
    "negative_seq": (lambda o: _mutated(o, lambda m: _field(m, "seq", -3)), ROBOT, "invalid_field", "seq"),
    "oversize": (lambda o: b"\x00" * (MAX_BYTES + 10), ROBOT, "too_large", "payload"),
    "robot_mismatch": (lambda o: _mutated(o, lambda m: _field(m, "robot_id", "someone-else")), ROBOT, "invalid_field", "robot_id"),
    "stale": (lambda o: _mutated(o, lambda m: _field(m, "capture_time_ns", time.time_ns() - 5_000_000_000)), ROBOT, "stale", "capture_time_ns"),
    "unknown_robot": (lambda o: _mutated(o, lambda m: _field(m, "robot_id", INTRUDER)), INTRUDER, "unknown_robot", "robot_id"),
}  # fmt: skip


class RawStream:
    """A ``Stream`` call that sends raw bytes (no serializer) and collects the replies."""

    def __init__(self, channel: grpc.Channel, robot_id: str) -> None:
        self.out: queue.Queue[bytes | None] = queue.Queue()
        self.errors: list[Error] = []
        self.chunks: list[int] = []
        call = channel.stream_stream(
            "/gendp.v1.PolicyService/Stream",
            request_serializer=None,
            response_deserializer=pb.StreamReply.FromString,
        )
        self.call = call(self._requests(), metadata=(("gendp-robot-id", robot_id),))
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _requests(self) -> Iterator[bytes]:
        while (item := self.out.get()) is not None:
            yield item

    def _read(self) -> None:
        try:
            for reply in self.call:
                if reply.WhichOneof("reply") == "error":
                    self.errors.append(error_from_pb(reply.error))
                else:
                    self.chunks.append(reply.chunk.obs_seq)
        except grpc.RpcError:
            pass

    def close(self) -> None:
        self.out.put(None)
        self.thread.join(10)


def test_malformed_stream_messages_each_get_an_error_naming_the_field(grpc_server) -> None:
    assert len(KINDS) >= 20
    col = Collector()
    client = GrpcPolicyClient(grpc_server.grpc_target, ROBOT, on_chunk=col.on_chunk,
                              on_error=col.on_error)  # fmt: skip
    client.connect(timeout_s=15)
    channel = grpc.insecure_channel(
        grpc_server.grpc_target, options=[("grpc.max_send_message_length", 4 * MAX_BYTES)]
    )
    raw = {r: RawStream(channel, r) for r in (ROBOT, INTRUDER)}
    source = FrameSource(ROBOT)
    plan = [name for _ in range(3) for name in KINDS]
    good_sent: list[int] = []
    expected: dict[str, list[tuple[str, str]]] = {ROBOT: [], INTRUDER: []}
    for i, name in enumerate(plan):
        make, robot, code, field = KINDS[name]
        if i % 2 == 0:
            obs = source.next()
            client.publish(obs)
            good_sent.append(obs.seq)
        raw[robot].out.put(make(source.next()))
        expected[robot].append((code, field))
        time.sleep(1 / 30)
    storm_end_seq = good_sent[-1]
    for _ in range(10):
        obs = source.next()
        client.publish(obs)
        good_sent.append(obs.seq)
        time.sleep(1 / 30)
    assert wait_for(
        lambda: sum(len(s.errors) for s in raw.values()) >= len(plan)
        and col.chunks and col.chunks[-1].obs_seq == good_sent[-1],
        15,
    )  # fmt: skip
    for s in raw.values():
        s.close()
    for robot in (ROBOT, INTRUDER):
        got = [(e.code, e.field) for e in raw[robot].errors]
        assert got == expected[robot], f"{robot}: {grpc_server.log_tail(5)}"
        assert all(e.server_id == "grpc-server" and e.message for e in raw[robot].errors)
        assert not raw[robot].chunks
    good = [c.obs_seq for c in col.chunks]
    during = [s for s in good if s <= storm_end_seq]
    assert len(during) >= 5, f"only {len(during)} chunks for {len(good_sent)} good frames"
    assert set(good) <= set(good_sent) and good[-1] == good_sent[-1]
    # the good robot hears of no one else's bad messages: at most a frame of its own that
    # waited past max_obs_age_s on a crowded machine is answered stale, naming that frame
    assert all(e.code == "stale" and e.seq in good_sent for e in col.errors), col.errors
    channel.close()
    client.close()


def test_malformed_unary_infer_gets_a_status_naming_the_field(grpc_server) -> None:
    channel = grpc.insecure_channel(
        grpc_server.grpc_target, options=[("grpc.max_send_message_length", 4 * MAX_BYTES)]
    )
    infer = channel.unary_unary(
        "/gendp.v1.PolicyService/Infer",
        request_serializer=None,
        response_deserializer=pb.ActionChunk.FromString,
    )
    source = FrameSource(ROBOT, episode_id="unary")
    for name, (make, robot, code, field) in KINDS.items():
        with pytest.raises(grpc.RpcError) as e:
            infer(make(source.next()), timeout=10, metadata=(("gendp-robot-id", robot),))
        assert e.value.code() == STATUS_OF_CODE[code], name
        assert e.value.details().startswith(f"{field}: "), (name, e.value.details())
        err = error_from_rpc(e.value)
        assert (err.code, err.field, err.robot_id) == (code, field, robot), name
        # and the next good request is answered
    good = observation_to_pb(source.next()).SerializeToString()
    chunk = infer(good, timeout=10, metadata=(("gendp-robot-id", ROBOT),))
    assert chunk.robot_id == ROBOT
    channel.close()
