"""A corpus of malformed payloads: each must raise ProtocolError with the right code
and name the offending field."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from gendp_protocols import RAW, ActionChunk, Observation, ProtocolError, decode, encode
from gendp_protocols.codec import COMPRESSED, encode_array
from gendp_protocols.errors import INVALID_FIELD, MALFORMED, TOO_LARGE, UNKNOWN_TYPE, VERSION
from gendp_protocols.messages import Error, FieldsDebug, ServerInfo
from gendp_protocols.synthetic import synthetic_observation

H, W = 24, 32


def obs_body() -> dict[str, Any]:
    return msgpack.unpackb(encode(synthetic_observation(n_cameras=3, height=H, width=W, seed=1)))


def chunk_body() -> dict[str, Any]:
    chunk = ActionChunk(
        robot_id="r", obs_seq=3, obs_capture_time_ns=10, start_time_ns=20, dt=0.02,
        actions=np.zeros((16, 14), np.float32), action_space="joint_pos",
    )  # fmt: skip
    return msgpack.unpackb(encode(chunk))


def arr(a: np.ndarray, codec: str = "raw") -> dict[str, Any]:
    d = encode_array(a, codec, COMPRESSED)
    d["data"] = bytes(d["data"])
    return d


def compressed(data: bytes, codec: str, dtype: str, shape: list[int]) -> dict[str, Any]:
    return {"__nd__": codec, "dtype": dtype, "shape": shape, "data": data}


def nan_pose() -> dict[str, Any]:
    T = np.eye(4)
    T[0, 3] = np.nan
    return arr(T)


def set_in(body: dict[str, Any], path: list[Any], value: Any) -> dict[str, Any]:
    node = body
    for p in path[:-1]:
        node = node[p]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return body


_DELETE = object()
DEPTH = np.full((H, W), 700, np.uint16)
COLOR = np.full((H, W, 3), 90, np.uint8)


def mutate(path: list[Any], value: Any, base: Callable[[], dict] = obs_body) -> Callable[[], bytes]:
    def make() -> bytes:
        v = value() if callable(value) else value
        return msgpack.packb(set_in(base(), path, v), use_bin_type=True)

    return make


def raw_bytes(b: bytes) -> Callable[[], bytes]:
    return lambda: b


def zstd_wrong_size() -> dict[str, Any]:
    d = arr(np.zeros((H, W // 2), np.uint16), "zstd")  # declares half the bytes
    d["shape"] = [H, W]
    return d


def corrupt(codec: str, dtype: str, shape: list[int], src: np.ndarray) -> Callable[[], dict]:
    def make() -> dict[str, Any]:
        d = arr(src, codec)
        data = bytearray(d["data"])
        mid = len(data) // 2
        data[mid : mid + 16] = b"\xff" * 16
        return compressed(bytes(data[: mid + 20]), codec, dtype, shape)

    return make


def jpeg_other_size() -> dict[str, Any]:
    d = arr(np.full((H // 2, W, 3), 90, np.uint8), "jpeg")
    d["shape"] = [H, W, 3]
    return d


def nested(depth: int) -> Any:
    v: Any = 1.0
    for _ in range(depth):
        v = [v]
    return v


K_NAN = np.eye(3)
K_NAN[0, 0] = np.nan

CASES: list[tuple[str, Callable[[], bytes], str, str]] = [
    ("not msgpack", raw_bytes(b"\xc1\xc1\xc1"), "payload", MALFORMED),
    ("empty", raw_bytes(b""), "payload", MALFORMED),
    ("truncated", lambda: encode(synthetic_observation(1, H, W))[:-50], "payload", MALFORMED),
    ("top-level list", raw_bytes(msgpack.packb([1, 2])), "payload", MALFORMED),
    ("too deep", raw_bytes(b"\x91" * 3000 + b"\xc0"), "payload", MALFORMED),
    ("int map keys", raw_bytes(msgpack.packb({1: 2})), "payload", MALFORMED),
    ("missing version", mutate(["v"], _DELETE), "v", MALFORMED),
    ("version not a string", mutate(["v"], 1), "v", MALFORMED),
    ("version garbage", mutate(["v"], "one.zero"), "v", MALFORMED),
    ("newer major", mutate(["v"], "2.0"), "v", VERSION),
    ("older major", mutate(["v"], "0.9"), "v", VERSION),
    ("unknown type", mutate(["type"], "Telemetry"), "type", UNKNOWN_TYPE),
    ("missing type", mutate(["type"], _DELETE), "type", UNKNOWN_TYPE),
    ("nested type", mutate(["type"], "CameraFrame"), "type", UNKNOWN_TYPE),
    ("missing robot_id", mutate(["robot_id"], _DELETE), "robot_id", INVALID_FIELD),
    ("seq negative", mutate(["seq"], -1), "seq", INVALID_FIELD),
    ("time a string", mutate(["capture_time_ns"], "now"), "capture_time_ns", INVALID_FIELD),
    ("cameras empty", mutate(["cameras"], []), "cameras", INVALID_FIELD),
    ("cameras a map", mutate(["cameras"], {"a": 1}), "cameras", INVALID_FIELD),
    ("camera an int", mutate(["cameras", 1], 7), "cameras[1]", INVALID_FIELD),
    ("duplicate camera", mutate(["cameras", 1, "name"], "camera_0"), "cameras", INVALID_FIELD),
    ("missing K", mutate(["cameras", 0, "K"], _DELETE), "cameras[0].K", INVALID_FIELD),
    ("K as list", mutate(["cameras", 0, "K"], [[1, 0, 0]] * 3), "cameras[0].K", INVALID_FIELD),
    ("K NaN", mutate(["cameras", 2, "K"], lambda: arr(K_NAN)), "cameras[2].K", INVALID_FIELD),
    ("K shape", mutate(["cameras", 2, "K"], lambda: arr(np.eye(4))), "cameras[2].K", INVALID_FIELD),
    ("K int dtype", mutate(["cameras", 0, "K"], lambda: arr(np.eye(3, dtype=np.int32))), "cameras[0].K", INVALID_FIELD),
    ("T NaN", mutate(["cameras", 1, "T_world_camera"], nan_pose), "cameras[1].T_world_camera", INVALID_FIELD),
    ("T last row", mutate(["cameras", 1, "T_world_camera"], lambda: arr(np.ones((4, 4)))), "cameras[1].T_world_camera", INVALID_FIELD),
    ("color uint16", mutate(["cameras", 1, "color"], lambda: arr(COLOR.astype(np.uint16))), "cameras[1].color", INVALID_FIELD),
    ("color RGBA", mutate(["cameras", 1, "color"], lambda: arr(np.zeros((H, W, 4), np.uint8))), "cameras[1].color", INVALID_FIELD),
    ("depth misaligned", mutate(["cameras", 2, "depth"], lambda: arr(DEPTH[:, :-1])), "cameras[2].depth", INVALID_FIELD),
    ("depth float64", mutate(["cameras", 2, "depth"], lambda: arr(DEPTH.astype(np.float64))), "cameras[2].depth", INVALID_FIELD),
    ("dtype object", mutate(["cameras", 0, "K", "dtype"], "object"), "cameras[0].K", INVALID_FIELD),
    ("dtype big-endian", mutate(["cameras", 0, "K", "dtype"], ">f8"), "cameras[0].K", INVALID_FIELD),
    ("data short", mutate(["cameras", 2, "depth", "data"], b"\x00" * 10), "cameras[2].depth", MALFORMED),
    ("data a string", mutate(["cameras", 2, "depth", "data"], "abc"), "cameras[2].depth", MALFORMED),
    ("array missing shape", mutate(["cameras", 2, "depth", "shape"], _DELETE), "cameras[2].depth", MALFORMED),
    ("shape negative", mutate(["cameras", 2, "depth", "shape"], [-H, -W]), "cameras[2].depth", MALFORMED),
    ("shape floats", mutate(["cameras", 2, "depth", "shape"], [24.0, 32.0]), "cameras[2].depth", MALFORMED),
    ("unknown codec", mutate(["cameras", 2, "depth", "__nd__"], "png"), "cameras[2].depth", MALFORMED),
    ("array too large", mutate(["cameras", 3 - 1, "depth", "shape"], [10**6, 10**6]), "cameras[2].depth", TOO_LARGE),
    ("zstd corrupt", mutate(["cameras", 2, "depth"], corrupt("zstd", "uint16", [H, W], DEPTH)), "cameras[2].depth", MALFORMED),
    ("zstd wrong size", mutate(["cameras", 2, "depth"], zstd_wrong_size), "cameras[2].depth", MALFORMED),
    ("zstd garbage", mutate(["cameras", 2, "depth"], compressed(b"hello world", "zstd", "uint16", [H, W])), "cameras[2].depth", MALFORMED),
    ("lz4 corrupt", mutate(["cameras", 0, "depth"], corrupt("lz4", "uint16", [H, W], DEPTH)), "cameras[0].depth", MALFORMED),
    ("jpeg corrupt", mutate(["cameras", 1, "color"], corrupt("jpeg", "uint8", [H, W, 3], COLOR)), "cameras[1].color", MALFORMED),
    ("jpeg other size", mutate(["cameras", 1, "color"], jpeg_other_size), "cameras[1].color", MALFORMED),
    ("jpeg as depth", mutate(["cameras", 1, "depth"], compressed(b"\xff\xd8", "jpeg", "uint16", [H, W])), "cameras[1].depth", INVALID_FIELD),
    ("proprio missing", mutate(["proprio"], _DELETE), "proprio", INVALID_FIELD),
    ("joint_pos NaN", mutate(["proprio", "joint_pos"], lambda: arr(np.full(14, np.nan))), "proprio.joint_pos", INVALID_FIELD),
    ("ee_pose NaN", mutate(["proprio", "ee_pose"], lambda: arr(np.stack([np.eye(4), np.full((4, 4), np.nan)]))), "proprio.ee_pose", INVALID_FIELD),
    ("ee_pose shape", mutate(["proprio", "ee_pose"], lambda: arr(np.eye(4))), "proprio.ee_pose", INVALID_FIELD),
    ("demo action inf", mutate(["demo_action"], lambda: arr(np.array([np.inf], np.float32))), "demo_action", INVALID_FIELD),
    ("chunk NaN", mutate(["actions"], lambda: arr(np.full((4, 14), np.nan, np.float32)), chunk_body), "actions", INVALID_FIELD),
    ("chunk float64", mutate(["actions"], lambda: arr(np.zeros((4, 14))), chunk_body), "actions", INVALID_FIELD),
    ("chunk dim", mutate(["actions"], lambda: arr(np.zeros((4, 13), np.float32)), chunk_body), "actions", INVALID_FIELD),
    ("chunk space", mutate(["action_space"], "torque", chunk_body), "action_space", INVALID_FIELD),
    ("chunk dt zero", mutate(["dt"], 0.0, chunk_body), "dt", INVALID_FIELD),
    ("chunk dt inf", mutate(["dt"], float("inf"), chunk_body), "dt", INVALID_FIELD),
    ("chunk timings nested", mutate(["timings"], {"fields": nested(300)}, chunk_body), "timings.fields", INVALID_FIELD),
    ("error missing code", lambda: msgpack.packb(set_in(msgpack.unpackb(encode(Error(code="x", message="m"))), ["code"], _DELETE)), "code", INVALID_FIELD),
    ("info bad state", lambda: msgpack.packb(set_in(msgpack.unpackb(encode(ServerInfo(server_id="s", state="ready"))), ["state"], "sleeping")), "state", INVALID_FIELD),
    ("fields points shape", lambda: msgpack.packb(set_in(msgpack.unpackb(encode(FieldsDebug(robot_id="r", obs_seq=0, capture_time_ns=0, points=np.zeros((5, 3), np.float32), semantic=np.zeros((5, 1), np.float32)))), ["points"], arr(np.zeros((5, 2), np.float32)))), "points", INVALID_FIELD),
]  # fmt: skip


@pytest.mark.parametrize(("name", "make", "field", "code"), CASES, ids=[c[0] for c in CASES])
def test_malformed_payload_names_the_field(
    name: str, make: Callable[[], bytes], field: str, code: str
) -> None:
    with pytest.raises(ProtocolError) as info:
        decode(make())
    err = info.value
    assert (err.field, err.code) == (field, code), f"{name}: {err}"
    assert str(err).startswith(f"{field}: ")


def test_corpus_is_large_enough() -> None:
    assert len(CASES) >= 25


def test_payload_over_configured_limit() -> None:
    buf = encode(synthetic_observation(1, H, W), RAW)
    decode(buf, max_bytes=len(buf))  # exactly at the limit is fine
    with pytest.raises(ProtocolError) as info:
        decode(buf, max_bytes=len(buf) - 1)
    assert (info.value.field, info.value.code) == ("payload", TOO_LARGE)


def test_decompressed_array_over_limit_is_refused_before_decompressing() -> None:
    bomb = synthetic_observation(1, 256, 256)
    buf = encode(bomb, COMPRESSED)  # zeros-free but compressible depth
    with pytest.raises(ProtocolError) as info:
        decode(buf, max_bytes=len(buf) + 1000)  # payload fits, the decoded colour does not
    assert info.value.code == TOO_LARGE
    assert info.value.field == "cameras[0].color"


def test_expect_refuses_another_type() -> None:
    buf = msgpack.packb(chunk_body())
    with pytest.raises(ProtocolError) as info:
        decode(buf, expect=Observation)
    assert (info.value.field, info.value.code) == ("type", UNKNOWN_TYPE)
    assert isinstance(decode(buf, expect=(Observation, ActionChunk)), ActionChunk)
