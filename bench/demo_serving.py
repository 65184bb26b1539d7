"""Frame -> chunk at the demo's scale: a demo checkpoint served alone, sim-rendered frames.

    .venv/bin/python bench/demo_serving.py --checkpoint reports/demo/insert_pencil/train/checkpoint \\
        --task insert_pencil [--frames 40] [--rounds 40] [--configs auto-1 torch-1 auto-2 torch-2]

The frames are what the demo's robot sends: an expert episode of the task's train split
rendered in SAPIEN at the checkpoint's image size (4 cameras), every 2nd control step.
For each configuration ``BACKEND-THREADS`` (``--policy-backend`` of ``gendp-server serve``:
``auto``, the shipped default, which serves the policy in ONNX Runtime where the export
matches torch, or ``torch``, the previous default; ``--torch-threads``, or ``default`` for
torch's own count) one server runs
on its own loopback port with the checkpoint (its own backbone: the learned one of the
demo). Every round sends the next frame to every server in turn (the order rotating each
round, so a busy machine slows every row alike) through ``PolicyClient.infer`` (the
synchronous query a robot makes) and waits for the chunk; only one server computes at a
time. Latency = encode + query -> decoded chunk. Reports median / p90 / p99 of that and the
server's own stage timings (fields, policy) per configuration, the load average before and
after, and the backend each server reports; writes JSON (``--out``).

Targets (issue 25): p50 <= 60 ms and p90 <= 80 ms with the demo's backbone.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from serve import free_port, stats  # noqa: E402

TARGET_MS = {"p50": 60.0, "p90": 80.0}


def render_frames(task: str, hw: tuple[int, int], n: int, seed: int = 0) -> list:
    """``n`` observations of the task's expert episode (train split), every 2nd step."""
    from gendp_sim.env import SimEnv

    env = SimEnv(task, hw[1], hw[0])
    env.reset(seed=seed, split="train")
    expert = env.task.expert()
    frames = []
    for t in range(2 * n):
        action = next(expert, None)
        if action is None:
            break
        if t % 2 == 0:
            frames.append(env.observe())
        env.step(action, "ee_pose")
    while len(frames) < n:  # an expert that ends early: its last frames again
        frames.append(frames[len(frames) % max(1, len(frames))])
    return frames


def start(ckpt: Path, port: int, backend: str, threads: int, log: Path) -> subprocess.Popen:
    args = [
        sys.executable, "-m", "gendp_server.cli", "serve", "--checkpoint", str(ckpt),
        "--server-id", f"bench-{backend}-{threads}", "--listen", f"tcp/127.0.0.1:{port}",
        "--no-metrics", "--no-grpc", "--log-level", "WARNING", "--policy-backend", backend,
        "--max-obs-age-s", "30",
    ] + (["--torch-threads", str(threads)] if threads else [])  # fmt: skip
    return subprocess.Popen(
        args, stdout=open(log, "wb"), stderr=subprocess.STDOUT, start_new_session=True
    )


def restamp(obs, robot_id: str, seq: int):
    t = time.time_ns()
    return obs.model_copy(
        update={
            "robot_id": robot_id,
            "episode_id": "bench",
            "seq": seq,
            "capture_time_ns": t,
            "cameras": [c.model_copy(update={"capture_time_ns": t}) for c in obs.cameras],
        }
    )


def summary(values: list[float]) -> dict[str, float]:
    """n, median, p90, p99 (ms) of one configuration's latencies (serve.py's stats)."""
    row = stats(values, 1.0, 0)
    row.pop("chunks_per_s")
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--task", required=True, choices=["insert_pencil", "hang_mug"])
    p.add_argument("--frames", type=int, default=40, help="distinct rendered frames")
    p.add_argument("--rounds", type=int, default=40, help="measured rounds (>= 30)")
    p.add_argument("--warmup", type=int, default=4)
    p.add_argument(
        "--configs", nargs="+", default=["auto-default", "torch-default", "auto-1", "torch-1"]
    )
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "demo_serving.json")
    args = p.parse_args(argv)

    from gendp_client.policy_client import PolicyClient
    from gendp_client.session import loopback, open_session

    cfg = json.loads((args.checkpoint / "config.json").read_text())
    hw = (int(cfg["image_size"][0]), int(cfg["image_size"][1]))
    backbone = (cfg.get("fields") or {}).get("backbone", {})
    print(f"rendering {args.frames} frames of {args.task} at {hw[1]}x{hw[0]} ...", flush=True)
    frames = render_frames(args.task, hw, args.frames)
    tmp = Path(tempfile.mkdtemp(prefix="bench_demo_serving_"))
    configs = [
        (b, 0 if t == "default" else int(t)) for b, t in (c.split("-") for c in args.configs)
    ]
    servers, clients, rows = {}, {}, {}
    load_before = os.getloadavg()
    try:
        for backend, threads in configs:
            name = f"{backend}-{threads or 'default'}"
            port = free_port()
            servers[name] = (
                start(args.checkpoint, port, backend, threads, tmp / f"{name}.log"),
                port,
            )
        for name, (_proc, port) in servers.items():
            session = open_session(loopback(port))
            client = PolicyClient(session, f"bench-{name}")
            info = client.wait_ready(timeout_s=300)
            clients[name] = (session, client, info)
            rows[name] = {"latency": [], "fields": [], "policy": [], "server_total": []}
        names = list(clients)
        for r in tqdm(range(args.warmup + args.rounds), desc="rounds"):
            k = r % len(names)
            for name in names[k:] + names[:k]:
                _, client, _ = clients[name]
                obs = restamp(frames[r % len(frames)], client.robot_id, r)
                t0 = time.perf_counter()
                chunk = client.infer(obs, timeout_s=60)
                dt = (time.perf_counter() - t0) * 1e3
                if r >= args.warmup:
                    row = rows[name]
                    row["latency"].append(dt)
                    for key in ("fields", "policy", "server_total"):
                        row[key].append(float(chunk.timings.get(key, float("nan"))))
    finally:
        for _, (proc, _) in servers.items():
            proc.send_signal(signal.SIGTERM)
        for session, client, _ in clients.values():
            client.close()
            session.close()
        for _, (proc, _) in servers.items():
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    load_after = os.getloadavg()
    result_rows = []
    for name, row in rows.items():
        info = clients[name][2]
        result_rows.append(
            {
                "config": name,
                **summary(row["latency"]),
                "server_fields_median_ms": float(np.nanmedian(row["fields"])),
                "server_policy_median_ms": float(np.nanmedian(row["policy"])),
                "server_total_median_ms": float(np.nanmedian(row["server_total"])),
                "policy_backend": getattr(info, "policy_backend", ""),
            }
        )
    print(
        f"\nbench/demo_serving.py: {args.checkpoint} ({args.task}, backbone "
        f"{backbone.get('kind')}, K = {cfg['policy']['num_points']}, "
        f"{cfg['policy']['noise'].get('num_inference_steps')} denoising steps), 4 x "
        f"{hw[1]}x{hw[0]}, {args.rounds} rounds, {os.cpu_count()} CPUs, load average "
        f"{load_before[0]:.1f} before / {load_after[0]:.1f} after"
    )
    print("| config | p50 ms | p90 ms | p99 ms | server fields | server policy | backend |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- |")
    for r in result_rows:
        print(
            f"| {r['config']} | {r['median_ms']:.1f} | {r['p90_ms']:.1f} | {r['p99_ms']:.1f} | "
            f"{r['server_fields_median_ms']:.1f} | {r['server_policy_median_ms']:.1f} | "
            f"{r['policy_backend']} |"
        )
    print(f"targets: p50 <= {TARGET_MS['p50']:.0f} ms, p90 <= {TARGET_MS['p90']:.0f} ms")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "checkpoint": str(args.checkpoint),
                "task": args.task,
                "backbone": backbone,
                "image_hw": list(hw),
                "rounds": args.rounds,
                "rows": result_rows,
                "targets_ms": TARGET_MS,
                "load_average": {"before": load_before, "after": load_after},
                "cpu_count": os.cpu_count(),
                "machine": platform.processor() or platform.machine(),
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
