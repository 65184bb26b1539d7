"""``gendp-certs``: a lab certificate authority and one TLS identity per server and robot bridge.

    gendp-certs init --out certs/ --servers gpu-1 gpu-2 --robots aloha-1 sim-1 [--hosts gpu-1.lab 10.0.0.2]
    gendp-certs issue --out certs/ --robot aloha-3        # add (or rotate) one identity
    gendp-certs show --out certs/                         # who is in the directory, expiry dates
    gendp-certs acl --servers gpu-1 --robots aloha-1 ... # the zenoh access_control block (JSON)

Layout of ``--out``::

    ca.pem  ca.key                        the lab CA (keep ca.key off the robots)
    server-<id>/cert.pem  key.pem         one per GPU box / replica
    robot-<id>/cert.pem   key.pem         one per robot bridge
    router/cert.pem       key.pem         (with --router) a zenohd router between them

Each leaf certificate has common name ``server-<id>`` / ``robot-<id>`` (zenoh's access control
matches it, see :mod:`gendp_client.security`), subject alternative names ``localhost``,
``127.0.0.1`` and every ``--hosts`` entry, and both server and client usage, because a zenoh
peer both listens and connects. The same files serve gRPC (``grpc:`` TLS settings of the
server, ``GrpcPolicyClient(tls_root_ca=..., tls_certificate=..., tls_private_key=...)``): list
the DNS names and IPs that robots dial for the server in ``--hosts``. Keys are ECDSA P-256 in PKCS#8 PEM, written with mode 0600.
Needs the ``cryptography`` package (``pip install gendp-client[security]``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from gendp_client.security import AclSpec, robot_common_name, server_common_name

DEFAULT_DAYS = 365
CA_DAYS_FACTOR = 5
"""The CA outlives the leaves it signs, so leaves can be rotated without a new CA."""
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
ROUTER_COMMON_NAME = "router"


class CertError(RuntimeError):
    """A certificate directory that cannot be used as asked."""


@dataclass(frozen=True)
class Identity:
    """The files of one TLS identity."""

    common_name: str
    certificate: Path
    private_key: Path


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "gendp lab"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    os.chmod(path, 0o600)  # O_CREAT's mode does not apply to a file that already existed


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):  # keep order, drop duplicates
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def create_ca(out: Path, days: int = DEFAULT_DAYS * CA_DAYS_FACTOR, name: str = "gendp lab CA"):
    """Write ``out/ca.pem`` and ``out/ca.key`` (0600); returns (key, certificate)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(name))
        .issuer_name(_name(name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_key(out / "ca.key", key)
    _write_cert(out / "ca.pem", cert)
    return key, cert


def load_ca(out: Path):
    """The (key, certificate) of the CA in ``out``; raises :class:`CertError` if absent."""
    ca_pem, ca_key = out / "ca.pem", out / "ca.key"
    if not ca_pem.is_file() or not ca_key.is_file():
        raise CertError(f"{out} has no ca.pem/ca.key: run 'gendp-certs init --out {out}' first")
    key = serialization.load_pem_private_key(ca_key.read_bytes(), password=None)
    cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
    return key, cert


def issue(
    out: Path,
    common_name: str,
    ca_key,  # noqa: ANN001 (a cryptography private key)
    ca_cert: x509.Certificate,
    hosts: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
) -> Identity:
    """Sign a new key for ``common_name`` and write ``out/<common_name>/{cert,key}.pem``.

    Overwrites an existing identity of that name (rotation).
    """
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    not_after = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=True,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(_san([*DEFAULT_HOSTS, *hosts]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_cert.public_key()),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    folder = out / common_name
    identity = Identity(common_name, folder / "cert.pem", folder / "key.pem")
    _write_key(identity.private_key, key)
    _write_cert(identity.certificate, cert)
    return identity


def init_lab(
    out: Path,
    servers: Sequence[str],
    robots: Sequence[str],
    hosts: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
    router: bool = False,
    force: bool = False,
) -> list[Identity]:
    """A new CA in ``out`` plus one identity per server, robot (and the router)."""
    if not servers and not robots:
        raise CertError("name at least one --servers or --robots id")
    if (out / "ca.key").exists() and not force:
        raise CertError(
            f"{out}/ca.key exists: use 'gendp-certs issue' to add or rotate identities, "
            "or --force to replace the whole CA (every identity must then be re-issued)"
        )
    out.mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = create_ca(out, days=days * CA_DAYS_FACTOR)
    names = [server_common_name(s) for s in servers] + [robot_common_name(r) for r in robots]
    if router:
        names.append(ROUTER_COMMON_NAME)
    return [issue(out, n, ca_key, ca_cert, hosts=hosts, days=days) for n in names]


def describe(out: Path) -> list[dict[str, str]]:
    """One row per certificate in ``out``: common name, path, expiry, SANs."""
    rows = []
    for pem in sorted([out / "ca.pem", *out.glob("*/cert.pem")]):
        if not pem.is_file():
            continue
        cert = x509.load_pem_x509_certificate(pem.read_bytes())
        try:
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            sans = ",".join(str(v) for v in san.get_values_for_type(x509.DNSName)) + (
                "," + ",".join(str(v) for v in san.get_values_for_type(x509.IPAddress))
            )
        except x509.ExtensionNotFound:
            sans = ""
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        rows.append(
            {
                "common_name": str(cn),
                "path": str(pem),
                "not_after": cert.not_valid_after_utc.isoformat(),
                "sans": sans.strip(","),
            }
        )
    return rows


def _ids(values: Sequence[str] | None) -> list[str]:
    return list(values or [])


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gendp-certs", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p_init = sub.add_parser("init", help="new lab CA plus one identity per server and robot")
    p_init.add_argument("--out", type=Path, required=True)
    p_init.add_argument("--servers", nargs="+", default=[], metavar="ID")
    p_init.add_argument("--robots", nargs="+", default=[], metavar="ID")
    p_init.add_argument("--hosts", nargs="+", default=[], help="extra SAN host names / IPs")
    p_init.add_argument("--days", type=int, default=DEFAULT_DAYS, help="leaf validity")
    p_init.add_argument("--router", action="store_true", help="also issue router/ for zenohd")
    p_init.add_argument("--force", action="store_true", help="replace an existing CA")

    p_issue = sub.add_parser("issue", help="add or rotate one identity with the existing CA")
    p_issue.add_argument("--out", type=Path, required=True)
    who = p_issue.add_mutually_exclusive_group(required=True)
    who.add_argument("--server", metavar="ID")
    who.add_argument("--robot", metavar="ID")
    who.add_argument("--router", action="store_true")
    p_issue.add_argument("--hosts", nargs="+", default=[])
    p_issue.add_argument("--days", type=int, default=DEFAULT_DAYS)

    p_show = sub.add_parser("show", help="list the certificates in a directory")
    p_show.add_argument("--out", type=Path, required=True)

    p_acl = sub.add_parser("acl", help="print the zenoh access_control block (JSON)")
    p_acl.add_argument("--servers", nargs="+", required=True, metavar="ID")
    p_acl.add_argument("--robots", nargs="+", required=True, metavar="ID")
    p_acl.add_argument("--prefix", default="gendp")

    args = parser.parse_args(argv)
    try:
        if args.command == "init":
            if args.days < 1:
                raise CertError("--days must be at least 1")
            made = init_lab(
                args.out,
                _ids(args.servers),
                _ids(args.robots),
                hosts=args.hosts,
                days=args.days,
                router=args.router,
                force=args.force,
            )
            print(f"CA: {args.out / 'ca.pem'} (key {args.out / 'ca.key'}: keep it off the robots)")
            for ident in made:
                print(f"{ident.common_name:24s} {ident.certificate}  {ident.private_key}")
        elif args.command == "issue":
            ca_key, ca_cert = load_ca(args.out)
            if args.server:
                cn = server_common_name(args.server)
            elif args.robot:
                cn = robot_common_name(args.robot)
            else:
                cn = ROUTER_COMMON_NAME
            ident = issue(args.out, cn, ca_key, ca_cert, hosts=args.hosts, days=args.days)
            print(f"{ident.common_name:24s} {ident.certificate}  {ident.private_key}")
        elif args.command == "show":
            for row in describe(args.out):
                print(f"{row['common_name']:24s} until {row['not_after']}  [{row['sans']}]")
        elif args.command == "acl":
            spec = AclSpec(servers=args.servers, robots=args.robots, prefix=args.prefix)
            print(json.dumps({"access_control": spec.to_zenoh()}, indent=2))
    except (CertError, ValueError) as e:
        print(f"gendp-certs: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
