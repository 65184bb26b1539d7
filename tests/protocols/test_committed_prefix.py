"""``Observation.committed_prefix`` and ``ActionChunk.prefix_steps`` (protocol 1.2).

Round trips through the msgpack codec and protobuf; an old (1.1) decoder drops the new keys
unread and an old sender's message decodes with no prefix, in both directions.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pydantic
import pytest
from gendp_protocols import codec
from gendp_protocols.codec import decode, encode
from gendp_protocols.errors import ProtocolError
from gendp_protocols.messages import (
    ActionChunk,
    CommittedPrefix,
    Observation,
    WireMessage,
)
from gendp_protocols.rpc import convert
from gendp_protocols.synthetic import synthetic_observation


def _prefix() -> CommittedPrefix:
    a = np.linspace(-0.5, 0.5, 6 * 14, dtype=np.float32).reshape(6, 14)
    return CommittedPrefix(
        actions=a,
        start_time_ns=1_700_000_000_000_000_000,
        dt=0.1,
        committed_steps=3,
        delay_ms=312.5,
    )


def _obs(prefix: CommittedPrefix | None) -> Observation:
    obs = synthetic_observation(1, 24, 32, seed=0, robot_id="r1")
    return obs.model_copy(update={"committed_prefix": prefix})


def _same_prefix(got: CommittedPrefix | None, want: CommittedPrefix) -> None:
    assert got is not None
    np.testing.assert_array_equal(got.actions, want.actions)
    assert (got.start_time_ns, got.dt, got.committed_steps, got.delay_ms) == (
        want.start_time_ns,
        want.dt,
        want.committed_steps,
        want.delay_ms,
    )
    assert got.n_committed == 3 and got.action_time_ns(2) == want.start_time_ns + 200_000_000


def _old_observation_class() -> type[WireMessage]:
    """Observation as a 1.1 receiver knows it: every field but ``committed_prefix``."""
    fields = {
        name: (info.annotation, info)
        for name, info in Observation.model_fields.items()
        if name != "committed_prefix"
    }
    old = pydantic.create_model("Observation", __base__=WireMessage, **fields)  # type: ignore[call-overload]
    old.TYPE = "Observation"
    return old


def test_prefix_round_trips_through_the_codec() -> None:
    p = _prefix()
    got = decode(encode(_obs(p)), expect=Observation)
    _same_prefix(got.committed_prefix, p)
    assert decode(encode(_obs(None)), expect=Observation).committed_prefix is None


def test_prefix_round_trips_through_protobuf() -> None:
    p = _prefix()
    m = convert.observation_to_pb(_obs(p))
    _same_prefix(
        convert.observation_from_pb(type(m).FromString(m.SerializeToString())).committed_prefix, p
    )
    bare = convert.observation_to_pb(_obs(None))
    assert not bare.HasField("committed_prefix")  # what an old client sends
    assert convert.observation_from_pb(bare).committed_prefix is None
    all_committed = p.model_copy(update={"committed_steps": None})
    back = convert.observation_from_pb(convert.observation_to_pb(_obs(all_committed)))
    assert back.committed_prefix is not None and back.committed_prefix.committed_steps is None


def test_chunk_prefix_steps_round_trips_and_defaults_to_zero() -> None:
    chunk = ActionChunk(
        robot_id="r1",
        obs_seq=3,
        obs_capture_time_ns=10,
        start_time_ns=10,
        dt=0.1,
        actions=np.zeros((15, 14), np.float32),
        action_space="joint_pos",
        prefix_steps=3,
    )
    assert decode(encode(chunk), expect=ActionChunk).prefix_steps == 3
    assert convert.chunk_from_pb(convert.chunk_to_pb(chunk)).prefix_steps == 3
    raw = msgpack.unpackb(encode(chunk))
    del raw["prefix_steps"]
    raw["v"] = "1.1"  # an old server's chunk
    assert decode(msgpack.packb(raw, use_bin_type=True), expect=ActionChunk).prefix_steps == 0


def test_new_client_old_server_drops_the_prefix_unread(monkeypatch: pytest.MonkeyPatch) -> None:
    old = _old_observation_class()
    monkeypatch.setitem(codec.MESSAGE_TYPES, "Observation", old)
    got = decode(encode(_obs(_prefix())))
    assert type(got) is old and not hasattr(got, "committed_prefix")
    assert got.seq == 0 and len(got.cameras) == 1


def test_old_client_new_server_means_no_prefix() -> None:
    raw = msgpack.unpackb(encode(_obs(_prefix())))
    del raw["committed_prefix"]
    raw["v"] = "1.1"
    got = decode(msgpack.packb(raw, use_bin_type=True), expect=Observation)
    assert got.committed_prefix is None and not got.history_only


@pytest.mark.parametrize(
    ("update", "field"),
    [
        ({"committed_steps": 7}, "committed_prefix.committed_steps"),
        ({"dt": 0.0}, "committed_prefix.dt"),
        ({"actions": {"__nd__": "raw", "dtype": "float32", "shape": [2], "data": b"\0" * 8}},
         "committed_prefix.actions"),
    ],
)  # fmt: skip
def test_a_bad_prefix_is_refused_naming_its_field(update: dict, field: str) -> None:
    raw = msgpack.unpackb(encode(_obs(_prefix())))
    raw["committed_prefix"].update(update)
    with pytest.raises(ProtocolError) as e:
        decode(msgpack.packb(raw, use_bin_type=True), expect=Observation)
    assert e.value.field == field, e.value
