"""The ownership rule and the replica settings, without servers."""

from __future__ import annotations

import pytest
from gendp_client.session import SessionConfig
from gendp_server.cli import _parser, _settings
from gendp_server.service.replicas import (
    KEEP_ALIVE_KEY,
    LEASE_KEY,
    ReplicaSettings,
    owner_of,
)
from pydantic import ValidationError

LIVE = {"s1", "s2", "s3"}
ROBOTS = [f"robot-{i}" for i in range(200)]


def test_rendezvous_moves_only_the_robots_of_the_replica_that_left() -> None:
    before = {r: owner_of(r, LIVE, {}) for r in ROBOTS}
    assert set(before.values()) == LIVE  # every replica gets some of 200 robots
    after = {r: owner_of(r, LIVE - {"s2"}, {}) for r in ROBOTS}
    for r in ROBOTS:
        if before[r] != "s2":
            assert after[r] == before[r], r
        else:
            assert after[r] in {"s1", "s3"}
    assert owner_of("robot-0", [], {}) is None


def test_static_assignment_wins_while_its_server_is_live() -> None:
    hashed = owner_of("robot-7", LIVE, {})
    other = sorted(LIVE - {hashed})[0]
    assert owner_of("robot-7", LIVE, {"robot-7": other}) == other
    assert owner_of("robot-7", LIVE - {other}, {"robot-7": other}) == owner_of(
        "robot-7", LIVE - {other}, {}
    )


def test_settings_assignment_enables_and_sets_the_lease() -> None:
    s = ReplicaSettings(assignment={"robot-1": "s1"})
    assert s.enabled
    cfg = s.session_config(SessionConfig(zenoh_overrides={LEASE_KEY: 3000}))
    assert cfg.zenoh_overrides == {LEASE_KEY: 3000, KEEP_ALIVE_KEY: 4}
    with pytest.raises(ValidationError, match="replicas.assignment"):
        ReplicaSettings(assignment={"robot/1": "s1"})


def test_cli_flags(tmp_path: object) -> None:
    args = _parser().parse_args(
        ["serve", "--checkpoint", ".", "--assign", "robot-1=s2", "--server-id", "s1"]
    )
    st = _settings(args, need_checkpoint=True)
    assert st.replicas.enabled and st.replicas.assignment == {"robot-1": "s2"}
    bad = _parser().parse_args(["serve", "--checkpoint", ".", "--assign", "robot-1"])
    with pytest.raises(ValueError, match="--assign"):
        _settings(bad, need_checkpoint=True)
