"""Latency cost of TLS (mutual authentication) versus plain TCP on loopback, zenoh and gRPC.

    .venv/bin/python bench/tls.py [--runs 200] [--height 480] [--width 640]

A 4-camera RGBD observation (``synthetic_observation``, encoded with ``gendp_protocols.codec``,
raw and compressed) is put on ``.../obs``; an echo process (this script with ``--responder``)
puts the same bytes back on another key; the time is put -> echo received, so the frame
crosses the link twice. Shared memory is off in both cases (it would bypass the link, and
the TLS under test with it). Certificates come from ``gendp_client.certs.init_lab`` in a
temporary directory; the TLS run uses mutual TLS.

The gRPC rows do the same with the server's transport: the observation as a serialized
``gendp.v1.Observation`` in a unary call to an echo server process (``--responder grpc`` /
``grpcs``), which returns the same bytes; plain ``add_insecure_port`` against
``ssl_server_credentials(require_client_auth=True)`` with the same lab certificates, the
client verifying the server's SAN ``127.0.0.1``. Prints median/p90/p99 and writes
reports/bench/tls.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import zenoh
from gendp_client import SessionConfig, open_session
from gendp_client.certs import init_lab
from gendp_client.grpc_client import channel_options, tls_channel_credentials
from gendp_protocols import Keys, encode
from gendp_protocols.codec import COMPRESSED, RAW
from gendp_protocols.rpc.convert import observation_to_pb
from gendp_protocols.synthetic import synthetic_observation
from tqdm import tqdm

ROBOT = "bench-robot"
SERVER = "bench-echo"
ECHO_KEY = "gendp/bench/echo"
WARMUP = 5
GRPC_ECHO = "/gendp.bench.Echo/Echo"
GRPC_MAX_BYTES = 64 << 20


def session_config(transport: str, port: int, listen: bool, certs: Path) -> SessionConfig:
    host = "localhost" if transport == "tls" else "127.0.0.1"
    endpoint = f"{transport}/{host}:{port}"
    cfg = SessionConfig(
        listen=[endpoint] if listen else [],
        connect=[] if listen else [endpoint],
        shared_memory=False,
    )
    if transport == "tls":
        name = f"server-{SERVER}" if listen else f"robot-{ROBOT}"
        cfg = cfg.model_copy(
            update={
                "tls_root_ca": certs / "ca.pem",
                "tls_certificate": certs / name / "cert.pem",
                "tls_private_key": certs / name / "key.pem",
            }
        )
    return cfg


def responder(transport: str, port: int, certs: Path) -> None:
    with open_session(session_config(transport, port, True, certs)) as s:
        pub = s.declare_publisher(ECHO_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        sub = s.declare_subscriber(Keys().obs(ROBOT), lambda smp: pub.put(smp.payload))
        print("READY", flush=True)
        sys.stdin.read()  # until the parent closes our stdin
        sub.undeclare()
        pub.undeclare()


def grpc_responder(transport: str, port: int, certs: Path) -> None:
    from concurrent import futures

    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=4), options=channel_options(GRPC_MAX_BYTES)
    )
    echo = grpc.unary_unary_rpc_method_handler(lambda req, _ctx: req)  # bytes in, bytes out
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler("gendp.bench.Echo", {"Echo": echo}),)
    )
    address = f"127.0.0.1:{port}"
    if transport == "grpcs":
        name = certs / f"server-{SERVER}"
        creds = grpc.ssl_server_credentials(
            [((name / "key.pem").read_bytes(), (name / "cert.pem").read_bytes())],
            root_certificates=(certs / "ca.pem").read_bytes(),
            require_client_auth=True,
        )
        server.add_secure_port(address, creds)
    else:
        server.add_insecure_port(address)
    server.start()
    print("READY", flush=True)
    sys.stdin.read()
    server.stop(1).wait(2)


def start_responder(transport: str, port: int, certs: Path) -> subprocess.Popen:
    """This script as an echo responder process on ``transport``, once it says READY."""
    proc = subprocess.Popen(
        [sys.executable, __file__, "--responder", transport, "--port", str(port)]
        + ["--certs", str(certs)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    if proc.stdout.readline().strip() != "READY":
        raise RuntimeError(f"{transport} responder did not start")
    return proc


class GrpcEchoLink:
    """A gRPC echo server process and a channel to it (plain or mutual TLS)."""

    def __init__(self, transport: str, port: int, certs: Path) -> None:
        self.transport = transport
        self.proc = start_responder(transport, port, certs)
        target, opts = f"127.0.0.1:{port}", channel_options(GRPC_MAX_BYTES)
        if transport == "grpcs":
            me = certs / f"robot-{ROBOT}"
            creds = tls_channel_credentials(certs / "ca.pem", me / "cert.pem", me / "key.pem")
            self.channel = grpc.secure_channel(target, creds, options=opts)
        else:
            self.channel = grpc.insecure_channel(target, options=opts)
        self.call = self.channel.unary_unary(GRPC_ECHO)
        if self.call(b"ping", timeout=30) != b"ping":
            raise RuntimeError(f"{transport}: the responder echoed something else")

    def round_trip_ms(self, payload: bytes) -> float:
        t0 = time.perf_counter()
        back = self.call(payload, timeout=10)
        dt = 1e3 * (time.perf_counter() - t0)
        if len(back) != len(payload):
            raise RuntimeError(f"{self.transport}: echo of {len(back)} bytes for {len(payload)}")
        return dt

    def close(self) -> None:
        self.channel.close()
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


def stats(ms: list[float]) -> dict[str, float]:
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "n": len(ms),
    }


class EchoLink:
    """An echo responder process and a client session on one transport."""

    def __init__(self, transport: str, port: int, certs: Path) -> None:
        self.transport = transport
        self.proc = start_responder(transport, port, certs)
        self.arrived = threading.Event()
        self.session = open_session(session_config(transport, port, False, certs))
        self.sub = self.session.declare_subscriber(ECHO_KEY, lambda _smp: self.arrived.set())
        self.pub = self.session.declare_publisher(
            Keys().obs(ROBOT), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        for _ in range(100):  # until the responder's subscription has reached us
            self.pub.put(b"ping")
            if self.arrived.wait(0.1):
                break
        else:
            raise TimeoutError(f"{transport}: the responder never echoed")

    def round_trip_ms(self, payload: bytes) -> float:
        self.arrived.clear()
        t0 = time.perf_counter()
        self.pub.put(payload)
        if not self.arrived.wait(10.0):
            raise TimeoutError(f"{self.transport}: no echo")
        return 1e3 * (time.perf_counter() - t0)

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.session.close()
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


def measure(links: dict[str, EchoLink], payload: bytes, runs: int) -> dict[str, list[float]]:
    """Round trips on every link, interleaved (order alternating) so that load from other
    processes on the host hits both alike."""
    ms: dict[str, list[float]] = {t: [] for t in links}
    order = list(links)
    for i in tqdm(range(runs + WARMUP), desc=f"{len(payload) >> 10} KiB"):
        for t in order if i % 2 == 0 else order[::-1]:
            dt = links[t].round_trip_ms(payload)
            if i >= WARMUP:
                ms[t].append(dt)
    return ms


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--port", type=int, default=17561)
    ap.add_argument("--responder", choices=["tcp", "tls", "grpc", "grpcs"])
    ap.add_argument("--certs", type=Path)
    ap.add_argument("--out", type=Path, default=Path("reports/bench/tls.json"))
    args = ap.parse_args()
    if args.responder in ("grpc", "grpcs"):
        grpc_responder(args.responder, args.port, args.certs)
        return
    if args.responder:
        responder(args.responder, args.port, args.certs)
        return
    if args.runs < 100:
        ap.error("--runs must be at least 100 for a p99")
    obs = synthetic_observation(4, args.height, args.width, robot_id=ROBOT)
    payloads = {"raw": encode(obs, RAW), "compressed": encode(obs, COMPRESSED)}
    pb_payloads = {
        "raw": observation_to_pb(obs, RAW).SerializeToString(),
        "compressed": observation_to_pb(obs, COMPRESSED).SerializeToString(),
    }
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        certs = Path(tmp)
        init_lab(certs, servers=[SERVER], robots=[ROBOT], days=1)
        links = {t: EchoLink(t, args.port + n, certs) for n, t in enumerate(("tcp", "tls"))}
        try:
            for name, payload in payloads.items():
                ms = measure(links, payload, args.runs)
                results[name] = {"bytes": len(payload)} | {t: stats(v) for t, v in ms.items()}
        finally:
            for link in links.values():
                link.close()
        glinks = {
            t: GrpcEchoLink(g, args.port + 2 + n, certs)
            for n, (t, g) in enumerate((("tcp", "grpc"), ("tls", "grpcs")))
        }
        try:
            for name, payload in pb_payloads.items():
                ms = measure(glinks, payload, args.runs)
                results[name]["grpc"] = {"bytes": len(payload)} | {
                    t: stats(v) for t, v in ms.items()
                }
        finally:
            for link in glinks.values():
                link.close()
    print(
        f"\n4 cameras {args.width}x{args.height}, put -> echo (frame crosses loopback twice), "
        f"{args.runs} runs, shared memory off"
    )
    print(
        f"{'frame':<11} {'via':<6} {'MB':>6} {'link':<5} {'median ms':>10} {'p90 ms':>8} "
        f"{'p99 ms':>8}"
    )
    for name, zr in results.items():
        for via, r in (("zenoh", zr), ("grpc", zr["grpc"])):
            for transport in ("tcp", "tls"):
                st = r[transport]
                print(
                    f"{name:<11} {via:<6} {r['bytes'] / 1e6:>6.2f} {transport:<5} "
                    f"{st['median_ms']:>10.2f} {st['p90_ms']:>8.2f} {st['p99_ms']:>8.2f}"
                )
            r["tls_minus_tcp_median_ms"] = r["tls"]["median_ms"] - r["tcp"]["median_ms"]
            print(f"{'':<11} {'':<6} {'':>6} {'cost':<5} {r['tls_minus_tcp_median_ms']:>+10.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "runs": args.runs,
                "image": [args.height, args.width],
                "cameras": 4,
                "measure": "put -> echo received (two crossings), shared memory off, mTLS, "
                "interleaved; grpc: unary echo of the protobuf Observation, plain vs mTLS",
                "grpc": grpc.__version__,
                "load_avg": list(os.getloadavg()),
                "zenoh": zenoh.__version__ if hasattr(zenoh, "__version__") else None,
                "host": platform.node(),
                "cpus": platform.processor() or platform.machine(),
                "results": results,
            },
            indent=2,
        )
    )
    print(f"load average (1/5/15 min) at the end: {os.getloadavg()}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
