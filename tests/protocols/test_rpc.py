"""Protocol buffers for the gRPC API: pydantic <-> protobuf round trips, the same errors as the
codec (ProtocolError naming the field), status mapping, and that the checked-in generated code
is exactly what ``scripts/gen_proto.sh`` produces."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import grpc
import numpy as np
import pytest
from gendp_protocols.codec import COMPRESSED, RAW
from gendp_protocols.errors import ProtocolError
from gendp_protocols.messages import Error
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc.convert import (
    array_from_pb,
    array_to_pb,
    chunk_from_pb,
    chunk_to_pb,
    error_from_pb,
    error_to_pb,
    info_from_pb,
    info_to_pb,
    observation_from_pb,
    observation_to_pb,
)
from gendp_protocols.rpc.status import STATUS_OF_CODE, error_details, status_of
from gendp_protocols.synthetic import synthetic_observation
from hypothesis import HealthCheck, given, settings

from tests.protocols.strategies import action_chunks, errors, observations, server_infos

ROOT = Path(__file__).resolve().parents[2]
RPC = ROOT / "protocols/src/gendp_protocols/rpc"
GENERATED = ("gendp_v1_pb2.py", "gendp_v1_pb2.pyi", "gendp_v1_pb2_grpc.py")


def _same_arrays(a, b) -> None:
    if a is None:
        assert b is None
        return
    assert a.dtype == b.dtype and a.shape == b.shape
    np.testing.assert_array_equal(a, b)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(observations())
def test_observation_round_trip_through_protobuf_bytes(obs) -> None:
    wire = observation_to_pb(obs).SerializeToString()
    back = observation_from_pb(pb.Observation.FromString(wire))
    assert (back.robot_id, back.episode_id, back.seq, back.capture_time_ns) == (
        obs.robot_id, obs.episode_id, obs.seq, obs.capture_time_ns)  # fmt: skip
    assert [c.name for c in back.cameras] == [c.name for c in obs.cameras]
    for c, d in zip(obs.cameras, back.cameras):
        assert c.capture_time_ns == d.capture_time_ns
        for name in ("color", "depth", "K", "T_world_camera"):
            _same_arrays(getattr(c, name), getattr(d, name))
    for name in ("joint_pos", "ee_pose", "gripper", "T_world_base"):
        _same_arrays(getattr(obs.proprio, name), getattr(back.proprio, name))
    _same_arrays(obs.demo_action, back.demo_action)
    assert back.demo_action_space == obs.demo_action_space


@settings(max_examples=30, deadline=None)
@given(action_chunks())
def test_chunk_round_trip(chunk) -> None:
    back = chunk_from_pb(pb.ActionChunk.FromString(chunk_to_pb(chunk).SerializeToString()))
    assert back.model_dump(exclude={"actions"}) == chunk.model_dump(exclude={"actions"})
    _same_arrays(chunk.actions, back.actions)


@settings(max_examples=30, deadline=None)
@given(server_infos())
def test_server_info_round_trip(info) -> None:
    back = info_from_pb(pb.ServerInfo.FromString(info_to_pb(info).SerializeToString()))
    assert back == info


@settings(max_examples=30, deadline=None)
@given(errors())
def test_error_round_trip(err) -> None:
    assert error_from_pb(pb.Error.FromString(error_to_pb(err).SerializeToString())) == err


def test_compressed_observation_round_trip_keeps_depth_exact() -> None:
    obs = synthetic_observation(4, 120, 160, seed=1)
    m = observation_to_pb(obs, COMPRESSED)
    assert m.cameras[0].color.codec == "jpeg" and m.cameras[0].depth.codec == "zstd"
    assert m.ByteSize() < observation_to_pb(obs, RAW).ByteSize() / 2
    back = observation_from_pb(pb.Observation.FromString(m.SerializeToString()))
    for c, d in zip(obs.cameras, back.cameras):
        np.testing.assert_array_equal(c.depth, d.depth)
        assert np.abs(c.color.astype(int) - d.color.astype(int)).mean() < 10


def test_full_size_four_camera_observation_fits_the_default_limit() -> None:
    obs = synthetic_observation(4, 480, 640, seed=0)
    wire = observation_to_pb(obs).SerializeToString()
    assert 5_000_000 < len(wire) < 64 * 1024 * 1024
    back = observation_from_pb(pb.Observation.FromString(wire))
    assert back.cameras[3].color.shape == (480, 640, 3)


def _obs_pb() -> pb.Observation:
    return observation_to_pb(synthetic_observation(2, 24, 32, seed=2))


@pytest.mark.parametrize(
    ("change", "field", "code"),
    [
        (lambda m: setattr(m, "protocol_version", "2.0"), "protocol_version", "version_mismatch"),
        (lambda m: setattr(m, "protocol_version", "x"), "protocol_version", "invalid_field"),
        (lambda m: m.cameras[1].ClearField("depth"), "cameras[1].depth", "invalid_field"),
        (lambda m: m.ClearField("proprio"), "proprio.joint_pos", "invalid_field"),
        (lambda m: setattr(m.cameras[0].color, "dtype", "object"), "cameras[0].color", "invalid_field"),
        (lambda m: setattr(m.cameras[0].depth, "data", b"12"), "cameras[0].depth", "malformed"),
        (lambda m: setattr(m.cameras[1].K, "codec", "gzip"), "cameras[1].K", "malformed"),
        (lambda m: m.cameras[1].T_world_camera.CopyFrom(array_to_pb(np.full((4, 4), np.nan))),
         "cameras[1].T_world_camera", "invalid_field"),
        (lambda m: setattr(m, "seq", -1), "seq", "invalid_field"),
        (lambda m: m.proprio.joint_pos.CopyFrom(array_to_pb(np.zeros((2, 2)))),
         "proprio.joint_pos", "invalid_field"),
    ],
)  # fmt: skip
def test_bad_observations_raise_protocol_error_naming_the_field(change, field, code) -> None:
    m = _obs_pb()
    change(m)
    with pytest.raises(ProtocolError) as e:
        observation_from_pb(m)
    assert (e.value.field, e.value.code) == (field, code), str(e.value)


def test_array_over_the_limit_is_too_large() -> None:
    m = array_to_pb(np.zeros((100, 100), np.float32))
    with pytest.raises(ProtocolError) as e:
        array_from_pb(m, "cameras[0].depth", max_bytes=1000)
    assert (e.value.field, e.value.code) == ("cameras[0].depth", "too_large")


def test_every_wire_error_code_has_a_status_and_the_details_name_the_field() -> None:
    from gendp_protocols import errors as codes

    names = [v for k, v in vars(codes).items() if k.isupper() and isinstance(v, str)]
    assert set(names) <= set(STATUS_OF_CODE), set(names) - set(STATUS_OF_CODE)
    err = Error(code="camera_mismatch", field="cameras", message="expected 4 cameras")
    assert status_of(err) == grpc.StatusCode.INVALID_ARGUMENT
    assert error_details(err) == "cameras: expected 4 cameras"


def test_checked_in_generated_code_matches_gen_proto(tmp_path: Path) -> None:
    subprocess.run(
        ["bash", str(ROOT / "scripts/gen_proto.sh"), str(tmp_path)],
        check=True,
        env={"PY": sys.executable, "PATH": "/usr/bin:/bin"},
        capture_output=True,
        timeout=120,
    )
    for name in GENERATED:
        fresh = (tmp_path / "gendp_protocols/rpc" / name).read_text()
        assert fresh == (RPC / name).read_text(), f"{name} is stale: run scripts/gen_proto.sh"
