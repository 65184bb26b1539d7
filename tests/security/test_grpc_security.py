"""gRPC behind the same door as zenoh, against real ``gendp-server serve`` processes.

The secure server runs the secure example of ``docs/security.md`` as written (paths and ports
replaced): zenoh mTLS + access control and gRPC mTLS from the same ``gendp-certs`` lab. Every
refusal is checked next to a call that succeeds on the same server (so the tests can fail):
the robot's own certificate works; no certificate, another CA's certificate, a plaintext
client, another robot's id, a server certificate and a robot outside the allow-list do not.
"""

from __future__ import annotations

import re
import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest
from gendp_client.certs import issue, load_ca
from gendp_client.grpc_client import GrpcPolicyClient, tls_channel_credentials
from gendp_client.policy_client import ServerError
from gendp_protocols.errors import PERMISSION_DENIED, UNKNOWN_ROBOT
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc import gendp_v1_pb2_grpc as pb_grpc
from gendp_protocols.rpc.convert import info_from_pb, observation_to_pb
from gendp_protocols.rpc.status import error_from_rpc

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, ServerProcess, make_checkpoint
from tests.grpc.conftest import Collector, wait_for
from tests.security.conftest import ROBOTS, SERVER, Lab

pytestmark = pytest.mark.timeout(180)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "security.md"
OWN, OTHER = ROBOTS
OUTSIDER = "aloha-9"
"""Holds a lab certificate but is not in the secure example's allow-list."""


def secure_example_yaml() -> str:
    """The ``# server.yaml (secure)`` block of docs/security.md, verbatim."""
    blocks = re.findall(r"```yaml\n(.*?)```", DOCS.read_text(), flags=re.S)
    secure = [b for b in blocks if b.startswith("# server.yaml (secure)")]
    assert len(secure) == 1, "docs/security.md lost its secure server example"
    return secure[0]


class SecureServer:
    def __init__(self, proc: ServerProcess, lab: Path, grpc_port: int) -> None:
        self.proc = proc
        self.lab = lab
        self.target = f"127.0.0.1:{grpc_port}"

    def identity(self, name: str, root: Path | None = None) -> dict[str, Path]:
        root = root or self.lab
        return {
            "tls_root_ca": self.lab / "ca.pem",
            "tls_certificate": root / name / "cert.pem",
            "tls_private_key": root / name / "key.pem",
        }

    def stub(self, name: str | None, root: Path | None = None) -> pb_grpc.PolicyServiceStub:
        files = self.identity(name, root) if name else {"tls_root_ca": self.lab / "ca.pem"}
        creds = tls_channel_credentials(
            files["tls_root_ca"], files.get("tls_certificate"), files.get("tls_private_key")
        )
        return pb_grpc.PolicyServiceStub(grpc.secure_channel(self.target, creds))

    def counters(self) -> dict[str, int]:
        info = self.stub(f"robot-{OWN}").GetInfo(pb.GetInfoRequest(), timeout=10)
        return dict(info_from_pb(info).counters)


def _start(proc: ServerProcess) -> ServerProcess:
    proc.start()
    try:
        proc.wait_ready(timeout_s=120)
    except Exception:
        proc.kill()
        raise
    return proc


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt_sec"))


@pytest.fixture(scope="module")
def secure(
    lab: Lab, checkpoint: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[SecureServer]:
    root = tmp_path_factory.mktemp("secure")
    certs = root / "etc-gendp"
    shutil.copytree(lab.dir, certs)
    ca_key, ca_cert = load_ca(certs)
    issue(certs, f"robot-{OUTSIDER}", ca_key, ca_cert, days=2)
    zenoh_port, grpc_port = free_port(), free_port()
    text = (
        secure_example_yaml()
        .replace("/etc/gendp/", f"{certs}/")
        .replace("/models/mug-hang", str(checkpoint))
        .replace(":7447", f":{zenoh_port}")
        .replace("grpc_port: 50051", f"grpc_port: {grpc_port}")
    )
    assert f"server-{SERVER}" in text and "require_client_auth: true" in text
    cfg = root / "server.yaml"
    cfg.write_text(text)
    proc = ServerProcess(checkpoint, zenoh_port, root / "server.log", server_id=SERVER)
    proc.args = [
        *(sys.executable, "-m", "gendp_server.cli", "serve", "--config", str(cfg)),
        *("--metrics-port", "0", "--metrics-addr", "127.0.0.1"),
    ]
    _start(proc)
    assert proc.ready_event is not None and proc.ready_event["grpc_port"] == grpc_port
    try:
        yield SecureServer(proc, certs, grpc_port)
    finally:
        assert proc.terminate() == 0, proc.log_tail()


def test_own_certificate_infers_and_streams(secure: SecureServer) -> None:
    col = Collector()
    client = GrpcPolicyClient(
        secure.target, OWN, on_chunk=col.on_chunk, on_error=col.on_error, **secure.identity(
            f"robot-{OWN}"
        )
    )  # fmt: skip
    try:
        info = client.connect(timeout_s=30)
        assert info.server_id == SERVER
        source = FrameSource(OWN)
        obs = source.next()
        chunk = client.infer(obs, timeout_s=30)
        assert chunk.robot_id == OWN and chunk.obs_seq == obs.seq
        for _ in range(5):
            client.publish(source.next())
            time.sleep(0.1)
        assert wait_for(lambda: len(col.chunks) > 0, 30), col.errors
        # a frame that waited past max_obs_age_s on a crowded machine is answered stale
        assert all(e.code == "stale" for e in col.errors), col.errors
    finally:
        client.close()


@pytest.mark.parametrize("who", ["no certificate", "another CA's certificate", "plaintext"])
def test_unauthenticated_clients_never_reach_the_service(
    secure: SecureServer, lab: Lab, who: str
) -> None:
    if who == "no certificate":
        stub = secure.stub(None)
    elif who == "another CA's certificate":  # same common name, impostor CA
        stub = secure.stub(f"robot-{OWN}", root=lab.foreign)
    else:
        stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(secure.target))
    obs = observation_to_pb(FrameSource(OWN).next())
    for call in (
        lambda: stub.GetInfo(pb.GetInfoRequest(), timeout=5),
        lambda: stub.Infer(obs, timeout=5, metadata=(("gendp-robot-id", OWN),)),
    ):
        with pytest.raises(grpc.RpcError) as e:
            call()
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE, e.value
    # the control: the lab's own robot certificate gets through on the same server
    assert secure.stub(f"robot-{OWN}").GetInfo(pb.GetInfoRequest(), timeout=10).server_id


def _denied(e: pytest.ExceptionInfo[grpc.RpcError], claimed: str) -> None:
    assert e.value.code() == grpc.StatusCode.PERMISSION_DENIED, e.value
    err = error_from_rpc(e.value)  # from the trailing metadata gendp-error-bin
    assert any(k == "gendp-error-bin" for k, _ in e.value.trailing_metadata())
    assert err.code == PERMISSION_DENIED and claimed in err.message


def test_another_robots_id_is_permission_denied_counted_and_logged(secure: SecureServer) -> None:
    before = secure.counters().get(f"frames_rejected_{PERMISSION_DENIED}", 0)
    stub = secure.stub(f"robot-{OTHER}")
    victim = observation_to_pb(FrameSource(OWN).next())
    with pytest.raises(grpc.RpcError) as e:  # metadata claims the other robot
        stub.Infer(victim, timeout=10, metadata=(("gendp-robot-id", OWN),))
    _denied(e, OWN)
    with pytest.raises(grpc.RpcError) as e:  # no metadata, the observation claims it
        stub.Infer(victim, timeout=10)
    _denied(e, OWN)
    stream = stub.Stream(iter([victim]), metadata=(("gendp-robot-id", OWN),))
    with pytest.raises(grpc.RpcError) as e:
        list(stream)
    _denied(e, OWN)
    # a server's certificate is not a robot's
    with pytest.raises(grpc.RpcError) as e:
        secure.stub(f"server-{SERVER}").Infer(victim, timeout=10)
    _denied(e, "None")
    # its own id works with the same certificate (the control)
    own = stub.Infer(observation_to_pb(FrameSource(OTHER).next()), timeout=30)
    assert own.robot_id == OTHER
    after = secure.counters().get(f"frames_rejected_{PERMISSION_DENIED}", 0)
    assert after - before == 4
    denied = [e for e in secure.proc.events() if e.get("event") == "grpc_permission_denied"]
    assert {e["peer_identity"] for e in denied} >= {f"robot-{OTHER}", f"server-{SERVER}"}
    assert all(e["peer"].startswith("ipv4:127.0.0.1:") for e in denied)


def test_allow_list_applies_to_grpc_with_a_valid_certificate(secure: SecureServer) -> None:
    client = GrpcPolicyClient(secure.target, OUTSIDER, **secure.identity(f"robot-{OUTSIDER}"))
    try:
        client.connect(timeout_s=30)  # authenticated: it may ask for the server's info
        with pytest.raises(ServerError) as e:
            client.infer(FrameSource(OUTSIDER).next(), timeout_s=30)
        assert e.value.error.code == UNKNOWN_ROBOT
    finally:
        client.close()


def test_plaintext_grpc_beside_secured_zenoh_is_refused_at_start(
    lab: Lab, checkpoint: Path, tmp_path: Path
) -> None:
    """zenoh mTLS + ACL, gRPC without TLS on every interface: the server does not start."""
    cfg = tmp_path / "server.yaml"
    zenoh_port = free_port()
    cfg.write_text(
        f"checkpoint: {checkpoint}\nserver_id: {SERVER}\nzenoh:\n"
        f"  listen: [tls/0.0.0.0:{zenoh_port}]\n  tls_root_ca: {lab.ca()}\n"
        f"  tls_certificate: {lab.dir}/server-{SERVER}/cert.pem\n"
        f"  tls_private_key: {lab.dir}/server-{SERVER}/key.pem\n"
        f"grpc_port: {free_port()}\n"
    )
    proc = ServerProcess(checkpoint, zenoh_port, tmp_path / "server.log", server_id=SERVER)
    proc.args = [
        *(sys.executable, "-m", "gendp_server.cli", "serve", "--config", str(cfg)),
        *("--metrics-port", "0", "--metrics-addr", "127.0.0.1"),
    ]
    proc.start()
    assert proc.proc is not None
    assert proc.proc.wait(120) == 2, proc.log_tail()
    events = proc.events()
    failed = [e for e in events if e.get("event") == "start_failed"]
    assert failed and "grpc.insecure" in failed[0]["error"], proc.log_tail()
    assert [e["host"] for e in events if e.get("event") == "grpc_refused"] == ["0.0.0.0"]
    assert not any(e.get("event") == "ready" for e in events)


def test_the_server_certificate_must_name_the_host_the_robot_dials(secure: SecureServer) -> None:
    """gendp-certs puts localhost, 127.0.0.1 and --hosts in the SANs; gRPC checks them."""
    files = secure.identity(f"robot-{OWN}")
    creds = tls_channel_credentials(
        files["tls_root_ca"], files["tls_certificate"], files["tls_private_key"]
    )

    def get_info(name: str) -> pb.ServerInfo:
        opts = [("grpc.ssl_target_name_override", name)]
        channel = grpc.secure_channel(secure.target, creds, options=opts)
        try:
            return pb_grpc.PolicyServiceStub(channel).GetInfo(pb.GetInfoRequest(), timeout=10)
        finally:
            channel.close()

    assert get_info("localhost").server_id == SERVER
    with pytest.raises(grpc.RpcError) as e:
        get_info("gpu-9.lab")  # not among the server certificate's names
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
