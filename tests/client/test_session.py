"""SessionConfig from code, files and env vars; open_session over real loopback zenoh."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from gendp_client.session import (
    SessionConfig,
    SessionConfigError,
    loopback,
    open_session,
)


def zjson(cfg: SessionConfig, key: str) -> object:
    return json.loads(cfg.to_zenoh().get_json(key))


def test_default_is_a_loopback_peer_without_scouting() -> None:
    cfg = SessionConfig()
    assert cfg.mode == "peer"
    assert cfg.connect == ["tcp/127.0.0.1:7447"]
    assert zjson(cfg, "mode") == "peer"
    assert zjson(cfg, "scouting/multicast/enabled") is False
    assert zjson(cfg, "scouting/gossip/enabled") is False
    assert zjson(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]


def test_loopback_listen_and_connect_sides() -> None:
    srv, cli = loopback(7001, listen=True), loopback(7001, listen=False)
    assert (srv.listen, srv.connect) == (["tcp/127.0.0.1:7001"], [])
    assert (cli.listen, cli.connect) == ([], ["tcp/127.0.0.1:7001"])
    assert zjson(srv, "listen/endpoints") == ["tcp/127.0.0.1:7001"]


def test_shared_memory_pool_is_raised_for_large_frames() -> None:
    cfg = SessionConfig(shm_pool_mb=128)
    shm = zjson(cfg, "transport/shared_memory")
    assert shm["enabled"] is True
    assert shm["transport_optimization"]["pool_size"] == 128 << 20
    assert zjson(SessionConfig(shared_memory=False), "transport/shared_memory/enabled") is False


def test_native_overrides_are_applied_last() -> None:
    cfg = SessionConfig(zenoh_overrides={"transport/link/tx/lease": 3000})
    assert zjson(cfg, "transport/link/tx/lease") == 3000
    with pytest.raises(SessionConfigError, match="no/such/setting"):
        SessionConfig(zenoh_overrides={"no/such/setting": 1}).to_zenoh()


def test_from_env_overrides_defaults() -> None:
    env = {
        "GENDP_ZENOH_MODE": "client",
        "GENDP_ZENOH_CONNECT": "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447",
        "GENDP_ZENOH_LISTEN": "tcp/0.0.0.0:7448",
        "GENDP_ZENOH_MULTICAST": "on",
        "GENDP_ZENOH_SHM": "0",
        "GENDP_ZENOH_SHM_POOL_MB": "32",
    }
    cfg = SessionConfig.from_env(env)
    assert cfg.mode == "client"
    assert cfg.connect == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    assert cfg.listen == ["tcp/0.0.0.0:7448"]
    assert cfg.multicast_scouting is True
    assert cfg.shared_memory is False
    assert cfg.shm_pool_mb == 32
    assert zjson(cfg, "mode") == "client"


def test_from_env_reads_the_config_file_then_overrides(tmp_path: Path) -> None:
    f = tmp_path / "zenoh.yaml"
    f.write_text("mode: peer\nlisten: [tcp/127.0.0.1:7500]\nconnect: []\nshm_pool_mb: 96\n")
    cfg = SessionConfig.from_env({"GENDP_ZENOH_CONFIG": str(f), "GENDP_ZENOH_SHM_POOL_MB": "48"})
    assert cfg.listen == ["tcp/127.0.0.1:7500"]
    assert cfg.connect == []
    assert cfg.shm_pool_mb == 48


def test_bad_env_values_name_the_variable() -> None:
    with pytest.raises(SessionConfigError, match="GENDP_ZENOH_SHM"):
        SessionConfig.from_env({"GENDP_ZENOH_SHM": "maybe"})
    with pytest.raises(SessionConfigError, match="mode"):
        SessionConfig.from_env({"GENDP_ZENOH_MODE": "router-ish"})
    with pytest.raises(SessionConfigError, match="connect"):
        SessionConfig.from_env({"GENDP_ZENOH_CONNECT": "10.0.0.2:7447"})


def test_json5_file_with_comments(tmp_path: Path) -> None:
    f = tmp_path / "robot.json5"
    f.write_text(
        """{
      // the robot PC connects to the GPU box
      mode: 'peer',
      connect: ['tcp/192.168.1.10:7447'],
      listen: [],
      multicast_scouting: false,
    }"""
    )
    cfg = SessionConfig.from_file(f)
    assert cfg.connect == ["tcp/192.168.1.10:7447"]
    assert cfg.listen == []


def test_file_errors_name_the_file_and_setting(tmp_path: Path) -> None:
    with pytest.raises(SessionConfigError, match="does not exist"):
        SessionConfig.from_file(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("mode: peer\nshm_pool_mb: -4\n")
    with pytest.raises(SessionConfigError, match="shm_pool_mb"):
        SessionConfig.from_file(bad)
    typo = tmp_path / "typo.yaml"
    typo.write_text("conect: [tcp/127.0.0.1:1]\n")
    with pytest.raises(SessionConfigError, match="conect"):
        SessionConfig.from_file(typo)
    toml = tmp_path / "x.toml"
    toml.write_text("")
    with pytest.raises(SessionConfigError, match="yaml"):
        SessionConfig.from_file(toml)


def test_tls_paths_are_checked_and_passed(tmp_path: Path) -> None:
    with pytest.raises(SessionConfigError, match="root_ca_certificate"):
        SessionConfig(tls_root_ca=tmp_path / "ca.pem").to_zenoh()
    for name in ("ca.pem", "cert.pem", "key.pem"):
        (tmp_path / name).write_text("-----BEGIN CERTIFICATE-----\n")
    cfg = SessionConfig(
        tls_root_ca=tmp_path / "ca.pem",
        tls_certificate=tmp_path / "cert.pem",
        tls_private_key=tmp_path / "key.pem",
    )
    tls = zjson(cfg, "transport/link/tls")
    assert tls["root_ca_certificate"] == str(tmp_path / "ca.pem")
    assert tls["listen_certificate"] == str(tmp_path / "cert.pem")
    assert tls["connect_private_key"] == str(tmp_path / "key.pem")


def test_open_session_pair_on_loopback(port: int) -> None:
    got = threading.Event()
    payload = bytes(range(256)) * 4096  # 1 MiB: fragmented, possibly shared memory
    received: list[bytes] = []

    def on_sample(sample) -> None:  # noqa: ANN001 (zenoh.Sample)
        received.append(sample.payload.to_bytes())
        got.set()

    with open_session(loopback(port, listen=True)) as a, open_session(loopback(port)) as b:
        sub = a.declare_subscriber("gendp/test/ping", on_sample)
        pub = b.declare_publisher("gendp/test/ping")
        for _ in range(50):  # until the subscription has propagated
            pub.put(payload)
            if got.wait(0.1):
                break
        assert received and received[0] == payload
        sub.undeclare()
