"""Latency cost of zenoh TLS (mutual authentication) versus plain TCP, on loopback.

    .venv/bin/python bench/tls.py [--runs 200] [--height 480] [--width 640]

A 4-camera RGBD observation (``synthetic_observation``, encoded with ``gendp_protocols.codec``,
raw and compressed) is put on ``.../obs``; an echo process (this script with ``--responder``)
puts the same bytes back on another key; the time is put -> echo received, so the frame
crosses the link twice. Shared memory is off in both cases (it would bypass the link, and
the TLS under test with it). Certificates come from ``gendp_client.certs.init_lab`` in a
temporary directory; the TLS run uses mutual TLS. Prints median/p90/p99 and writes
reports/bench/tls.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from gendp_client import SessionConfig, open_session
from gendp_client.certs import init_lab
from gendp_protocols import Keys, encode
from gendp_protocols.codec import COMPRESSED, RAW
from gendp_protocols.synthetic import synthetic_observation
from tqdm import tqdm

ROBOT = "bench-robot"
SERVER = "bench-echo"
ECHO_KEY = "gendp/bench/echo"
WARMUP = 5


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
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--responder", transport, "--port", str(port)]
            + ["--certs", str(certs)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        if self.proc.stdout.readline().strip() != "READY":
            raise RuntimeError(f"{transport} responder did not start")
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
    ap.add_argument("--responder", choices=["tcp", "tls"])
    ap.add_argument("--certs", type=Path)
    ap.add_argument("--out", type=Path, default=Path("reports/bench/tls.json"))
    args = ap.parse_args()
    if args.responder:
        responder(args.responder, args.port, args.certs)
        return
    if args.runs < 100:
        ap.error("--runs must be at least 100 for a p99")
    obs = synthetic_observation(4, args.height, args.width, robot_id=ROBOT)
    payloads = {"raw": encode(obs, RAW), "compressed": encode(obs, COMPRESSED)}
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
    print(
        f"\n4 cameras {args.width}x{args.height}, put -> echo (frame crosses loopback twice), "
        f"{args.runs} runs, shared memory off"
    )
    print(f"{'frame':<11} {'MB':>6} {'link':<5} {'median ms':>10} {'p90 ms':>8} {'p99 ms':>8}")
    for name, r in results.items():
        for transport in ("tcp", "tls"):
            st = r[transport]
            print(
                f"{name:<11} {r['bytes'] / 1e6:>6.2f} {transport:<5} {st['median_ms']:>10.2f} "
                f"{st['p90_ms']:>8.2f} {st['p99_ms']:>8.2f}"
            )
        r["tls_minus_tcp_median_ms"] = r["tls"]["median_ms"] - r["tcp"]["median_ms"]
        print(f"{'':<11} {'':>6} {'cost':<5} {r['tls_minus_tcp_median_ms']:>+10.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "runs": args.runs,
                "image": [args.height, args.width],
                "cameras": 4,
                "measure": "put -> echo received (two crossings), shared memory off, mTLS, interleaved",
                "zenoh": zenoh.__version__ if hasattr(zenoh, "__version__") else None,
                "host": platform.node(),
                "cpus": platform.processor() or platform.machine(),
                "results": results,
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
