"""gRPC vs zenoh: frame-to-chunk latency of one policy server for the same frames, in one run.

    .venv/bin/python bench/serve_grpc.py [--image 480x640] [--steps 40] [--warmup 5]

One ``gendp-server serve`` subprocess on loopback serves both transports from the same
sessions, models and worker. Each round sends the *same* 4-camera observation (restamped)
over every path, one after another in alternating order so both see the same load:

- ``zenoh publish``: ``PolicyClient.publish`` -> ``on_chunk`` (streaming);
- ``grpc stream``: ``GrpcPolicyClient.publish`` (bidirectional Stream) -> ``on_chunk``;
- ``zenoh infer``: ``PolicyClient.infer`` (query/reply);
- ``grpc infer``: ``GrpcPolicyClient.infer`` (unary).

Latency = encode + send -> chunk in the client (includes the server's fields + policy
time, reported separately as ``server_ms`` from the chunk's timings). Prints a table of
median/p90, writes reports/bench/serve_grpc.json. Bench this in a quiet machine: the numbers
include whatever else the CPU is doing.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


class Waiter:
    """on_chunk target: wait for the chunk of one seq."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.chunks: dict[int, tuple[int, object]] = {}

    def on_chunk(self, chunk) -> None:
        with self.cond:
            self.chunks[chunk.obs_seq] = (time.perf_counter_ns(), chunk)
            self.cond.notify_all()

    def wait(self, seq: int, timeout_s: float = 60.0):
        with self.cond:
            if not self.cond.wait_for(lambda: seq in self.chunks, timeout_s):
                raise TimeoutError(f"no chunk for seq {seq}")
            return self.chunks.pop(seq)


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"n": len(a), "median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "min_ms": float(a.min())}  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--image", default="480x640", help="HxW of each of the 4 cameras")
    p.add_argument("--steps", type=int, default=40, help="measured rounds")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "serve_grpc.json")
    args = p.parse_args()
    hw = tuple(int(x) for x in args.image.split("x"))

    from gendp_client.grpc_client import GrpcPolicyClient
    from gendp_client.policy_client import PolicyClient
    from gendp_client.session import loopback, open_session

    from tests.conftest import free_port
    from tests.e2e.server_fixture import FrameSource, ServerProcess, make_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="bench_serve_grpc_"))
    ckpt = make_checkpoint(tmp / "ckpt", image_size=hw)
    server = ServerProcess(ckpt, free_port(), tmp / "server.log", server_id="bench-grpc").start()
    try:
        ready = server.wait_ready(300)
        target = f"127.0.0.1:{ready['grpc_port']}"
        zw, gw = Waiter(), Waiter()
        with open_session(loopback(server.port)) as session:
            zc = PolicyClient(session, "bench-z", on_chunk=zw.on_chunk)
            gc = GrpcPolicyClient(target, "bench-g", on_chunk=gw.on_chunk)
            zc.connect(30)
            gc.connect(30)
            zsrc = FrameSource("bench-z", image_size=hw, variants=1)
            gsrc = FrameSource("bench-g", image_size=hw, variants=1)

            def zenoh_publish():
                obs = zsrc.next()
                t = time.perf_counter_ns()
                zc.publish(obs)
                t1, chunk = zw.wait(obs.seq)
                return (t1 - t) * 1e-6, chunk

            def grpc_stream():
                obs = gsrc.next()
                t = time.perf_counter_ns()
                gc.publish(obs)
                t1, chunk = gw.wait(obs.seq)
                return (t1 - t) * 1e-6, chunk

            def zenoh_infer():
                obs = zsrc.next()
                t = time.perf_counter_ns()
                chunk = zc.infer(obs, 60)
                return (time.perf_counter_ns() - t) * 1e-6, chunk

            def grpc_infer():
                obs = gsrc.next()
                t = time.perf_counter_ns()
                chunk = gc.infer(obs, 60)
                return (time.perf_counter_ns() - t) * 1e-6, chunk

            paths = {"zenoh publish": zenoh_publish, "grpc stream": grpc_stream,
                     "zenoh infer": zenoh_infer, "grpc infer": grpc_infer}  # fmt: skip
            lat: dict[str, list[float]] = {k: [] for k in paths}
            srv: dict[str, list[float]] = {k: [] for k in paths}
            names = list(paths)
            for i in tqdm(range(args.warmup + args.steps), desc="rounds"):
                order = names if i % 2 == 0 else names[::-1]
                for name in order:
                    ms, chunk = paths[name]()
                    if i >= args.warmup:
                        lat[name].append(ms)
                        srv[name].append(chunk.timings["server_total"])
            gc.close()
            zc.close()
    finally:
        server.terminate()

    rows = {}
    print(f"\n4 cameras {hw[0]}x{hw[1]} raw, tiny random policy, {args.steps} rounds, "
          f"{platform.node()}")  # fmt: skip
    print(
        f"{'path':<15} {'median ms':>10} {'p90 ms':>8} {'server median ms':>17} {'transport ms':>13}"
    )
    for name in names:
        s = _stats(lat[name])
        s["server_median_ms"] = float(np.median(srv[name]))
        s["transport_median_ms"] = float(np.median(np.asarray(lat[name]) - np.asarray(srv[name])))
        rows[name] = s
        print(f"{name:<15} {s['median_ms']:>10.1f} {s['p90_ms']:>8.1f} "
              f"{s['server_median_ms']:>17.1f} {s['transport_median_ms']:>13.1f}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"image": list(hw), "steps": args.steps, "host": platform.node(),
                                    "results": rows}, indent=2))  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
