"""Malformed and mismatched messages mixed into a good stream: each gets an Error naming
the field, and the good frames keep being answered."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import msgpack
import numpy as np
import pytest
import zenoh
from gendp_client.policy_client import PolicyClient, ServerError
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import decode, encode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk, CameraFrame, Error, Observation

from tests.e2e.server_fixture import (
    FrameSource,
)

pytestmark = pytest.mark.timeout(180)

ROBOT = "arm-m"
INTRUDER = "intruder"
MAX_BYTES = 1_000_000


def _wire(obs: Observation) -> dict:
    return msgpack.unpackb(encode(obs), raw=False)


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _with_array(d: dict, path: list, values: np.ndarray) -> dict:
    node = d
    for p in path[:-1]:
        node = node[p]
    a = np.ascontiguousarray(values)
    node[path[-1]] = {
        "__nd__": "raw",
        "dtype": a.dtype.name,
        "shape": list(a.shape),
        "data": a.tobytes(),
    }
    return d


def _float_depth(obs: Observation, i: int, bad: float) -> bytes:
    cams = list(obs.cameras)
    depth = cams[i].depth_m().copy()
    depth[10:20, 10:20] = bad
    cams[i] = cams[i].model_copy(update={"depth": depth})
    return encode(obs.model_copy(update={"cameras": cams}))


# name -> (make payload from a good observation, key robot id, code, field)
Kind = tuple[Callable[[Observation], bytes], str, str, str]
KINDS: dict[str, Kind] = {
    "garbage": (lambda o: b"\xc1 not msgpack at all", ROBOT, "malformed", "payload"),
    "truncated": (lambda o: encode(o)[:5000], ROBOT, "malformed", "payload"),
    "not_a_map": (lambda o: _pack([1, 2, 3]), ROBOT, "malformed", "payload"),
    "version": (lambda o: _pack({**_wire(o), "v": "2.0"}), ROBOT, "version_mismatch", "v"),
    "unknown_type": (lambda o: _pack({**_wire(o), "type": "Bogus"}), ROBOT, "unknown_type", "type"),
    "wrong_type": (
        lambda o: encode(
            ActionChunk(
                robot_id=ROBOT,
                obs_seq=0,
                obs_capture_time_ns=0,
                start_time_ns=0,
                dt=0.1,
                actions=np.zeros((4, 14), np.float32),
                action_space="joint_pos",
            )
        ),
        ROBOT,
        "unknown_type",
        "type",
    ),  # fmt: skip
    "missing_camera": (
        lambda o: encode(o.model_copy(update={"cameras": o.cameras[:3]})),
        ROBOT,
        "camera_mismatch",
        "cameras",
    ),  # fmt: skip
    "renamed_camera": (
        lambda o: encode(
            o.model_copy(
                update={
                    "cameras": [o.cameras[0].model_copy(update={"name": "wrist"}), *o.cameras[1:]]
                }
            )
        ),
        ROBOT,
        "camera_mismatch",
        "cameras",
    ),  # fmt: skip
    "image_size": (
        lambda o: encode(
            o.model_copy(
                update={
                    "cameras": [
                        *o.cameras[:2],
                        CameraFrame(
                            name=o.cameras[2].name,
                            capture_time_ns=o.capture_time_ns,
                            color=o.cameras[2].color[:60, :80].copy(),
                            depth=o.cameras[2].depth[:60, :80].copy(),
                            K=o.cameras[2].K,
                            T_world_camera=o.cameras[2].T_world_camera,
                        ),
                        o.cameras[3],
                    ]
                }
            )
        ),
        ROBOT,
        "camera_mismatch",
        "cameras[2].color",
    ),  # fmt: skip
    "color_dtype": (
        lambda o: _pack(
            _with_array(_wire(o), ["cameras", 0, "color"], o.cameras[0].color.astype(np.float32))
        ),
        ROBOT,
        "invalid_field",
        "cameras[0].color",
    ),  # fmt: skip
    "depth_shape": (
        lambda o: _pack(
            _with_array(_wire(o), ["cameras", 1, "depth"], o.cameras[1].depth[:, :100].copy())
        ),
        ROBOT,
        "invalid_field",
        "cameras[1].depth",
    ),  # fmt: skip
    "nan_depth": (lambda o: _float_depth(o, 3, np.nan), ROBOT, "invalid_field", "cameras[3].depth"),
    "inf_depth": (lambda o: _float_depth(o, 0, np.inf), ROBOT, "invalid_field", "cameras[0].depth"),
    "nan_pose": (
        lambda o: _pack(
            _with_array(_wire(o), ["cameras", 1, "T_world_camera"], np.full((4, 4), np.nan))
        ),
        ROBOT,
        "invalid_field",
        "cameras[1].T_world_camera",
    ),  # fmt: skip
    "inf_joint": (
        lambda o: _pack(_with_array(_wire(o), ["proprio", "joint_pos"], np.full(14, np.inf))),
        ROBOT,
        "invalid_field",
        "proprio.joint_pos",
    ),  # fmt: skip
    "missing_proprio": (
        lambda o: _pack({k: v for k, v in _wire(o).items() if k != "proprio"}),
        ROBOT,
        "invalid_field",
        "proprio",
    ),  # fmt: skip
    "negative_seq": (lambda o: _pack({**_wire(o), "seq": -3}), ROBOT, "invalid_field", "seq"),
    "oversize": (lambda o: b"\x00" * (MAX_BYTES + 10), ROBOT, "too_large", "payload"),
    "robot_mismatch": (
        lambda o: encode(o.model_copy(update={"robot_id": "someone-else"})),
        ROBOT,
        "invalid_field",
        "robot_id",
    ),  # fmt: skip
    "stale": (
        lambda o: encode(o.model_copy(update={"capture_time_ns": time.time_ns() - 5_000_000_000})),
        ROBOT,
        "stale",
        "capture_time_ns",
    ),  # fmt: skip
    "unknown_robot": (
        lambda o: encode(o.model_copy(update={"robot_id": INTRUDER})),
        INTRUDER,
        "unknown_robot",
        "robot_id",
    ),  # fmt: skip
}


def test_100_malformed_messages_each_get_an_error_naming_the_field(
    small_checkpoint, server_factory, port
) -> None:
    server = server_factory(
        small_checkpoint,
        port,
        extra_args=["--robots", f"{ROBOT},arm-ok", "--max-message-bytes", str(MAX_BYTES)],
    )
    keys = Keys()
    errors: dict[str, list[Error]] = {ROBOT: [], INTRUDER: []}
    chunks: list[ActionChunk] = []
    lock = threading.Lock()

    def on_error(err: Error) -> None:
        with lock:
            errors[ROBOT].append(err)

    def on_intruder_error(sample: zenoh.Sample) -> None:
        with lock:
            errors[INTRUDER].append(decode(sample.payload.to_bytes(), expect=Error))

    source = FrameSource(ROBOT)
    plan = [name for _ in range(5) for name in KINDS]  # 21 kinds x 5 = 105
    plan = plan[:100]
    with open_session(loopback(port)) as session:
        client = PolicyClient(session, ROBOT, on_chunk=chunks.append, on_error=on_error)
        client.connect(timeout_s=15)
        intruder_sub = session.declare_subscriber(keys.errors(INTRUDER), on_intruder_error)
        raw = {
            r: session.declare_publisher(
                keys.obs(r), congestion_control=zenoh.CongestionControl.BLOCK
            )
            for r in (ROBOT, INTRUDER)
        }
        time.sleep(0.3)  # let the intruder subscription reach the server
        good_sent: list[int] = []
        expected: dict[str, list[tuple[str, str]]] = {ROBOT: [], INTRUDER: []}
        for i, name in enumerate(plan):
            make, robot, code, field = KINDS[name]
            if i % 2 == 0:
                obs = source.next()
                client.publish(obs)
                good_sent.append(obs.seq)
            raw[robot].put(make(source.next()))
            expected[robot].append((code, field))
            time.sleep(1 / 30)
        storm_end_seq = good_sent[-1]
        # good frames keep being answered after the storm
        for _ in range(10):
            obs = source.next()
            client.publish(obs)
            good_sent.append(obs.seq)
            time.sleep(1 / 30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with lock:
                n = len(errors[ROBOT]) + len(errors[INTRUDER])
            if n >= len(plan) and chunks and chunks[-1].obs_seq == good_sent[-1]:
                break
            time.sleep(0.1)
        # and requests too: a bad infer gets an error reply, a good one a chunk
        with pytest.raises(ServerError) as bad:
            client.infer(
                source.next().model_copy(update={"cameras": source.next().cameras[:2]}), 10
            )
        assert (bad.value.error.code, bad.value.error.field) == ("camera_mismatch", "cameras")
        assert client.infer(source.next(), timeout_s=10).robot_id == ROBOT
        info = client.refresh_info()
        intruder_sub.undeclare()
        client.close()

    for robot in (ROBOT, INTRUDER):
        got = [(e.code, e.field) for e in errors[robot]]
        assert got == expected[robot], f"{robot}: {server.log_tail(5)}"
        assert all(e.server_id == server.server_id and e.message for e in errors[robot])
    good = [c.obs_seq for c in chunks]
    # answered all along (latest wins, so not every frame), and the last one too
    during = [s for s in good if s <= storm_end_seq]
    assert len(during) >= 5, f"only {len(during)} chunks for {len(good_sent)} good frames"
    assert set(good) <= set(good_sent) and good[-1] == good_sent[-1]
    rejected = sum(v for k, v in info.counters.items() if k.startswith("frames_rejected_"))
    assert rejected == sum(1 for n in plan if KINDS[n][2] != "stale") + 1
    assert info.counters["frames_dropped_stale"] == plan.count("stale")
