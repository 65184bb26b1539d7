"""gRPC behind the same door as zenoh: TLS from the lab CA and robot ids bound to certificates.

* :class:`GrpcSecurity` is the ``grpc:`` block of the server settings (file or
  ``GENDP_SERVER_GRPC__*``): the server's certificate, key and the lab CA made by
  ``gendp-certs``, and ``require_client_auth`` (default on, as zenoh's ``tls_mutual``).
* :func:`grpc_listen_host`: with ``grpc_host`` unset, gRPC listens where zenoh listens
  (loopback when zenoh listens nowhere or is off).
* :func:`check_exposure`: with zenoh TLS or access control configured and gRPC TLS not, a
  non-loopback gRPC address is refused unless ``grpc.insecure: true``; one log line says
  how gRPC is exposed either way.
* :class:`IdentityGuard`: with client certificates required, a call may only act for the
  robot id in its certificate's common name (``robot-<id>``, the rule zenoh's access control
  uses); anything else is a ``permission_denied`` Error (gRPC ``PERMISSION_DENIED``),
  counted with the other rejections and logged with the peer's identity.
"""

from __future__ import annotations

import ipaddress
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from gendp_client.security import ROBOT_CN_PREFIX
from gendp_protocols.errors import PERMISSION_DENIED, ProtocolError
from gendp_server.service.logs import log_event
from pydantic import BaseModel, ConfigDict, model_validator

if TYPE_CHECKING:
    import grpc
    from gendp_client.session import SessionConfig

log = logging.getLogger("gendp_server.service.grpc")

LOOPBACK_HOST = "127.0.0.1"
WILDCARD_HOSTS = ("0.0.0.0", "::", "[::]", "")


class GrpcSecurityError(ValueError):
    """gRPC settings that would open an unauthenticated path; names the setting."""


class GrpcSecurity(BaseModel):
    """TLS of the gRPC endpoint (``grpc:`` in the server settings).

    With ``tls_certificate``/``tls_private_key`` set, gRPC serves TLS only; with
    ``require_client_auth`` (the default) a client must show a certificate signed by
    ``tls_root_ca`` and its robot id is the one in that certificate.
    """

    model_config = ConfigDict(extra="forbid")

    tls_root_ca: Path | None = None
    """The lab CA (``gendp-certs``' ``ca.pem``) that client certificates must chain to."""
    tls_certificate: Path | None = None
    """This server's certificate (``server-<id>/cert.pem``; its SANs name the server's hosts)."""
    tls_private_key: Path | None = None
    require_client_auth: bool = True
    """Refuse clients without a lab certificate (mutual TLS) and bind robot ids to them."""
    insecure: bool = False
    """Allow plaintext gRPC on a non-loopback address although zenoh is secured."""

    @model_validator(mode="after")
    def _complete(self) -> GrpcSecurity:
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError("grpc.tls_certificate/tls_private_key: give both or neither")
        if self.tls and self.require_client_auth and self.tls_root_ca is None:
            raise ValueError(
                "grpc.tls_root_ca: client certificates are required (require_client_auth) "
                "but no CA to check them against is set"
            )
        if not self.tls and self.tls_root_ca is not None:
            raise ValueError("grpc.tls_root_ca: set without tls_certificate/tls_private_key")
        return self

    @property
    def tls(self) -> bool:
        return self.tls_certificate is not None

    @property
    def mutual(self) -> bool:
        return self.tls and self.require_client_auth

    @property
    def mode(self) -> str:
        """``mtls``, ``tls`` (server authenticated only) or ``plaintext``."""
        return "mtls" if self.mutual else "tls" if self.tls else "plaintext"


def server_credentials(sec: GrpcSecurity) -> grpc.ServerCredentials:
    """``grpc.ssl_server_credentials`` from the PEM files of ``sec`` (which must have TLS)."""
    import grpc

    def read(setting: str, path: Path | None) -> bytes:
        assert path is not None
        try:
            return Path(path).read_bytes()
        except OSError as e:
            raise GrpcSecurityError(f"grpc.{setting}: cannot read {path}: {e}") from None

    key = read("tls_private_key", sec.tls_private_key)
    cert = read("tls_certificate", sec.tls_certificate)
    root = read("tls_root_ca", sec.tls_root_ca) if sec.tls_root_ca is not None else None
    return grpc.ssl_server_credentials(
        [(key, cert)], root_certificates=root, require_client_auth=sec.require_client_auth
    )


def _endpoint_host(endpoint: str) -> str:
    """``tls/10.0.0.2:7447`` -> ``10.0.0.2``; ``tcp/[::1]:7447`` -> ``::1``."""
    _proto, _, address = endpoint.partition("/")
    address = address.split("#", 1)[0]
    host, _, _port = address.rpartition(":")
    return host.strip("[]")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class ListenSettings(Protocol):
    """What the listener checks read from :class:`~gendp_server.service.config.ServerSettings`
    (a protocol, so that the settings module can import this one)."""

    grpc_host: str | None
    zenoh_enabled: bool
    zenoh: SessionConfig
    grpc: GrpcSecurity


def grpc_listen_host(settings: ListenSettings) -> str:
    """``grpc_host`` if set; otherwise the host zenoh listens on (every interface if any
    zenoh endpoint does), or loopback when zenoh is off or listens nowhere."""
    if settings.grpc_host is not None:
        return settings.grpc_host
    hosts = [_endpoint_host(e) for e in settings.zenoh.listen] if settings.zenoh_enabled else []
    if not hosts:
        return LOOPBACK_HOST
    if any(h in WILDCARD_HOSTS for h in hosts):
        return "0.0.0.0"
    return hosts[0]


def zenoh_secured(settings: ListenSettings) -> bool:
    """True when the server's zenoh side uses TLS endpoints, certificates or access control."""
    z = settings.zenoh
    if not settings.zenoh_enabled:
        return False
    return (
        z.tls_certificate is not None
        or z.access_control is not None
        or any(e.startswith(("tls/", "quic/")) for e in [*z.listen, *z.connect])
    )


def check_exposure(settings: ListenSettings, host: str) -> None:
    """Refuse a plaintext non-loopback gRPC endpoint beside a secured zenoh (unless
    ``grpc.insecure``); log one line saying how gRPC is exposed."""
    sec = settings.grpc
    secured = zenoh_secured(settings)
    exposed = not is_loopback(host)
    if secured and exposed and not sec.tls and not sec.insecure:
        log_event(
            log, "grpc_refused", logging.ERROR, host=host, reason="plaintext beside secured zenoh"
        )
        raise GrpcSecurityError(
            f"grpc: zenoh uses TLS/access control but gRPC on {host} would be plaintext and "
            "unauthenticated: set grpc.tls_certificate/tls_private_key/tls_root_ca, listen on "
            "loopback (grpc_host: 127.0.0.1), turn gRPC off (--no-grpc), or set "
            "grpc.insecure: true to accept it"
        )
    level = logging.WARNING if exposed and not sec.tls else logging.INFO
    log_event(
        log,
        "grpc_security",
        level,
        host=host,
        mode=sec.mode,
        identity_bound=sec.mutual,
        zenoh_secured=secured,
        insecure_override=bool(secured and exposed and not sec.tls and sec.insecure),
    )


def peer_common_name(context: grpc.ServicerContext) -> str | None:
    """The common name of the client certificate of this call (None without one)."""
    names = (context.auth_context() or {}).get("x509_common_name") or []
    return names[0].decode() if names else None


class IdentityGuard:
    """Which robot id a gRPC call may act for.

    ``bound`` (client certificates required): the id in the certificate's common name;
    otherwise the call's ``gendp-robot-id`` metadata (or each observation's ``robot_id``),
    as before. Refusals raise :class:`ProtocolError` with code ``permission_denied``.
    """

    def __init__(self, bound: bool) -> None:
        self.bound = bound

    def robot_of_call(self, context: grpc.ServicerContext, claimed: str | None) -> str | None:
        """The robot id this call acts for; raises when ``claimed`` is not the peer's own."""
        if not self.bound:
            return claimed
        cn = peer_common_name(context)
        own = cn[len(ROBOT_CN_PREFIX) :] if cn and cn.startswith(ROBOT_CN_PREFIX) else None
        if own is None:
            raise self._deny(context, cn, claimed, "is not a robot certificate")
        if claimed is not None and claimed != own:
            raise self._deny(context, cn, claimed, f"may only act for robot {own!r}")
        return own

    def check_observation_robot(
        self, context: grpc.ServicerContext, robot_of_call: str | None, obs_robot: str
    ) -> None:
        """An identity-bound call's observations must be for its own robot id."""
        if self.bound and obs_robot != robot_of_call:
            raise self._deny(
                context, peer_common_name(context), obs_robot, f"may only act for {robot_of_call!r}"
            )

    def _deny(
        self, context: grpc.ServicerContext, cn: str | None, claimed: str | None, why: str
    ) -> ProtocolError:
        peer: Any = context.peer()
        log_event(
            log,
            "grpc_permission_denied",
            logging.WARNING,
            peer=peer,
            peer_identity=cn,
            claimed_robot_id=claimed,
            reason=why,
        )
        who = f"certificate {cn!r}" if cn else "a peer without a certificate common name"
        field = "robot_id" if claimed is not None else "gendp-robot-id"
        return ProtocolError(
            field, f"{who} ({peer}) {why}; refused robot id {claimed!r}", PERMISSION_DENIED
        )
