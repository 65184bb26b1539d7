"""Access control on the protected (server) side, over mutually authenticated TLS.

A robot bridge may publish only its own observations and receive only its own actions;
only servers publish actions. Each denial is checked against a control run without access
control, in which the same message does arrive (so the test can fail).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
import zenoh
from gendp_client import PolicyClient, open_session
from gendp_client.security import AclSpec
from gendp_protocols import Keys

from tests.client.fake_server import FakeServer, make_observation
from tests.security.conftest import ROBOTS, SERVER, Lab, refusing_connect, tls_config

KEYS = Keys()
OWN, OTHER = ROBOTS
SETTLE_S = 0.5
"""Time for declarations to propagate and for a message that would arrive to arrive."""


class Spy:
    """Records every key that reaches a ``gendp/**`` subscriber on the protected side."""

    def __init__(self, session: zenoh.Session) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber("gendp/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))

    def seen(self) -> set[str]:
        with self._lock:
            return set(self.keys)

    def close(self) -> None:
        self._sub.undeclare()


def _acl() -> AclSpec:
    return AclSpec(servers=[SERVER], robots=list(ROBOTS))


@pytest.fixture(params=["acl", "no acl"])
def protected(request: pytest.FixtureRequest, lab: Lab, port: int) -> Iterator[tuple]:
    """(server session, robot session for OWN, acl on?) over mTLS."""
    acl = request.param == "acl"
    server_cfg = tls_config(
        lab, f"server-{SERVER}", port, listen=True, access_control=_acl() if acl else None
    )
    robot_cfg = tls_config(
        lab, f"robot-{OWN}", port, listen=False, zenoh_overrides=refusing_connect()
    )
    with open_session(server_cfg) as server, open_session(robot_cfg) as robot:
        yield server, robot, acl


def test_robot_publishes_only_its_own_observations(protected: tuple) -> None:
    server, robot, acl = protected
    spy = Spy(server)
    time.sleep(SETTLE_S)
    attempts = {
        KEYS.obs(OWN): True,  # allowed
        KEYS.obs(OTHER): False,  # another robot's observations
        KEYS.actions(OWN): False,  # any actions: only servers publish them
        KEYS.actions(OTHER): False,
        KEYS.errors(OWN): False,
        KEYS.alive_server("fake"): False,  # a put on a token key is not a token either
    }
    deadline = time.monotonic() + 3.0
    while KEYS.obs(OWN) not in spy.seen() and time.monotonic() < deadline:
        for key in attempts:
            robot.put(key, b"x")
        time.sleep(0.05)
    for key in attempts:
        robot.put(key, b"x")
    time.sleep(SETTLE_S)
    seen = spy.seen()
    spy.close()
    assert KEYS.obs(OWN) in seen
    if acl:
        assert seen == {KEYS.obs(OWN)}, f"denied keys arrived: {seen - {KEYS.obs(OWN)}}"
    else:  # control: without access control every attempt arrives
        assert seen == set(attempts)


def test_robot_receives_only_its_own_actions_and_infers_only_for_itself(
    protected: tuple,
) -> None:
    server, robot, acl = protected
    got: dict[str, list[bytes]] = {KEYS.actions(OWN): [], KEYS.actions(OTHER): []}
    subs = [
        robot.declare_subscriber(k, lambda s, k=k: got[k].append(s.payload.to_bytes())) for k in got
    ]
    infer = server.declare_queryable(KEYS.all_infer(), lambda q: q.reply(q.key_expr, b"chunk"))
    time.sleep(SETTLE_S)
    for _ in range(5):
        server.put(KEYS.actions(OWN), b"mine")
        server.put(KEYS.actions(OTHER), b"theirs")
        time.sleep(0.05)
    time.sleep(SETTLE_S)

    def answers(robot_id: str) -> list[bytes]:
        replies = robot.get(KEYS.infer(robot_id), payload=b"obs", timeout=1.0)
        return [r.ok.payload.to_bytes() for r in replies if r.ok]

    own_answers, other_answers = answers(OWN), answers(OTHER)
    for s in subs:
        s.undeclare()
    infer.undeclare()
    assert got[KEYS.actions(OWN)] and set(got[KEYS.actions(OWN)]) == {b"mine"}
    assert own_answers == [b"chunk"]
    if acl:
        assert got[KEYS.actions(OTHER)] == []
        assert other_answers == []
    else:
        assert got[KEYS.actions(OTHER)] and other_answers == [b"chunk"]


def test_policy_client_works_through_the_acl(lab: Lab, port: int) -> None:
    """The whole bridge protocol (liveliness, info handshake, obs -> chunk, infer) is allowed."""
    server_cfg = tls_config(lab, f"server-{SERVER}", port, listen=True, access_control=_acl())
    robot_cfg = tls_config(lab, f"robot-{OWN}", port, listen=False)
    with open_session(server_cfg) as server_session, open_session(robot_cfg) as robot_session:
        server = FakeServer(server_session, SERVER)
        chunks = []
        arrived = threading.Event()
        client = PolicyClient(
            robot_session, OWN, on_chunk=lambda c: (chunks.append(c), arrived.set())
        )
        try:
            info = client.connect(timeout_s=5.0)
            assert info.server_id == SERVER
            client.publish(make_observation(OWN, seq=3, h=48, w=64))
            assert arrived.wait(5.0)
            assert chunks[0].obs_seq == 3 and chunks[0].robot_id == OWN
            chunk = client.infer(make_observation(OWN, seq=4, h=48, w=64), timeout_s=5.0)
            assert chunk.obs_seq == 4
            deadline = time.monotonic() + 3.0
            while (OWN, True) not in server.robots_seen and time.monotonic() < deadline:
                time.sleep(0.05)
            assert (OWN, True) in server.robots_seen  # the robot's own token got through
        finally:
            client.close()
            server.close()


def test_an_impersonating_robot_is_held_to_its_certificate(lab: Lab, port: int) -> None:
    """A bridge with OTHER's certificate cannot publish as OWN, whatever it calls itself."""
    server_cfg = tls_config(lab, f"server-{SERVER}", port, listen=True, access_control=_acl())
    rogue_cfg = tls_config(lab, f"robot-{OTHER}", port, listen=False)
    with open_session(server_cfg) as server, open_session(rogue_cfg) as rogue:
        spy = Spy(server)
        time.sleep(SETTLE_S)
        for _ in range(10):
            rogue.put(KEYS.obs(OWN), b"forged")
            rogue.put(KEYS.obs(OTHER), b"own")
            time.sleep(0.05)
        time.sleep(SETTLE_S)
        seen = spy.seen()
        spy.close()
        assert seen == {KEYS.obs(OTHER)}


def test_acl_from_a_file_or_the_environment(tmp_path, lab: Lab) -> None:  # noqa: ANN001
    from gendp_client import SessionConfig, SessionConfigError

    spec = tmp_path / "acl.yaml"
    spec.write_text(f"servers: [{SERVER}]\nrobots: [{OWN}, {OTHER}]\n")
    cfg = SessionConfig.from_env({"GENDP_ZENOH_ACL": str(spec), "GENDP_ZENOH_TLS_MUTUAL": "0"})
    assert cfg.access_control == _acl() and cfg.tls_mutual is False
    session_file = tmp_path / "server.yaml"
    session_file.write_text(f"listen: [tls/localhost:7447]\naccess_control:\n  robots: [{OWN}]\n")
    native = SessionConfig.from_file(session_file).to_zenoh()
    assert '"robot-aloha-1"' in native.get_json("access_control/subjects")
    spec.write_text("robots: [a/b]\n")
    with pytest.raises(SessionConfigError, match="access_control"):
        SessionConfig.from_env({"GENDP_ZENOH_ACL": str(spec)})
