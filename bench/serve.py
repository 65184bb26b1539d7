"""Frame-to-chunk latency and throughput of the policy server over zenoh, against the same
pipeline called in-process, for 1, 2 and 4 robots, in one run.

    .venv/bin/python bench/serve.py [--image 480x640] [--robots 1 2 4] [--steps 30]

In-process: ``compute_frames`` on the robots' new frames (one batch) + ``predict`` (one batch),
as the server's worker does. Over zenoh: a ``gendp-server serve`` subprocess on loopback;
each robot (a PolicyClient in its own thread) publishes a frame, waits for its chunk and
publishes the next (closed loop). Latency = encode + publish -> chunk callback. Throughput
= chunks per second over all robots. Prints a table, writes reports/bench/serve.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Frames:
    """Synthetic observations for one robot, restamped on every call."""

    def __init__(self, robot_id: str, hw: tuple[int, int], seed: int) -> None:
        from gendp_protocols.synthetic import synthetic_observation

        self.robot_id = robot_id
        self.seq = 0
        self.scenes = [synthetic_observation(4, *hw, seed=seed + i) for i in range(2)]

    def next(self):
        t = time.time_ns()
        base = self.scenes[self.seq % len(self.scenes)]
        obs = base.model_copy(
            update={
                "robot_id": self.robot_id,
                "episode_id": "bench",
                "seq": self.seq,
                "capture_time_ns": t,
                "cameras": [c.model_copy(update={"capture_time_ns": t}) for c in base.cameras],
            }
        )
        self.seq += 1
        return obs


def stats(ms: list[float], seconds: float, chunks: int) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "n": int(a.size),
        "median_ms": float(np.median(a)),
        "p90_ms": float(np.percentile(a, 90)),
        "p99_ms": float(np.percentile(a, 99)),
        "chunks_per_s": chunks / seconds,
    }


def bench_in_process(ckpt: Path, robots: int, steps: int, warmup: int) -> dict[str, float]:
    from gendp_server.service.checkpoint_pipeline import CheckpointPipeline

    pipe = CheckpointPipeline.load(ckpt)
    frames = [Frames(f"r{i}", pipe.spec.image_size, seed=10 * i) for i in range(robots)]
    prev = pipe.compute_frames([f.next() for f in frames])
    lat: list[float] = []
    t_start = None
    for step in tqdm(range(warmup + steps), desc=f"in-process x{robots}", leave=False):
        if step == warmup:
            t_start = time.perf_counter()
        t0 = time.perf_counter()
        cur = pipe.compute_frames([f.next() for f in frames])
        pipe.predict([[p, c] for p, c in zip(prev, cur)])
        prev = cur
        if step >= warmup:
            lat += [(time.perf_counter() - t0) * 1e3] * robots
    assert t_start is not None
    return stats(lat, time.perf_counter() - t_start, steps * robots)


def start_server(ckpt: Path, port: int, log: Path, max_batch: int) -> subprocess.Popen:
    args = [
        sys.executable, "-m", "gendp_server.cli", "serve", "--checkpoint", str(ckpt),
        "--server-id", "bench", "--listen", f"tcp/127.0.0.1:{port}", "--no-metrics",
        "--max-batch", str(max_batch), "--log-level", "WARNING",
    ]  # fmt: skip
    return subprocess.Popen(
        args, stdout=open(log, "wb"), stderr=subprocess.STDOUT, start_new_session=True
    )


def bench_zenoh(port: int, hw: tuple[int, int], robots: int, steps: int, warmup: int) -> dict:
    from gendp_client.policy_client import PolicyClient
    from gendp_client.session import loopback, open_session

    lat: list[float] = []
    batch: list[float] = []
    server_ms: list[float] = []
    lock = threading.Lock()
    barrier = threading.Barrier(robots + 1)
    bar = tqdm(total=robots * (steps + warmup), desc=f"zenoh x{robots}", leave=False)

    def robot(i: int, session) -> None:
        got = threading.Event()
        last: list = []

        def on_chunk(c) -> None:
            last.append((time.perf_counter(), c))
            got.set()

        client = PolicyClient(session, f"bench-{robots}-{i}", on_chunk=on_chunk)
        client.connect(timeout_s=30)
        frames = Frames(client.robot_id, hw, seed=10 * i)
        barrier.wait()
        for step in range(warmup + steps):
            got.clear()
            obs = frames.next()
            t0 = time.perf_counter()
            client.publish(obs)
            while not got.wait(30):
                raise TimeoutError(f"robot {i}: no chunk for seq {obs.seq}")
            t1, chunk = last[-1]
            if chunk.obs_seq != obs.seq:  # a late chunk for an older frame
                got.clear()
                if not got.wait(30):
                    raise TimeoutError(f"robot {i}: no chunk for seq {obs.seq}")
                t1, chunk = last[-1]
            if step >= warmup:
                with lock:
                    lat.append((t1 - t0) * 1e3)
                    batch.append(chunk.timings.get("batch_size", 1.0))
                    server_ms.append(chunk.timings.get("server_total", float("nan")))
            bar.update()
            if step == warmup - 1:
                barrier.wait()
        client.close()

    with open_session(loopback(port)) as session:
        threads = [threading.Thread(target=robot, args=(i, session)) for i in range(robots)]
        for t in threads:
            t.start()
        barrier.wait()  # all connected
        barrier.wait()  # all warmed up
        t_start = time.perf_counter()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - t_start
    bar.close()
    out = stats(lat, elapsed, len(lat))
    out["mean_batch_size"] = float(np.mean(batch))
    out["server_median_ms"] = float(np.nanmedian(server_ms))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--image", default="480x640", help="HxW of each of the 4 cameras")
    p.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--steps", type=int, default=30, help="measured steps per robot count")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--preset", default="tiny", help="policy preset of the random checkpoint")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "serve.json")
    args = p.parse_args()
    hw = tuple(int(v) for v in args.image.lower().split("x"))
    assert len(hw) == 2

    from gendp_server.policy import create_random_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="bench_serve_"))
    ckpt = create_random_checkpoint(
        tmp / "ckpt", preset=args.preset, image_size=hw, cameras=[f"camera_{i}" for i in range(4)]
    )
    rows: list[dict] = []
    for r in args.robots:
        rows.append(
            {
                "mode": "in-process",
                "robots": r,
                **bench_in_process(ckpt, r, args.steps, args.warmup),
            }
        )

    port = free_port()
    server = start_server(ckpt, port, tmp / "server.log", max(args.robots))
    try:
        for r in args.robots:
            rows.append(
                {"mode": "zenoh", "robots": r, **bench_zenoh(port, hw, r, args.steps, args.warmup)}
            )
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)

    base = {r["robots"]: r for r in rows if r["mode"] == "in-process"}
    print(
        f"\nbench/serve.py: 4 cameras {hw[0]}x{hw[1]}, preset {args.preset}, {os.cpu_count()} CPUs"
    )
    print(f"{'mode':<11} {'robots':>6} {'n':>5} {'median':>8} {'p90':>8} {'p99':>8} "
          f"{'chunks/s':>9} {'+median':>8} {'batch':>6}")  # fmt: skip
    for row in rows:
        extra = row["median_ms"] - base[row["robots"]]["median_ms"]
        row["added_median_ms"] = extra if row["mode"] == "zenoh" else 0.0
        print(
            f"{row['mode']:<11} {row['robots']:>6} {row['n']:>5} {row['median_ms']:>8.1f} "
            f"{row['p90_ms']:>8.1f} {row['p99_ms']:>8.1f} {row['chunks_per_s']:>9.2f} "
            f"{row['added_median_ms']:>8.1f} {row.get('mean_batch_size', row['robots']):>6.2f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "benchmark": "serve",
        "image_size": list(hw),
        "cameras": 4,
        "preset": args.preset,
        "steps": args.steps,
        "host": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "rows": rows,
        "target": "zenoh adds <= 5 ms median over in-process (1 robot); chunks/s grows with robots",
    }
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
