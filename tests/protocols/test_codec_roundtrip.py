"""Property tests: every message survives encode -> decode (raw and compressed)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pydantic
import pytest
from gendp_protocols import COMPRESSED, RAW, Compression, decode, encode
from gendp_protocols.messages import ActionChunk, CameraFrame, Observation
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.protocols import strategies as S

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LOSSLESS = [RAW, Compression(depth="zstd"), Compression(depth="lz4", zstd_level=3)]


def assert_same(a: Any, b: Any, path: str = "", skip: frozenset[str] = frozenset()) -> None:
    """Deep equality of messages; arrays must match in dtype, shape and bits."""
    if isinstance(a, pydantic.BaseModel):
        assert type(a) is type(b), path
        for name in type(a).model_fields:
            p = f"{path}.{name}" if path else name
            if name not in skip:
                assert_same(getattr(a, name), getattr(b, name), p, skip)
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), path
        assert a.dtype == b.dtype and a.shape == b.shape, path
        np.testing.assert_array_equal(a, b, err_msg=path)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]", skip)
    else:
        assert a == b, path


@SETTINGS
@given(msg=S.messages, compression=st.sampled_from(LOSSLESS))
def test_lossless_round_trip_is_exact(msg: Any, compression: Compression) -> None:
    out = decode(encode(msg, compression))
    assert_same(msg, out)


@SETTINGS
@given(msg=S.messages)
def test_expect_accepts_the_right_type(msg: Any) -> None:
    assert type(decode(encode(msg), expect=type(msg))) is type(msg)


@SETTINGS
@given(obs=S.observations(), quality=st.integers(80, 100), depth=st.sampled_from(["zstd", "lz4"]))
def test_jpeg_colour_within_tolerance_and_depth_exact(
    obs: Observation, quality: int, depth: str
) -> None:
    opts = Compression(color="jpeg", depth=depth, jpeg_quality=quality)  # type: ignore[arg-type]
    out = decode(encode(obs, opts), expect=Observation)
    assert_same(obs, out, skip=frozenset({"color"}))
    for a, b in zip(obs.cameras, out.cameras):
        assert b.color.dtype == np.uint8 and b.color.shape == a.color.shape
        err = np.abs(a.color.astype(np.int16) - b.color.astype(np.int16))
        # 8x8 constant blocks: only chroma subsampling at block edges costs anything.
        assert err.mean() < 12, err.mean()


def test_jpeg_on_a_realistic_image_is_close() -> None:
    from gendp_protocols.synthetic import synthetic_observation

    obs = synthetic_observation(n_cameras=2, height=120, width=160, seed=3)
    raw, small = encode(obs, RAW), encode(obs, COMPRESSED)
    assert len(small) < len(raw) / 2
    out = decode(small, expect=Observation)
    for a, b in zip(obs.cameras, out.cameras):
        assert np.abs(a.color.astype(float) - b.color).mean() < 4
        np.testing.assert_array_equal(a.depth, b.depth)


def test_raw_arrays_are_zero_copy_views() -> None:
    chunk = ActionChunk(
        robot_id="r", obs_seq=1, obs_capture_time_ns=1, start_time_ns=2, dt=0.1,
        actions=np.ones((16, 14), np.float32), action_space="joint_pos",
    )  # fmt: skip
    out = decode(encode(chunk))
    assert not out.actions.flags.writeable  # a view on the received bytes, not a copy
    assert out.actions.base is not None


def test_unknown_fields_from_a_newer_minor_version_are_ignored() -> None:
    import msgpack
    from gendp_protocols.synthetic import synthetic_observation

    obs = synthetic_observation(n_cameras=1, height=16, width=16)
    body = msgpack.unpackb(encode(obs))
    body["v"] = "1.7"
    body["future_field"] = {"__nd__": "bogus", "anything": 1}  # never decoded
    body["cameras"][0]["exposure_us"] = 1000
    out = decode(msgpack.packb(body), expect=Observation)
    assert_same(obs, out)


@pytest.mark.parametrize("opts", [RAW, COMPRESSED])
def test_camera_frame_is_not_a_top_level_message(opts: Compression) -> None:
    from gendp_protocols.synthetic import synthetic_observation

    frame: CameraFrame = synthetic_observation(n_cameras=1, height=8, width=8).cameras[0]
    with pytest.raises(TypeError):
        encode(frame, opts)


def test_compression_options_are_validated() -> None:
    with pytest.raises(ValueError, match="jpeg_quality"):
        Compression(jpeg_quality=0)
    with pytest.raises(ValueError, match="depth"):
        Compression(depth="png")  # type: ignore[arg-type]
