"""gendp-certs: the CA and identities it writes are what zenoh and the ACL expect."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from gendp_client.certs import CertError, init_lab, main
from gendp_client.security import AclSpec


def _cn(cert: x509.Certificate) -> str:
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def test_init_writes_signed_identities_with_private_keys(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    rc = main(
        ["init", "--out", str(out), "--servers", "gpu-1", "gpu-2", "--robots", "aloha-1"]
        + ["--hosts", "gpu-1.lab", "10.0.0.2", "--days", "30", "--router"]
    )
    assert rc == 0
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for cn in ("server-gpu-1", "server-gpu-2", "robot-aloha-1", "router"):
        cert = x509.load_pem_x509_certificate((out / cn / "cert.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if not signed by the lab CA
        assert _cn(cert) == cn
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "gpu-1.lab"}
        assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {
            "127.0.0.1",
            "10.0.0.2",
        }
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        lifetime = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert 29 < lifetime.days <= 30
        assert stat.S_IMODE((out / cn / "key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE((out / "ca.key").stat().st_mode) == 0o600


def test_init_refuses_to_replace_a_ca_and_issue_rotates(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "certs"
    init_lab(out, servers=["gpu-1"], robots=["aloha-1"])
    with pytest.raises(CertError, match="issue"):
        init_lab(out, servers=["gpu-1"], robots=[])
    assert main(["init", "--out", str(out), "--robots", "x"]) == 2
    assert "ca.key exists" in capsys.readouterr().err

    old = x509.load_pem_x509_certificate((out / "robot-aloha-1" / "cert.pem").read_bytes())
    old_key = (out / "robot-aloha-1" / "key.pem").read_bytes()
    assert main(["issue", "--out", str(out), "--robot", "aloha-1"]) == 0
    new = x509.load_pem_x509_certificate((out / "robot-aloha-1" / "cert.pem").read_bytes())
    assert new.serial_number != old.serial_number
    assert (out / "robot-aloha-1" / "key.pem").read_bytes() != old_key
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    new.verify_directly_issued_by(ca)  # same CA: nothing else needs redeploying

    assert main(["issue", "--out", str(tmp_path / "empty"), "--robot", "x"]) == 2
    assert main(["issue", "--out", str(out), "--robot", "bad/id"]) == 2
    capsys.readouterr()
    assert main(["show", "--out", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "robot-aloha-1" in shown and "server-gpu-1" in shown


def test_acl_command_prints_a_block_zenoh_accepts(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["acl", "--servers", "gpu-1", "--robots", "aloha-1", "aloha-2"]) == 0
    block = json.loads(capsys.readouterr().out)["access_control"]
    assert block == AclSpec(servers=["gpu-1"], robots=["aloha-1", "aloha-2"]).to_zenoh()
    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(block))
    assert json.loads(conf.get_json("access_control"))["default_permission"] == "deny"


def test_acl_spec_names_bad_ids() -> None:
    with pytest.raises(ValueError, match="robot id"):
        AclSpec(robots=["a/b"])
    with pytest.raises(ValueError, match="duplicate"):
        AclSpec(robots=["a", "a"])
