"""A lab PKI written once per test session: one server, two robots, and a foreign CA."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
from gendp_client import SessionConfig
from gendp_client.certs import init_lab

SERVER = "gpu-1"
ROBOTS = ("aloha-1", "aloha-2")


@dataclass(frozen=True)
class Lab:
    dir: Path
    foreign: Path
    """Another CA's directory, with identities of the same names (an impostor lab)."""

    def ca(self) -> Path:
        return self.dir / "ca.pem"

    def identity(self, common_name: str, foreign: bool = False) -> tuple[Path, Path]:
        root = self.foreign if foreign else self.dir
        return root / common_name / "cert.pem", root / common_name / "key.pem"


@pytest.fixture(scope="session")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Lab:
    root = tmp_path_factory.mktemp("pki")
    init_lab(root / "lab", servers=[SERVER], robots=list(ROBOTS), days=2)
    init_lab(root / "foreign", servers=[SERVER], robots=list(ROBOTS), days=2)
    return Lab(root / "lab", root / "foreign")


def tls_config(
    lab: Lab,
    common_name: str | None,
    port: int,
    listen: bool,
    foreign: bool = False,
    **update: object,
) -> SessionConfig:
    """A loopback peer on ``tls/localhost:PORT`` with ``common_name``'s identity (None: only
    the root CA, no certificate of its own)."""
    endpoint = f"tls/localhost:{port}"
    cert, key = lab.identity(common_name, foreign) if common_name else (None, None)
    return SessionConfig(
        listen=[endpoint] if listen else [],
        connect=[] if listen else [endpoint],
        tls_root_ca=(lab.foreign if foreign else lab.dir) / "ca.pem",
        tls_certificate=cert,
        tls_private_key=key,
        **update,
    )


def refusing_connect() -> dict[str, object]:
    """zenoh overrides that make ``open_session`` raise when the link cannot be set up."""
    return {"connect/exit_on_failure": True, "connect/timeout_ms": 1500}
