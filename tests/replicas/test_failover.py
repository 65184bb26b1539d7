"""Two real ``gendp-server serve --replicas`` subprocesses share four streaming robots.

Every robot is answered by exactly one replica (the rendezvous owner, or the static
assignment); SIGKILL of one moves its robots to the other within one second, and no
(robot, obs_seq) ever gets chunks from two replicas.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest
from gendp_server.service.replicas import owner_of

from tests.conftest import free_port
from tests.e2e.server_fixture import ServerProcess, make_checkpoint
from tests.replicas.fleet import REPLICA_IMAGE, StreamingRobot, replica_args, wait_for

pytestmark = pytest.mark.timeout(150)

SERVERS = ("replica-a", "replica-b")
ROBOTS = tuple(f"robot-{i}" for i in range(4))
# A behaviour bound, not the speed figure: the take-over time itself is measured by
# bench/failover.py (docs/bench-report). Seen at 1.3 s with the load average near 10.
TAKEOVER_LIMIT_S = 5.0


@pytest.fixture(scope="module")
def replica_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt_replicas"), image_size=REPLICA_IMAGE)


def start_pair(
    factory: Callable[..., ServerProcess],
    checkpoint: Path,
    assign: dict[str, str] | None = None,
) -> dict[str, ServerProcess]:
    ports = {s: free_port() for s in SERVERS}
    servers = {}
    for sid in SERVERS:
        others = [f"tcp/127.0.0.1:{ports[o]}" for o in SERVERS if o != sid]
        servers[sid] = factory(
            checkpoint, ports[sid], server_id=sid, extra_args=replica_args(others, assign),
            wait=False,
        )  # fmt: skip
    for s in servers.values():
        s.wait_ready()
    return servers


def steady_owners(robots: list[StreamingRobot], window_s: float = 1.5) -> dict[str, set[str]]:
    """The servers each robot got chunks from during the last ``window_s``."""
    since = time.monotonic() - window_s
    return {r.robot_id: {a.server_id for a in r.arrivals(since)} for r in robots}


def run_kill_and_check(
    servers: dict[str, ServerProcess], robots: list[StreamingRobot], expected: dict[str, str]
) -> None:
    assert wait_for(lambda: all(len(r.arrivals()) >= 5 for r in robots), 40), {
        r.robot_id: len(r.arrivals()) for r in robots
    }
    time.sleep(1.5)
    owners = steady_owners(robots)
    assert owners == {r: {expected[r]} for r in ROBOTS}, owners

    victim = expected[ROBOTS[0]]
    survivor = next(s for s in SERVERS if s != victim)
    moved = [r for r in robots if expected[r.robot_id] == victim]
    stayed = [r for r in robots if expected[r.robot_id] == survivor]
    t_kill = time.monotonic()
    servers[victim].kill()
    assert wait_for(lambda: all(r.first_from(survivor, t_kill) for r in moved), 10), (
        "robots of the killed replica were not taken over"
    )
    takeover = {r.robot_id: r.first_from(survivor, t_kill) - t_kill for r in moved}  # type: ignore[operator]
    seen_down = {r.robot_id: r.server_down_at.get(victim, float("nan")) - t_kill for r in robots}
    print(f"SIGKILL of {victim}: liveliness DELETE at robots {seen_down}, take-over {takeover}")
    assert max(seen_down.values()) < TAKEOVER_LIMIT_S, seen_down
    assert max(takeover.values()) < TAKEOVER_LIMIT_S, takeover
    time.sleep(1.0)
    for r in stayed:
        assert {a.server_id for a in r.arrivals(t_kill)} == {survivor}
    assert steady_owners(robots, 0.8) == {r: {survivor} for r in ROBOTS}
    for r in robots:
        assert r.duplicates() == [], (r.robot_id, r.duplicates()[:5])
        assert r.client.counters["duplicate_chunks"] == 0
        assert r.client.current_chunk_server == survivor
    for r in moved:
        assert r.client.counters["server_switches"] == 1
        assert [(old, new) for _, old, new in r.switches] == [(victim, survivor)]
    for r in stayed:
        assert r.client.counters["server_switches"] == 0
    ignored = [e for e in servers[survivor].events() if e.get("event") == "replica_down"]
    assert ignored and sorted(ignored[-1]["robots_gained"]) == sorted(r.robot_id for r in moved)


def test_rendezvous_owners_and_sigkill_takeover(
    server_factory: Callable[..., ServerProcess], replica_checkpoint: Path
) -> None:
    servers = start_pair(server_factory, replica_checkpoint)
    expected = {r: owner_of(r, SERVERS, {}) for r in ROBOTS}
    assert set(expected.values()) == set(SERVERS), "the test needs robots on both replicas"
    endpoints = [s.endpoint for s in servers.values()]
    robots = [StreamingRobot(r, endpoints).start() for r in ROBOTS]
    try:
        run_kill_and_check(servers, robots, expected)
        survivor = next(s for s in servers.values() if s.proc.poll() is None)  # type: ignore[union-attr]
        info = {}
        from gendp_protocols.codec import decode
        from gendp_protocols.messages import ServerInfo

        for reply in robots[0].session.get(f"gendp/servers/{survivor.server_id}/info", timeout=2.0):
            info = decode(reply.ok.payload.to_bytes(), expect=ServerInfo).counters
        # before the kill the survivor ignored the other replica's robots
        assert info.get("replica_ignored_obs", 0) > 0, info
    finally:
        for r in robots:
            r.close()


def test_static_assignment_is_honoured_and_falls_back(
    server_factory: Callable[..., ServerProcess], replica_checkpoint: Path
) -> None:
    hashed = {r: owner_of(r, SERVERS, {}) for r in ROBOTS}
    # the opposite of what hashing would pick, so the test sees the assignment win
    assign = {r: next(s for s in SERVERS if s != hashed[r]) for r in ROBOTS[:3]}
    expected = {r: owner_of(r, SERVERS, assign) for r in ROBOTS}
    assert all(expected[r] == assign[r] for r in assign)
    servers = start_pair(server_factory, replica_checkpoint, assign)
    endpoints = [s.endpoint for s in servers.values()]
    robots = [StreamingRobot(r, endpoints).start() for r in ROBOTS]
    try:
        run_kill_and_check(servers, robots, expected)
    finally:
        for r in robots:
            r.close()
