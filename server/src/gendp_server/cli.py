"""``gendp-server``: run the policy server, or check one's health.

    gendp-server serve --checkpoint DIR [--config server.yaml] [--listen tcp/0.0.0.0:7447]
    gendp-server health [--config server.yaml] [--server-id ID] [--connect tcp/127.0.0.1:7447]

Settings come from defaults, then the YAML file, then ``GENDP_SERVER_*`` environment
variables, then flags (see :mod:`gendp_server.service.config`).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from pydantic import ValidationError

log = logging.getLogger("gendp_server.cli")


def _add_zenoh_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="YAML settings file")
    p.add_argument("--server-id", help="server id (default: HOSTNAME-server)")
    p.add_argument("--key-prefix", help="key expression prefix (default gendp)")
    p.add_argument("--mode", choices=["peer", "client"], help="zenoh mode")
    p.add_argument("--listen", action="append", help="zenoh listen endpoint (repeatable)")
    p.add_argument("--connect", action="append", help="zenoh connect endpoint (repeatable)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gendp-server", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="run the policy server until SIGTERM/SIGINT")
    s.add_argument("--checkpoint", type=Path, help="checkpoint directory")
    _add_zenoh_flags(s)
    s.add_argument("--device", help="cuda, cuda:1, cpu or auto")
    s.add_argument(
        "--num-inference-steps",
        type=int,
        help="denoising steps per chunk (default: the checkpoint's)",
    )
    s.add_argument(
        "--policy-backend", choices=["auto", "torch", "onnx"],
        help="auto (default): ONNX Runtime on the CPU when it matches torch at load, else torch",
    )  # fmt: skip
    s.add_argument(
        "--fields-backend", choices=["auto", "torch", "onnx"],
        help="runtime of a learned backbone (default auto: ONNX Runtime on the CPU when its "
        "descriptors match torch's at load)",
    )  # fmt: skip
    s.add_argument("--cache-dir", type=Path, help="ONNX export cache (default ~/.cache/gendp)")
    s.add_argument(
        "--prefix-mode", choices=["none", "inpaint", "rtc"],
        help="how chunks honour an observation's committed prefix (default inpaint)",
    )  # fmt: skip
    s.add_argument("--prefix-beta", type=float, help="rtc guidance clip (default 5)")
    s.add_argument(
        "--prefix-decay-steps", type=int,
        help="rtc: steps after the frozen ones guided with decaying weights",
    )  # fmt: skip
    s.add_argument(
        "--inject-delay-ms", type=float,
        help="experiments only: hold each chunk this long before sending it (default 0: off)",
    )  # fmt: skip
    s.add_argument(
        "--sampler-noise", choices=["per_request", "shared"],
        help="per_request (default): each chunk's noise seeded by its robot, episode and frame; "
        "shared: one generator seeded at load",
    )  # fmt: skip
    s.add_argument("--sampler-seed", type=int, help="seed of the sampling noise (default 0)")
    s.add_argument("--max-batch", type=int)
    s.add_argument("--batch-window-s", type=float, help="wait this long to batch robots")
    s.add_argument("--torch-threads", type=int, help="torch CPU threads (default: torch's)")
    s.add_argument("--max-obs-age-s", type=float)
    s.add_argument("--max-message-bytes", type=int)
    s.add_argument("--robots", help="comma-separated robot ids allowed (default: any)")
    s.add_argument("--debug-fields", action="store_true", default=None)
    s.add_argument("--no-streaming", dest="streaming", action="store_false", default=None)
    s.add_argument("--no-request", dest="request", action="store_false", default=None)
    s.add_argument("--grpc-port", type=int, help="gRPC port (default 50051, 0 = any free port)")
    s.add_argument("--grpc-host", help="gRPC listen address (default: zenoh's, else loopback)")
    s.add_argument("--grpc-tls-cert", type=Path, help="gRPC TLS: this server's certificate")
    s.add_argument("--grpc-tls-key", type=Path, help="gRPC TLS: this server's private key")
    s.add_argument("--grpc-tls-root-ca", type=Path, help="gRPC TLS: the lab CA for clients")
    s.add_argument(
        "--grpc-no-client-auth", action="store_true",
        help="gRPC TLS without client certificates (robot ids then not bound to identities)",
    )  # fmt: skip
    s.add_argument(
        "--grpc-insecure", action="store_true",
        help="allow plaintext gRPC on a non-loopback address beside a secured zenoh",
    )  # fmt: skip
    s.add_argument("--no-grpc", action="store_true", help="no gRPC endpoint")
    s.add_argument(
        "--no-zenoh", dest="zenoh_enabled", action="store_false", default=None,
        help="no zenoh session (gRPC only)",
    )  # fmt: skip
    s.add_argument(
        "--replicas", action="store_true", default=None,
        help="share the robots with the other servers on this zenoh network",
    )  # fmt: skip
    s.add_argument(
        "--assign", action="append", metavar="ROBOT=SERVER",
        help="static replica assignment (repeatable; implies --replicas)",
    )  # fmt: skip
    s.add_argument("--metrics-port", type=int, help="Prometheus port (0 = any free port)")
    s.add_argument("--no-metrics", action="store_true", help="no Prometheus endpoint")
    s.add_argument("--metrics-addr")
    s.add_argument("--log-level")
    s.add_argument("--log-format", choices=["json", "text"])

    h = sub.add_parser("health", help="exit 0 when the server answers 'ready'")
    _add_zenoh_flags(h)
    h.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the reply")
    h.add_argument(
        "--metrics-url", help="check http://HOST:PORT/metrics (gendp_ready 1) instead of zenoh"
    )
    return parser


def _settings(args: argparse.Namespace, need_checkpoint: bool) -> Any:
    from gendp_server.service.config import load_settings

    flags: dict[str, Any] = {
        k: getattr(args, k, None)
        for k in (
            "checkpoint",
            "server_id",
            "key_prefix",
            "device",
            "num_inference_steps",
            "policy_backend",
            "fields_backend",
            "cache_dir",
            "inject_delay_ms",
            "sampler_noise",
            "sampler_seed",
            "max_batch",
            "torch_threads",
            "batch_window_s",
            "max_obs_age_s",
            "max_message_bytes",
            "debug_fields",
            "streaming",
            "request",
            "metrics_port",
            "metrics_addr",
            "grpc_port",
            "grpc_host",
            "zenoh_enabled",
            "log_level",
            "log_format",
        )
    }
    if getattr(args, "robots", None):
        flags["robots"] = [r.strip() for r in args.robots.split(",") if r.strip()]
    if not need_checkpoint and flags.get("checkpoint") is None:
        import os

        if "GENDP_SERVER_CHECKPOINT" not in os.environ:
            flags["checkpoint"] = Path(".")  # health needs no checkpoint
    settings = load_settings(args.config, **flags)
    updates: dict[str, Any] = {}
    if getattr(args, "no_metrics", False):
        updates["metrics_port"] = None
    if getattr(args, "no_grpc", False):
        updates["grpc_port"] = None
    g = {
        k: v
        for k, v in (
            ("tls_certificate", getattr(args, "grpc_tls_cert", None)),
            ("tls_private_key", getattr(args, "grpc_tls_key", None)),
            ("tls_root_ca", getattr(args, "grpc_tls_root_ca", None)),
            ("require_client_auth", False if getattr(args, "grpc_no_client_auth", False) else None),
            ("insecure", True if getattr(args, "grpc_insecure", False) else None),
        )
        if v is not None
    }
    if g:
        from gendp_server.service.grpc_security import GrpcSecurity

        updates["grpc"] = GrpcSecurity.model_validate({**settings.grpc.model_dump(), **g})
    p = {
        k: v
        for k, v in (
            ("mode", getattr(args, "prefix_mode", None)),
            ("beta", getattr(args, "prefix_beta", None)),
            ("decay_steps", getattr(args, "prefix_decay_steps", None)),
        )
        if v is not None
    }
    if p:
        from gendp_server.service.config import PrefixSettings

        updates["prefix"] = PrefixSettings.model_validate({**settings.prefix.model_dump(), **p})
    if getattr(args, "replicas", None) or getattr(args, "assign", None):
        updates["replicas"] = _replica_flags(settings.replicas, args.assign or [])
    z = {
        k: v
        for k, v in (("mode", args.mode), ("listen", args.listen), ("connect", args.connect))
        if v is not None
    }
    if z:
        from gendp_client.session import SessionConfig

        updates["zenoh"] = SessionConfig.model_validate({**settings.zenoh.model_dump(), **z})
    return settings.model_copy(update=updates) if updates else settings


def _replica_flags(base: Any, assign: list[str]) -> Any:
    """``base`` (ReplicaSettings) enabled, with ``--assign ROBOT=SERVER`` pairs added."""
    from gendp_server.service.replicas import ReplicaSettings

    assignment = dict(base.assignment)
    for pair in assign:
        robot, sep, server = pair.partition("=")
        if not sep or not robot.strip() or not server.strip():
            raise ValueError(f"--assign: {pair!r} is not ROBOT=SERVER")
        assignment[robot.strip()] = server.strip()
    return ReplicaSettings.model_validate(
        {**base.model_dump(), "enabled": True, "assignment": assignment}
    )


def _serve(args: argparse.Namespace) -> int:
    from gendp_server.service.logs import log_event, setup_logging
    from gendp_server.service.server import build_service

    settings = _settings(args, need_checkpoint=True)
    setup_logging(settings.log_level, settings.log_format)
    stop = threading.Event()

    def _on_signal(signum: int, _frame: Any) -> None:
        log_event(log, "signal", signal=signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    server = build_service(settings)
    try:
        server.start()
    except Exception as e:
        log_event(log, "start_failed", logging.ERROR, error=f"{type(e).__name__}: {e}")
        server.stop()
        return 2
    code = 0
    while not stop.wait(0.5):
        if server.worker is not None and not server.worker.alive:
            log_event(log, "worker_died", logging.ERROR)
            code = 1
            break
    server.stop()
    return code


def _health(args: argparse.Namespace) -> int:
    if args.metrics_url:
        import urllib.request

        try:
            with urllib.request.urlopen(args.metrics_url, timeout=args.timeout) as r:
                text = r.read().decode()
        except OSError as e:
            print(f"unhealthy: {args.metrics_url}: {e}", file=sys.stderr)
            return 1
        ready = any(
            line.startswith("gendp_ready{") and line.rstrip().endswith(" 1.0")
            for line in text.splitlines()
        )
        print("ready" if ready else "not ready")
        return 0 if ready else 1

    from gendp_client.session import SessionConfig, open_session
    from gendp_protocols.codec import decode
    from gendp_protocols.keys import Keys
    from gendp_protocols.messages import ServerInfo

    settings = _settings(args, need_checkpoint=False)
    z = settings.zenoh
    if args.connect:
        connect = args.connect
    elif z.mode == "client" or not z.listen:
        connect = z.connect
    else:  # reach our own server's listen endpoints on this host
        connect = [e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for e in z.listen]
    cfg = SessionConfig.model_validate(
        {**z.model_dump(), "mode": "peer" if z.mode == "peer" else "client",
         "listen": [], "connect": connect}
    )  # fmt: skip
    key = Keys(settings.key_prefix).server_info(settings.server_id)
    with open_session(cfg) as session:
        for reply in session.get(key, timeout=args.timeout):
            if reply.ok is None:
                continue
            info = decode(reply.ok.payload.to_bytes(), expect=ServerInfo)
            print(json.dumps(info.model_dump(mode="json")))
            return 0 if info.state == "ready" else 1
    print(f"unhealthy: no reply on {key} via {connect}", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "serve":
            from gendp_server.memory import keep_freed_memory

            keep_freed_memory()  # every frame allocates the same large buffers
            return _serve(args)
        return _health(args)
    except (ValidationError, ValueError, FileNotFoundError) as e:
        print(f"gendp-server {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
