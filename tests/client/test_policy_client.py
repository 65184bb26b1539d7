"""PolicyClient against a fake server over a real zenoh session on loopback."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import zenoh
from gendp_client import (
    INCOMPATIBLE_SERVER,
    IncompatibleServer,
    NoServer,
    PolicyClient,
    ServerError,
    loopback,
    open_session,
)
from gendp_protocols import ActionChunk, Error, Keys, ServerInfo, encode

from tests.client.fake_server import (
    CAMERAS,
    EPISODE_SEND_ERROR,
    EPISODE_SEND_GARBAGE,
    FakeServer,
    expected_color_mean,
    make_observation,
)

ROBOT = "aloha-1"


@pytest.fixture
def server_session(port: int) -> Iterator[zenoh.Session]:
    with open_session(loopback(port, listen=True)) as s:
        yield s


@pytest.fixture
def client_session(port: int, server_session: zenoh.Session) -> Iterator[zenoh.Session]:
    with open_session(loopback(port)) as s:
        yield s


class Inbox:
    """Collects callback deliveries so a test can wait for them."""

    def __init__(self) -> None:
        self.chunks: queue.Queue[ActionChunk] = queue.Queue()
        self.errors: queue.Queue[Error] = queue.Queue()
        self.servers: queue.Queue[tuple[str, bool]] = queue.Queue()

    def callbacks(self) -> dict:
        """Constructor arguments: callbacks given there see the very first events."""
        return {
            "on_chunk": self.chunks.put,
            "on_error": self.errors.put,
            "on_server": lambda sid, alive: self.servers.put((sid, alive)),
        }


def publish_until(client: PolicyClient, inbox_q: queue.Queue, make_obs, timeout_s: float = 5.0):  # noqa: ANN001
    """Publish until something arrives (the server's subscription takes a moment to reach us)."""
    deadline = time.monotonic() + timeout_s
    seq = 0
    while time.monotonic() < deadline:
        obs = make_obs(seq)
        client.publish(obs)
        try:
            return obs, inbox_q.get(timeout=0.3)
        except queue.Empty:
            seq += 1
    raise AssertionError("nothing arrived")


def test_handshake_obs_chunks_and_errors(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-a")
    inbox = Inbox()
    with PolicyClient(
        client_session, ROBOT, accept_action_spaces=["joint_pos"], **inbox.callbacks()
    ) as c:
        info = c.connect(timeout_s=5)
        assert isinstance(info, ServerInfo)
        assert (info.server_id, info.action_space, info.action_dim) == ("srv-a", "joint_pos", 14)
        assert info.cameras == CAMERAS
        assert c.server_alive and c.server_id == "srv-a"
        assert inbox.servers.get(timeout=2) == ("srv-a", True)

        # a real 4-camera 640x480 frame goes out, the chunk answering it comes back
        obs, got = publish_until(c, inbox.chunks, lambda s: make_observation(ROBOT, s))
        assert got.obs_seq == obs.seq and got.robot_id == ROBOT
        assert got.actions.shape == (16, 14)
        assert got.actions[0, 1] == pytest.approx(expected_color_mean(obs), rel=1e-6)
        received = server.received[-1]
        assert len(received.cameras) == 4
        assert received.cameras[2].color.shape == (480, 640, 3)
        np.testing.assert_array_equal(received.cameras[3].depth, obs.cameras[3].depth)
        assert c.latest_chunk() is not None and c.latest_chunk().obs_seq == got.obs_seq

        # an Error on .../errors reaches on_error with its field
        _, err = publish_until(
            c, inbox.errors, lambda s: make_observation(ROBOT, 100 + s, EPISODE_SEND_ERROR)
        )
        assert (err.code, err.field, err.server_id) == (
            "camera_mismatch",
            "cameras[0].name",
            "srv-a",
        )

        # a malformed chunk is reported, not raised, and the client keeps working
        c.publish(make_observation(ROBOT, 200, EPISODE_SEND_GARBAGE))
        err = inbox.errors.get(timeout=5)
        assert err.code == "malformed" and "malformed chunk" in err.message
        assert c.counters["malformed_chunks"] == 1
        c.publish(make_observation(ROBOT, 201))
        assert inbox.chunks.get(timeout=5).obs_seq == 201

        # the server sees the robot's liveliness token
        assert (ROBOT, True) in server.robots_seen
    server.close()


def test_infer_returns_a_chunk_or_raises_the_server_error(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-a", action_space="ee_pose", action_dim=20)
    with PolicyClient(client_session, ROBOT) as c:
        c.connect(timeout_s=5)
        obs = make_observation(ROBOT, 7)
        chunk = c.infer(obs, timeout_s=5)
        assert chunk.obs_seq == 7 and chunk.action_space == "ee_pose"
        assert chunk.actions.shape == (16, 20)
        assert chunk.actions[0, 1] == pytest.approx(expected_color_mean(obs), rel=1e-6)
        with pytest.raises(ServerError, match="not_ready") as exc:
            c.infer(make_observation(ROBOT, 8, EPISODE_SEND_ERROR), timeout_s=5)
        assert exc.value.error.seq == 8
        with pytest.raises(ValueError, match="robot_id"):
            c.infer(make_observation("someone-else", 9))
    server.close()


def test_infer_times_out_without_a_server(client_session: zenoh.Session) -> None:
    with PolicyClient(client_session, ROBOT) as c:
        with pytest.raises(TimeoutError, match="infer"):
            c.infer(make_observation(ROBOT, 0, h=48, w=64), timeout_s=0.3)


def test_refuses_an_action_space_it_does_not_accept(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-ee", action_space="ee_pose", action_dim=20)
    with PolicyClient(client_session, ROBOT, accept_action_spaces=["joint_pos"]) as c:
        with pytest.raises(IncompatibleServer, match="action_space.*'ee_pose'") as exc:
            c.connect(timeout_s=2)
        assert exc.value.field == "action_space" and exc.value.server_id == "srv-ee"
        assert not c.server_alive
    server.close()


def test_refuses_another_protocol_major_version(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-v2", protocol_version="2.0")
    with PolicyClient(client_session, ROBOT) as c:
        with pytest.raises(IncompatibleServer, match="protocol_version.*2.0") as exc:
            c.connect(timeout_s=2)
        assert exc.value.field == "protocol_version"
    server.close()


def test_refuses_a_newer_wire_envelope(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    """A server whose messages are themselves stamped with major version 2."""
    keys = Keys()
    body = msgpack.unpackb(encode(ServerInfo(server_id="srv-new", state="ready")))
    body["v"] = "2.3"

    def on_info(query: zenoh.Query) -> None:
        query.reply(query.key_expr, msgpack.packb(body, use_bin_type=True))

    q = server_session.declare_queryable(keys.server_info("srv-new"), on_info)
    tok = server_session.liveliness().declare_token(keys.alive_server("srv-new"))
    with PolicyClient(client_session, ROBOT) as c:
        with pytest.raises(IncompatibleServer, match="protocol_version.*2.3"):
            c.connect(timeout_s=2)
    tok.undeclare()
    q.undeclare()


def test_picks_the_compatible_server_among_several(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    bad = FakeServer(server_session, "a-ee", action_space="ee_pose", action_dim=20)
    good = FakeServer(server_session, "b-joint")
    with PolicyClient(client_session, ROBOT, accept_action_spaces=["joint_pos"]) as c:
        deadline = time.monotonic() + 3
        while len(c.alive_servers()) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.connect(timeout_s=3).server_id == "b-joint"
    bad.close()
    good.close()


def test_connect_without_a_server_times_out(client_session: zenoh.Session) -> None:
    with PolicyClient(client_session, ROBOT) as c:
        t0 = time.monotonic()
        with pytest.raises(NoServer, match="gendp/alive/servers"):
            c.connect(timeout_s=0.5)
        assert time.monotonic() - t0 < 3


def test_reports_server_leaving_and_rehandshakes_when_it_returns(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-a")
    inbox = Inbox()
    with PolicyClient(client_session, ROBOT, **inbox.callbacks()) as c:
        c.connect(timeout_s=5)
        assert inbox.servers.get(timeout=2) == ("srv-a", True)
        server.close()
        assert inbox.servers.get(timeout=5) == ("srv-a", False)
        assert not c.server_alive
        server = FakeServer(server_session, "srv-a", action_dim=7)  # came back, changed
        assert inbox.servers.get(timeout=5) == ("srv-a", True)
        deadline = time.monotonic() + 5
        while c.info.action_dim != 7 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.server_alive and c.info.action_dim == 7
        assert c.counters["handshakes"] == 2
    server.close()


def test_rehandshake_refusal_is_reported_through_on_error(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-a")
    inbox = Inbox()
    with PolicyClient(
        client_session, ROBOT, accept_action_spaces=["joint_pos"], **inbox.callbacks()
    ) as c:
        c.connect(timeout_s=5)
        server.close()
        server = FakeServer(server_session, "srv-a", action_space="ee_pose", action_dim=20)
        err = inbox.errors.get(timeout=5)
        assert err.code == INCOMPATIBLE_SERVER and err.field == "action_space"
        assert c.info.action_space == "joint_pos"  # kept the last good handshake
    server.close()


def test_rejects_unknown_accepted_action_space(client_session: zenoh.Session) -> None:
    with pytest.raises(ValueError, match="accept_action_spaces"):
        PolicyClient(client_session, ROBOT, accept_action_spaces=["torque"])


def test_wait_ready_polls_until_the_server_is_ready(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-warm")
    server.info = server.info.model_copy(update={"state": "warming"})
    with PolicyClient(client_session, ROBOT) as c:
        assert c.connect(timeout_s=5).state == "warming"
        with pytest.raises(NoServer, match="still 'warming'"):
            c.wait_ready(timeout_s=0.5, poll_s=0.1)
        server.info = server.info.model_copy(update={"state": "ready"})
        assert c.wait_ready(timeout_s=5, poll_s=0.1).state == "ready"
    server.close()


def test_invalid_chunks_are_reported_with_their_field(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-a")
    inbox = Inbox()
    keys = Keys()
    with PolicyClient(
        client_session, ROBOT, accept_action_spaces=["joint_pos"], **inbox.callbacks()
    ) as c:
        c.connect(timeout_s=5)
        good = server.chunk_for(make_observation(ROBOT, 3, h=48, w=64))
        body = msgpack.unpackb(encode(good))
        body["actions"]["dtype"] = "float64"  # 8-byte items: data length no longer fits
        wrong_dtype = msgpack.packb(body, use_bin_type=True)
        foreign = encode(good.model_copy(update={"robot_id": "someone-else"}))
        ee = encode(
            good.model_copy(
                update={"action_space": "ee_pose", "actions": np.zeros((16, 20), np.float32)}
            )
        )
        pub = server_session.declare_publisher(keys.actions(ROBOT))
        time.sleep(0.2)  # the client's subscription reaches the server session
        fields = []
        for payload in (wrong_dtype, foreign, ee):
            pub.put(payload)
            fields.append(inbox.errors.get(timeout=5).field)
        assert fields == ["actions", "robot_id", "action_space"]
        assert inbox.chunks.empty() and c.latest_chunk() is None
        pub.put(encode(good))
        assert inbox.chunks.get(timeout=5).obs_seq == 3
        pub.undeclare()
    server.close()


def test_publish_from_many_threads(
    server_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    server = FakeServer(server_session, "srv-a")
    inbox = Inbox()
    with PolicyClient(client_session, ROBOT, **inbox.callbacks()) as c:
        c.connect(timeout_s=5)
        publish_until(c, inbox.chunks, lambda s: make_observation(ROBOT, 10_000 + s, h=48, w=64))
        obs = [make_observation(ROBOT, seq, h=48, w=64) for seq in range(40)]

        def send(part: list) -> None:  # noqa: ANN001
            for o in part:
                c.publish(o)

        threads = [threading.Thread(target=send, args=(obs[i::4],)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        got = set()
        deadline = time.monotonic() + 30  # generous: a loaded box delays, it must not lose
        # (a late chunk of the warm-up above can still arrive: it is not one of the 40)
        while not got >= set(range(40)) and time.monotonic() < deadline:
            try:
                got.add(inbox.chunks.get(timeout=0.5).obs_seq)
            except queue.Empty:
                pass
        assert got - set(range(40)) <= set(range(10_000, 20_000)), got
        assert got >= set(range(40)), sorted(set(range(40)) - got)
        assert c.latest_chunk().obs_seq in got
    server.close()
