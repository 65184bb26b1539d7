"""The decode allowance of one message: total decoded bytes and number of arrays, checked
before anything is decompressed (issue 16 item 8)."""

from __future__ import annotations

import tracemalloc

import msgpack
import numpy as np
import pytest
from gendp_protocols.codec import MAX_ARRAYS, decode, encode
from gendp_protocols.errors import ProtocolError
from gendp_protocols.messages import Observation
from gendp_protocols.synthetic import synthetic_observation
from numcodecs import Zstd

MIB = 1024 * 1024


def _bomb(n_cameras: int, shape: tuple[int, ...]) -> bytes:
    """A small payload whose cameras' zstd colour arrays each decode to ``prod(shape)``."""
    obs = synthetic_observation(1, 8, 8)
    d = msgpack.unpackb(encode(obs), raw=False)
    compressed = Zstd(level=1).encode(np.zeros(shape, np.uint8))
    cam = d["cameras"][0]
    d["cameras"] = []
    for i in range(n_cameras):
        c = dict(cam, name=f"cam{i}")
        c["color"] = {"__nd__": "zstd", "dtype": "uint8", "shape": list(shape), "data": compressed}
        d["cameras"].append(c)
    return msgpack.packb(d, use_bin_type=True)


def test_thirty_16mib_zstd_arrays_are_refused_within_the_limit() -> None:
    payload = _bomb(30, (16 * MIB // 3, 1, 3))
    assert len(payload) < 100_000
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError) as e:
            decode(payload, expect=Observation, max_bytes=64 * MIB)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert (e.value.code, e.value.field) == ("too_large", "cameras[3].color")
    assert peak < 64 * MIB + 8 * MIB  # was ~400 MiB: every array decompressed first
    assert e.value.seq == 0  # the frame is named


def test_more_arrays_than_allowed_are_refused_before_decoding_them() -> None:
    payload = _bomb(MAX_ARRAYS, (1, 1, 3))
    with pytest.raises(ProtocolError) as e:
        decode(payload, expect=Observation)
    assert e.value.code == "too_large" and "arrays in one message" in e.value.detail
