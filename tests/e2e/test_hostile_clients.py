"""Hostile clients against a real ``gendp-server serve``, over zenoh and gRPC (issue 16).

- Fuzz: more than 20 kinds of bad observation, each sent at the same moment as a good
  robot's request, over zenoh (put and query) and gRPC (unary and stream). Per kind: the
  error code and field, the frame's seq where it decodes, and the good robot's chunk.
- One robot that cannot be served in a batch of ten good ones costs only itself (zenoh
  capture time 2^64-1, gRPC int64 max: the chunk's times overflow), counted once.
- A flood of 300 robot ids leaves a 10 Hz robot >= 80% of its chunk rate (staleness
  checked again when a job is taken, round robin, a cap on tracked robots).
"""

from __future__ import annotations

import threading
import time
import urllib.request
from collections.abc import Callable

import grpc
import msgpack
import numpy as np
import pytest
import zenoh
from gendp_client.grpc_client import GrpcPolicyClient
from gendp_client.policy_client import PolicyClient, ServerError
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import decode, encode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk, CameraFrame, Error, Observation
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc.convert import array_to_pb, observation_to_pb
from gendp_protocols.rpc.status import STATUS_OF_CODE, error_from_rpc

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, ServerProcess

pytestmark = pytest.mark.timeout(300)

GOOD = "good-1"
GOOD_GRPC = "good-2"
"""One transport per robot id: the good robot of the gRPC fuzz is another one."""
BAD = "bad-1"
LONG_ID = "x" * 129
MAX_BYTES = 2_000_000
KEYS = Keys()


# ------------------------------------------------------------------ kinds
def _camera(obs: Observation, i: int, **update) -> Observation:
    cams = list(obs.cameras)
    cams[i] = cams[i].model_copy(update=update)
    return obs.model_copy(update={"cameras": cams})


def _proprio(obs: Observation, **update) -> Observation:
    return obs.model_copy(update={"proprio": obs.proprio.model_copy(update=update)})


def _far(obs: Observation) -> Observation:
    for i, c in enumerate(obs.cameras):
        obs = _camera(obs, i, depth=np.full_like(c.depth, 9000))
    return obs


def _small_camera(obs: Observation) -> Observation:
    c = obs.cameras[2]
    small = CameraFrame(
        name=c.name,
        capture_time_ns=c.capture_time_ns,
        color=c.color[:60, :80].copy(),
        depth=c.depth[:60, :80].copy(),
        K=c.K,
        T_world_camera=c.T_world_camera,
    )
    return _camera(obs, 2, **dict(small))


def _at(t_ns: int) -> Callable[[Observation], Observation]:
    return lambda o: o.model_copy(update={"capture_time_ns": t_ns})


# Observation-level kinds, the same on both transports: name -> (change, robot, code, field)
# ``robot`` is the robot the message is sent as (zenoh key / gRPC metadata).
ObsKind = tuple[Callable[[Observation], Observation], str, str, str]
OBS_KINDS: dict[str, ObsKind] = {
    "joint_pos_0": (lambda o: _proprio(o, joint_pos=np.zeros(0)), BAD, "invalid_field", "proprio.joint_pos"),
    "joint_pos_13": (lambda o: _proprio(o, joint_pos=np.zeros(13)), BAD, "invalid_field", "proprio.joint_pos"),
    "joint_pos_1000": (lambda o: _proprio(o, joint_pos=np.zeros(1000)), BAD, "invalid_field", "proprio.joint_pos"),
    "gripper_5": (lambda o: _proprio(o, gripper=np.zeros(5)), BAD, "invalid_field", "proprio.gripper"),
    "K_zero": (lambda o: _camera(o, 1, K=np.zeros((3, 3))), BAD, "invalid_field", "cameras[1].K"),
    "K_off_image": (lambda o: _camera(o, 2, K=np.array([[90.0, 0, 900], [0, 90, 60], [0, 0, 1]])), BAD, "invalid_field", "cameras[2].K"),
    "depth_all_zero": (lambda o: _camera(o, 3, depth=np.zeros_like(o.cameras[3].depth)), BAD, "invalid_field", "cameras[3].depth"),
    "depth_all_far": (_far, BAD, "invalid_field", "cameras[0].depth"),
    "future_1h": (lambda o: _at(time.time_ns() + 3600 * 10**9)(o), BAD, "invalid_field", "capture_time_ns"),
    "int64_max_time": (_at(2**63 - 1), BAD, "invalid_field", "capture_time_ns"),
    "stale": (lambda o: _at(time.time_ns() - 5 * 10**9)(o), BAD, "stale", "capture_time_ns"),
    "robot_mismatch": (lambda o: o.model_copy(update={"robot_id": "someone-else"}), BAD, "invalid_field", "robot_id"),
    "wildcard_robot": (lambda o: o.model_copy(update={"robot_id": "*"}), "*", "invalid_field", "robot_id"),
    "double_wildcard": (lambda o: o.model_copy(update={"robot_id": "**"}), "**", "invalid_field", "robot_id"),
    "id_too_long": (lambda o: o.model_copy(update={"robot_id": LONG_ID}), LONG_ID, "invalid_field", "robot_id"),
    "unknown_robot": (lambda o: o.model_copy(update={"robot_id": "intruder"}), "intruder", "unknown_robot", "robot_id"),
    "missing_camera": (lambda o: o.model_copy(update={"cameras": o.cameras[:3]}), BAD, "camera_mismatch", "cameras"),
    "image_size": (_small_camera, BAD, "camera_mismatch", "cameras[2].color"),
}  # fmt: skip


def _bomb_cameras(obs: Observation) -> list[CameraFrame]:
    """30 cameras whose zstd colour each decodes to 1.5 MB: a tiny payload, 45 MB decoded."""
    big = np.zeros((700, 700, 3), np.uint8)
    c = obs.cameras[0]
    return [
        c.model_copy(update={"name": f"cam{i}", "color": big, "depth": np.zeros((700, 700), np.uint16)})
        for i in range(30)
    ]  # fmt: skip


def _zenoh_bomb(obs: Observation) -> bytes:
    d = msgpack.unpackb(encode(obs), raw=False)
    from numcodecs import Zstd

    cams = _bomb_cameras(obs)
    d["cameras"] = [msgpack.unpackb(encode(obs), raw=False)["cameras"][0] for _ in cams]
    for i, cam in enumerate(d["cameras"]):
        cam["name"] = f"cam{i}"
        cam["color"] = {
            "__nd__": "zstd",
            "dtype": "uint8",
            "shape": [700, 700, 3],
            "data": Zstd(level=1).encode(np.zeros((700, 700, 3), np.uint8)),
        }
    return msgpack.packb(d, use_bin_type=True)


def _grpc_bomb(obs: Observation) -> bytes:
    m = observation_to_pb(obs)
    del m.cameras[:]
    for cam in _bomb_cameras(obs):
        c = m.cameras.add(name=cam.name, capture_time_ns=cam.capture_time_ns)
        c.color.CopyFrom(array_to_pb(cam.color, "zstd"))
        c.depth.CopyFrom(array_to_pb(obs.cameras[0].depth[:1, :1]))
        c.K.CopyFrom(array_to_pb(cam.K))
        c.T_world_camera.CopyFrom(array_to_pb(cam.T_world_camera))
    return m.SerializeToString()


def _zenoh_wire(obs: Observation, **update) -> bytes:
    d = msgpack.unpackb(encode(obs), raw=False)
    d.update(update)
    return msgpack.packb(d, use_bin_type=True)


# Wire-level kinds per transport: name -> (payload from a good observation, robot, code, field)
WireKind = tuple[Callable[[Observation], bytes], str, str, str]
ZENOH_WIRE: dict[str, WireKind] = {
    "garbage": (lambda o: b"\xc1 not msgpack", BAD, "malformed", "payload"),
    "truncated": (lambda o: encode(o)[:5000], BAD, "malformed", "payload"),
    "version_2": (lambda o: _zenoh_wire(o, v="2.0"), BAD, "version_mismatch", "v"),
    "version_not_int": (lambda o: _zenoh_wire(o, v="1.x"), BAD, "malformed", "v"),
    "negative_seq": (lambda o: _zenoh_wire(o, seq=-3), BAD, "invalid_field", "seq"),
    "capture_u64_max": (lambda o: _zenoh_wire(o, capture_time_ns=2**64 - 1), BAD, "invalid_field", "capture_time_ns"),
    "oversize": (lambda o: b"\x00" * (MAX_BYTES + 1), BAD, "too_large", "payload"),
    "bomb_by_count": (_zenoh_bomb, BAD, "too_large", "cameras[1].color"),
}  # fmt: skip
GRPC_WIRE: dict[str, WireKind] = {
    "garbage": (lambda o: b"\xff\xff\xff\xff not protobuf", BAD, "malformed", "payload"),
    "truncated": (lambda o: observation_to_pb(o).SerializeToString()[:5000], BAD, "malformed", "payload"),
    "version_2": (lambda o: _pb_with(o, protocol_version="2.0"), BAD, "version_mismatch", "protocol_version"),
    "version_not_int": (lambda o: _pb_with(o, protocol_version="1.x"), BAD, "invalid_field", "protocol_version"),
    "negative_seq": (lambda o: _pb_with(o, seq=-3), BAD, "invalid_field", "seq"),
    "oversize": (lambda o: b"\x00" * (MAX_BYTES + 1), BAD, "too_large", "payload"),
    "bomb_by_count": (_grpc_bomb, BAD, "too_large", "cameras[1].color"),
}  # fmt: skip
NO_SEQ = {"garbage", "truncated", "oversize", "version_2", "version_not_int", "negative_seq"}
"""Kinds whose frame cannot be read far enough to know its seq."""


def _pb_with(obs: Observation, **fields) -> bytes:
    m = observation_to_pb(obs)
    for k, v in fields.items():
        setattr(m, k, v)
    return m.SerializeToString()


def _seq_ok(name: str, err: Error, seq: int) -> bool:
    return name in NO_SEQ or (err.seq, err.episode_id) == (seq, "ep0")


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def hostile_server(tmp_path_factory) -> ServerProcess:
    from tests.e2e.server_fixture import make_checkpoint

    root = tmp_path_factory.mktemp("hostile")
    robots = [GOOD, GOOD_GRPC, BAD, "someone-else", "*", "**", LONG_ID]
    proc = ServerProcess(
        make_checkpoint(root / "ckpt"),
        free_port(),
        root / "server.log",
        server_id="hostile",
        extra_args=[
            "--robots",
            ",".join(r for r in robots if r not in ("*", "**", LONG_ID)),
            "--max-message-bytes",
            str(MAX_BYTES),
        ],
    )
    proc.start()
    try:
        proc.wait_ready()
        proc.grpc_target = f"127.0.0.1:{proc.ready_event['grpc_port']}"  # type: ignore[attr-defined]
        yield proc
    finally:
        assert proc.terminate() == 0, proc.log_tail()


def _beside_good(send_bad: Callable[[], Error | None], good: Callable[[], ActionChunk]):
    """Send the bad message and the good robot's request at the same moment."""
    out: dict[str, object] = {}

    def bad() -> None:
        out["error"] = send_bad()

    t = threading.Thread(target=bad)
    t.start()
    out["chunk"] = good()
    t.join(30)
    return out.get("error"), out["chunk"]


# ------------------------------------------------------------------ zenoh
def test_zenoh_fuzz_each_kind_gets_its_error_and_the_good_robot_its_chunk(hostile_server) -> None:
    srv = hostile_server
    source = FrameSource(BAD)
    good_source = FrameSource(GOOD, seed=5)
    kinds: dict[str, WireKind] = {
        **{n: (lambda o, f=f: encode(f(o)), r, c, fl) for n, (f, r, c, fl) in OBS_KINDS.items()},
        **ZENOH_WIRE,
    }
    assert len(kinds) >= 20
    errors_on_key: list[Error] = []
    with open_session(loopback(srv.port)) as session:
        client = PolicyClient(session, GOOD)
        info = client.connect(timeout_s=30)
        assert len(info.workspace_box) == 6 and info.workspace_frame == "world"
        sub = session.declare_subscriber(
            KEYS.errors(BAD), lambda s: errors_on_key.append(decode(s.payload.to_bytes()))
        )
        pub = session.declare_publisher(
            KEYS.obs(BAD), congestion_control=zenoh.CongestionControl.BLOCK
        )
        time.sleep(0.3)
        failures = []
        for name, (make, robot, code, field) in kinds.items():
            obs = source.next()
            payload = make(obs)

            def query(payload=payload, robot=robot) -> Error | None:
                for reply in session.get(
                    f"gendp/robots/{robot}/infer",  # not Keys: these ids break its rule
                    payload=payload,
                    timeout=20,
                ):
                    if reply.err is not None:
                        return decode(reply.err.payload.to_bytes(), expect=Error)
                    return None
                return None

            err, chunk = _beside_good(query, lambda: client.infer(good_source.next(), 30))
            if (
                err is None
                or (err.code, err.field) != (code, field)
                or not _seq_ok(name, err, obs.seq)
                or chunk.robot_id != GOOD
            ):
                failures.append((name, err))
            # the same message as a put on the robot's obs key: answered on its errors key
            if robot == BAD:
                before = len(errors_on_key)
                pub.put(make(source.next()))
                deadline = time.monotonic() + 20
                while len(errors_on_key) == before and time.monotonic() < deadline:
                    time.sleep(0.02)
                got = errors_on_key[before:]
                if not got or (got[0].code, got[0].field) != (code, field):
                    failures.append((f"{name} (put)", got[:1]))
        # a put on a wildcard or over-long key: nobody to answer, but counted
        info_before = client.refresh_info().counters
        for robot in ("*", "**", LONG_ID):
            session.put(f"gendp/robots/{robot}/obs", encode(source.next()))
        time.sleep(1.0)
        info_after = client.refresh_info().counters
        sub.undeclare()
        client.close()
    assert not failures, failures
    metrics = urllib.request.urlopen(srv.metrics_url, timeout=10).read().decode()
    assert "process_resident_memory_bytes" in metrics and "process_open_fds" in metrics
    assert f'gendp_history_bytes{{robot_id="{GOOD}"}}' in metrics
    grew = info_after.get("frames_rejected_invalid_field", 0) - info_before.get(
        "frames_rejected_invalid_field", 0
    )
    assert grew == 3, (info_before, info_after)


# ------------------------------------------------------------------ gRPC
def test_grpc_fuzz_each_kind_gets_a_status_with_the_error_and_the_good_robot_its_chunk(
    hostile_server,
) -> None:
    srv = hostile_server
    source = FrameSource(BAD)
    good_source = FrameSource(GOOD_GRPC, seed=5)
    kinds: dict[str, WireKind] = {
        **{
            n: (lambda o, f=f: observation_to_pb(f(o)).SerializeToString(), r, c, fl)
            for n, (f, r, c, fl) in OBS_KINDS.items()
        },
        **GRPC_WIRE,
    }
    assert len(kinds) >= 20
    channel = grpc.insecure_channel(srv.grpc_target)
    infer = channel.unary_unary(
        "/gendp.v1.PolicyService/Infer",
        request_serializer=None,
        response_deserializer=pb.ActionChunk.FromString,
    )
    client = GrpcPolicyClient(srv.grpc_target, GOOD_GRPC)
    info = client.connect(timeout_s=30)
    assert len(info.workspace_box) == 6 and info.workspace_frame == "world"
    failures = []
    for name, (make, robot, code, field) in kinds.items():
        obs = source.next()
        payload = make(obs)

        def call(payload=payload, robot=robot, code=code) -> Error | None:
            try:
                infer(payload, metadata=(("gendp-robot-id", robot),), timeout=30)
            except grpc.RpcError as e:
                if e.code() != STATUS_OF_CODE[code]:
                    return Error(code=f"status {e.code()}", message=str(e.details()))
                return error_from_rpc(e)
            return None

        err, chunk = _beside_good(call, lambda: client.infer(good_source.next(), 30))
        if (
            err is None
            or (err.code, err.field) != (code, field)
            or not _seq_ok(name, err, obs.seq)
            or chunk.robot_id != GOOD_GRPC
        ):
            failures.append((name, err))
    client.close()
    channel.close()
    assert not failures, failures


# ------------------------------------------------------------------ one bad robot in a batch
def _open_server(root, checkpoint, env: dict[str, str], max_batch: int = 16):
    proc = ServerProcess(
        checkpoint,
        free_port(),
        root / "server.log",
        server_id="open",
        extra_args=["--max-batch", str(max_batch)],
        env=env,
    )
    proc.start()
    try:
        proc.wait_ready()
        proc.grpc_target = f"127.0.0.1:{proc.ready_event['grpc_port']}"  # type: ignore[attr-defined]
        yield proc
    finally:
        assert proc.terminate() == 0, proc.log_tail()


@pytest.fixture
def overflow_server(tmp_path, small_checkpoint):
    """Future capture times accepted (so that frames whose chunk cannot be built reach the
    worker) and a generous max_obs_age_s (eleven first requests at once on a busy CPU)."""
    yield from _open_server(
        tmp_path,
        small_checkpoint,
        {"GENDP_SERVER_MAX_FUTURE_SKEW_S": "1e11", "GENDP_SERVER_MAX_OBS_AGE_S": "30"},
    )


@pytest.fixture
def capped_server(tmp_path, small_checkpoint):
    """Default settings but at most 32 robots tracked."""
    yield from _open_server(
        tmp_path, small_checkpoint, {"GENDP_SERVER_MAX_ROBOTS": "32"}, max_batch=8
    )


def _ten_and_one(
    infer: Callable[[str, Observation], ActionChunk], prefix: str, bad_obs: Observation
):
    results: dict[str, object] = {}

    def run(robot: str, obs: Observation) -> None:
        try:
            results[robot] = infer(robot, obs)
        except ServerError as e:
            results[robot] = e.error

    threads = [
        threading.Thread(target=run, args=(f"{prefix}{i}", FrameSource(f"{prefix}{i}").next()))
        for i in range(10)
    ]
    threads.append(threading.Thread(target=run, args=(bad_obs.robot_id, bad_obs)))
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    return results


def test_one_unservable_robot_in_a_batch_of_ten_costs_only_itself(overflow_server) -> None:
    srv = overflow_server
    with open_session(loopback(srv.port)) as session:
        clients: dict[str, PolicyClient] = {}

        def zenoh_infer(robot: str, obs: Observation) -> ActionChunk:
            return clients[robot].infer(obs, timeout_s=60)

        robots = [f"ok-{i}" for i in range(10)] + ["overflow-z"]
        for r in robots:
            clients[r] = PolicyClient(session, r)
        clients[robots[0]].connect(timeout_s=30)
        before = clients[robots[0]].refresh_info().counters.get("inference_failures", 0)
        bad = FrameSource("overflow-z").next(capture_time_ns=2**64 - 1)
        z = _ten_and_one(zenoh_infer, "ok-", bad)
        after = clients[robots[0]].refresh_info().counters.get("inference_failures", 0)
        for c in clients.values():
            c.close()
    grpc_robots = [f"okg-{i}" for i in range(10)] + ["overflow-g"]
    grpc_clients = {r: GrpcPolicyClient(srv.grpc_target, r) for r in grpc_robots}
    grpc_clients["okg-0"].connect(timeout_s=30)
    bad_g = FrameSource("overflow-g").next(capture_time_ns=2**63 - 1)
    g = _ten_and_one(lambda r, o: grpc_clients[r].infer(o, timeout_s=60), "okg-", bad_g)
    after_g = grpc_clients["okg-0"].refresh_info().counters.get("inference_failures", 0)
    for c in grpc_clients.values():
        c.close()
    for results, prefix, bad_robot in ((z, "ok-", "overflow-z"), (g, "okg-", "overflow-g")):
        assert all(isinstance(results[f"{prefix}{i}"], ActionChunk) for i in range(10)), results
        err = results[bad_robot]
        assert isinstance(err, Error), err
        assert (err.code, err.field, err.robot_id) == (
            "inference_failed",
            "capture_time_ns",
            bad_robot,
        )
    assert after - before == 1 and after_g - after == 1


# ------------------------------------------------------------------ the flood
WINDOW_S = 6.0


def _chunks_in(client_chunks: list[float], t0: float, t1: float) -> int:
    return sum(1 for t in client_chunks if t0 <= t < t1)


def test_a_flood_of_300_robot_ids_leaves_a_10hz_robot_its_chunks(capped_server) -> None:
    srv = capped_server
    arrivals: list[float] = []
    flood_errors: list[Error] = []
    with open_session(loopback(srv.port)) as session:
        legit = PolicyClient(session, "legit", on_chunk=lambda c: arrivals.append(time.monotonic()))
        legit.connect(timeout_s=30)
        source = FrameSource("legit")
        flood = [FrameSource(f"flood-{i:03d}", variants=1, seed=i % 3) for i in range(300)]
        subs = session.declare_subscriber(
            "gendp/robots/*/errors",
            lambda s: flood_errors.append(decode(s.payload.to_bytes(), expect=Error)),
        )
        stop = threading.Event()

        def stream() -> None:
            t_next = time.monotonic()
            while not stop.is_set():
                legit.publish(source.next())
                t_next += 0.1
                time.sleep(max(0.0, t_next - time.monotonic()))

        streamer = threading.Thread(target=stream)
        streamer.start()
        time.sleep(2.0)  # settle
        # Windows of 6 s: the flood costs the legit robot a fixed stretch (the intake of 300
        # frames, then at most max_obs_age_s of flood frames served), which in a 4 s window
        # is close to the 20% margin on a loaded box.
        t_control = time.monotonic()
        time.sleep(WINDOW_S)
        t_flood = time.monotonic()
        for f in flood:  # fresh frames, as fast as this process can send them
            session.put(KEYS.obs(f.robot_id), encode(f.next()))
        flood_s = time.monotonic() - t_flood
        time.sleep(max(0.0, WINDOW_S - (time.monotonic() - t_flood)))
        t_end = time.monotonic()
        stop.set()
        streamer.join(5)
        time.sleep(1.0)
        subs.undeclare()
        legit.close()
    control = _chunks_in(arrivals, t_control, t_flood)
    during = _chunks_in(arrivals, t_flood, t_end)
    print(f"legit chunks: {control} in {WINDOW_S} s before the flood, {during} from its start "
          f"(flood sent in {flood_s:.2f} s)")  # fmt: skip
    assert control >= 15, control
    assert during >= 0.8 * control, (control, during, flood_s)
    codes = {e.code for e in flood_errors if e.robot_id.startswith("flood-")}
    assert "resource_exhausted" in codes  # beyond 32 tracked robots
