"""Mutually authenticated TLS on loopback: the lab's identities connect, others are refused."""

from __future__ import annotations

import threading

import pytest
import zenoh
from gendp_client import SessionConfigError, open_session

from tests.security.conftest import ROBOTS, SERVER, Lab, refusing_connect, tls_config

SERVER_CN = f"server-{SERVER}"
ROBOT_CN = f"robot-{ROBOTS[0]}"


def test_mtls_pub_sub_and_query_round_trip(lab: Lab, port: int) -> None:
    server_cfg = tls_config(lab, SERVER_CN, port, listen=True)
    native = server_cfg.to_zenoh()
    assert native.get_json("transport/link/tls/enable_mtls") == "true"
    got = threading.Event()
    received: list[bytes] = []
    payload = bytes(range(256)) * 8192  # 2 MiB: many TLS records

    def on_sample(sample: zenoh.Sample) -> None:
        received.append(sample.payload.to_bytes())
        got.set()

    with (
        open_session(server_cfg) as server,
        open_session(tls_config(lab, ROBOT_CN, port, listen=False, **_fail_fast())) as robot,
    ):
        sub = server.declare_subscriber("gendp/test/ping", on_sample)
        qbl = server.declare_queryable(
            "gendp/test/echo", lambda q: q.reply(q.key_expr, q.payload.to_bytes()[::-1])
        )
        assert robot.info.peers_zid() and server.info.peers_zid()
        pub = robot.declare_publisher("gendp/test/ping")
        for _ in range(50):  # until the subscription has propagated
            pub.put(payload)
            if got.wait(0.1):
                break
        assert received and received[0] == payload
        replies = list(robot.get("gendp/test/echo", payload=b"abc", timeout=5.0))
        assert [r.ok.payload.to_bytes() for r in replies if r.ok] == [b"cba"]
        pub.undeclare()
        qbl.undeclare()
        sub.undeclare()


def _fail_fast() -> dict[str, object]:
    return {"zenoh_overrides": refusing_connect()}


@pytest.mark.parametrize(
    "client",
    ["no certificate", "certificate from another CA", "trusts another CA"],
)
def test_client_without_a_valid_certificate_is_refused(lab: Lab, port: int, client: str) -> None:
    if client == "no certificate":
        cfg = tls_config(lab, None, port, listen=False, tls_mutual=False, **_fail_fast())
    elif client == "certificate from another CA":  # same common name, impostor CA
        cfg = tls_config(lab, ROBOT_CN, port, listen=False, **_fail_fast())
        cert, key = lab.identity(ROBOT_CN, foreign=True)
        cfg = cfg.model_copy(update={"tls_certificate": cert, "tls_private_key": key})
    else:  # a valid lab identity, but it does not trust the lab CA: it refuses the server
        cfg = tls_config(lab, ROBOT_CN, port, listen=False, **_fail_fast())
        cfg = cfg.model_copy(update={"tls_root_ca": lab.foreign / "ca.pem"})
    with open_session(tls_config(lab, SERVER_CN, port, listen=True)) as server:
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            open_session(cfg).close()
        assert server.info.peers_zid() == []


def test_plain_tcp_cannot_reach_a_tls_listener(lab: Lab, port: int) -> None:
    cfg = tls_config(lab, ROBOT_CN, port, listen=False, **_fail_fast())
    cfg = cfg.model_copy(update={"connect": [f"tcp/127.0.0.1:{port}"]})
    with open_session(tls_config(lab, SERVER_CN, port, listen=True)) as server:
        with pytest.raises(zenoh.ZError):
            open_session(cfg).close()
        assert server.info.peers_zid() == []


def test_missing_tls_file_names_the_setting(lab: Lab, port: int) -> None:
    cfg = tls_config(lab, ROBOT_CN, port, listen=False)
    cfg = cfg.model_copy(update={"tls_private_key": lab.dir / "nope.pem"})
    with pytest.raises(SessionConfigError, match="listen_private_key"):
        cfg.to_zenoh()


def test_without_mutual_tls_the_same_client_gets_in(lab: Lab, port: int) -> None:
    """The control for the refusals above: it is ``enable_mtls`` that keeps them out."""
    cfg = tls_config(lab, None, port, listen=False, tls_mutual=False, **_fail_fast())
    server_cfg = tls_config(lab, SERVER_CN, port, listen=True, tls_mutual=False)
    with open_session(server_cfg) as server, open_session(cfg) as client:
        assert client.info.peers_zid() == [server.info.zid()]
