"""Frame-to-chunk latency and throughput of the policy server over zenoh, against the same
pipeline called in-process, for 1, 2 and 4 robots, in one run.

    .venv/bin/python bench/serve.py [--image 480x640] [--robots 1 2 4] [--steps 30]

In-process: ``compute_frames`` on the robots' new frames (one batch) + ``predict`` (one batch),
as the server's worker does (the pipeline's default ``geometry_threads``); ``in-process-<N>thr`` is
the same with the per-observation geometry of a batch in N threads (``--compare-geometry-threads``),
timed in the same loop over the same frames. Over zenoh: a ``gendp-server serve`` subprocess on loopback;
in each round every robot (a PolicyClient) publishes a frame and waits for its chunk. The robot
counts are interleaved round by round (not one after the other), so a change in the load of
a shared machine hits every row alike. Latency = encode + publish -> chunk callback. Throughput
= chunks per second over all robots. In-process steps and zenoh rounds alternate, so both
see the same load on a shared machine. Prints a table, writes reports/bench/serve.json.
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


SCENES = ("random", "analytic")
"""Frames for the benches: ``random`` - every camera's depth a plausible, independent
surface (the views disagree, so the workspace box is full of points and the surface
filter keeps few; GenDP's worst case); ``analytic`` - one exact scene (objects on a table,
the table outside the box) rendered by every camera, as a calibrated rig sees it."""


def scene_observation(scene: str, hw: tuple[int, int], seed: int):
    """One observation of ``scene`` (see :data:`SCENES`), cameras ``camera_0..3``."""
    from dataclasses import replace

    from gendp_protocols.synthetic import SyntheticScene, default_objects, synthetic_observation

    random_obs = synthetic_observation(4, *hw, seed=seed)
    if scene == "random":
        return random_obs
    if scene != "analytic":
        raise ValueError(f"scene: {scene!r}, expected one of {SCENES}")
    rng = np.random.default_rng(seed)
    objects = [
        replace(o, center=tuple(np.add(o.center, [*rng.uniform(-0.03, 0.03, 2), 0.0])))
        for o in default_objects()
    ]
    obs = SyntheticScene(objects).observation(*hw)
    cameras = [c.model_copy(update={"name": f"camera_{i}"}) for i, c in enumerate(obs.cameras)]
    return obs.model_copy(update={"cameras": cameras, "proprio": random_obs.proprio})


class Frames:
    """Synthetic observations for one robot, restamped on every call."""

    def __init__(
        self, robot_id: str, hw: tuple[int, int], seed: int, scene: str = "random"
    ) -> None:
        self.robot_id = robot_id
        self.seq = 0
        self.scenes = [scene_observation(scene, hw, seed + i) for i in range(2)]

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


def start_server(
    ckpt: Path, port: int, log: Path, max_batch: int, torch_threads: int, window_s: float
) -> subprocess.Popen:
    args = [
        sys.executable, "-m", "gendp_server.cli", "serve", "--checkpoint", str(ckpt),
        "--server-id", "bench", "--listen", f"tcp/127.0.0.1:{port}", "--no-metrics",
        "--max-batch", str(max_batch), "--log-level", "WARNING",
        "--torch-threads", str(torch_threads), "--batch-window-s", str(window_s),
        "--max-obs-age-s", "30",  # a throughput bench: a loaded box must not make frames stale
    ]  # fmt: skip
    return subprocess.Popen(
        args, stdout=open(log, "wb"), stderr=subprocess.STDOUT, start_new_session=True
    )


class Robot:
    """A PolicyClient that records when each chunk arrived."""

    def __init__(self, session, robot_id: str, hw: tuple[int, int], seed: int, scene: str) -> None:
        from gendp_client.policy_client import PolicyClient

        self.cond = threading.Condition()
        self.arrived: dict[int, tuple[float, object]] = {}
        self.client = PolicyClient(session, robot_id, on_chunk=self._on_chunk)
        self.client.connect(timeout_s=60)
        self.frames = Frames(robot_id, hw, seed, scene)

    def _on_chunk(self, chunk) -> None:
        with self.cond:
            self.arrived[chunk.obs_seq] = (time.perf_counter(), chunk)
            self.cond.notify_all()

    def wait(self, seq: int, timeout_s: float = 60.0) -> tuple[float, object]:
        with self.cond:
            if not self.cond.wait_for(lambda: seq in self.arrived, timeout_s):
                raise TimeoutError(f"{self.client.robot_id}: no chunk for seq {seq}")
            return self.arrived.pop(seq)


class RobotGroup:
    """One robot count: its in-process frames (both pipelines), its zenoh robots and what was
    measured for it."""

    def __init__(self, pipe, other, session, robots: int, scene: str) -> None:
        hw = pipe.spec.image_size
        self.robots = robots
        self.pipe, self.other = pipe, other
        self.local = [
            Frames(f"local-{robots}-{i}", hw, seed=10 * i, scene=scene) for i in range(robots)
        ]
        self.prev = pipe.compute_frames([f.next() for f in self.local])
        self.prev_other = other.compute_frames([f.next() for f in self.local])
        self.remote = [
            Robot(session, f"bench-{robots}-{i}", hw, 10 * i, scene) for i in range(robots)
        ]
        self.ms: dict[str, list[float]] = {"in-process": [], "other": [], "zenoh": []}
        self.time = {"in-process": 0.0, "other": 0.0, "zenoh": 0.0}
        self.z_overhead: list[float] = []
        self.z_in_server: list[float] = []
        self.z_wire: list[float] = []
        self.z_batch: list[float] = []

    def _in_process(self, which: str, measured: bool) -> None:
        pipe = self.pipe if which == "in-process" else self.other
        prev = self.prev if which == "in-process" else self.prev_other
        t0 = time.perf_counter()
        cur = pipe.compute_frames([f.next() for f in self.local])
        pipe.predict([[p, c] for p, c in zip(prev, cur)])
        dt = time.perf_counter() - t0
        if which == "in-process":
            self.prev = cur
        else:
            self.prev_other = cur
        if measured:
            self.ms[which] += [dt * 1e3] * self.robots
            self.time[which] += dt

    def step(self, measured: bool) -> None:
        """One in-process step of each pipeline and one zenoh round (every robot publishes
        a frame and waits for its chunk)."""
        self._in_process("in-process", measured)
        self._in_process("other", measured)
        t_round = time.perf_counter()
        sent = []
        for r in self.remote:
            obs = r.frames.next()
            t_pub = time.perf_counter()
            r.client.publish(obs)
            sent.append((r, obs.seq, t_pub))
        for r, seq, t_pub in sent:
            t_arr, chunk = r.wait(seq)
            if measured:
                lat = (t_arr - t_pub) * 1e3
                self.ms["zenoh"].append(lat)
                compute = chunk.timings["fields"] + chunk.timings["policy"]
                self.z_overhead.append(lat - compute)
                self.z_in_server.append(chunk.timings["server_total"] - compute)
                self.z_wire.append(lat - chunk.timings["server_total"])
                self.z_batch.append(chunk.timings.get("batch_size", 1.0))
        if measured:
            self.time["zenoh"] += time.perf_counter() - t_round

    def rows(self, other_mode: str) -> list[dict]:
        for r in self.remote:
            r.client.close()
        n = len(self.ms["in-process"])
        zen = stats(self.ms["zenoh"], self.time["zenoh"], len(self.ms["zenoh"]))
        zen["overhead_median_ms"] = float(np.median(self.z_overhead))
        zen["overhead_p90_ms"] = float(np.percentile(self.z_overhead, 90))
        zen["server_side_overhead_median_ms"] = float(np.median(self.z_in_server))
        zen["client_and_wire_median_ms"] = float(np.median(self.z_wire))
        zen["mean_batch_size"] = float(np.mean(self.z_batch))
        return [
            {
                "mode": other_mode,
                "robots": self.robots,
                **stats(self.ms["other"], self.time["other"], n),
            },
            {
                "mode": "in-process",
                "robots": self.robots,
                **stats(self.ms["in-process"], self.time["in-process"], n),
            },
            {"mode": "zenoh", "robots": self.robots, **zen},
        ]


def bench_robots(
    pipe,
    other,
    other_mode: str,
    session,
    counts: list[int],
    steps: int,
    warmup: int,
    scene: str = "random",
) -> list[dict]:
    """Every robot count in one loop: each round runs one step of every count (in turn,
    the order rotating every round), so every row sees the same machine load; within a
    count, the default pipeline, the other one and the zenoh round alternate."""
    groups = [RobotGroup(pipe, other, session, r, scene) for r in counts]
    for step in tqdm(range(warmup + steps), desc=f"robots {counts}", leave=False):
        k = step % len(groups)
        for g in groups[k:] + groups[:k]:
            g.step(step >= warmup)
    return [row for g in groups for row in g.rows(other_mode)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--image", default="480x640", help="HxW of each of the 4 cameras")
    p.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--steps", type=int, default=30, help="measured steps per robot count")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--scene", default="random", choices=SCENES, help="see SCENES")
    p.add_argument("--preset", default="tiny", help="policy preset of the random checkpoint")
    p.add_argument("--batch-window-s", type=float, default=0.02, help="the server's batch window")
    p.add_argument(
        "--pixel-stride", type=int, default=1, help="fields: back-project every n-th pixel"
    )
    p.add_argument(
        "--torch-threads", type=int, default=1, help="torch CPU threads, here and in the server"
    )
    p.add_argument(
        "--compare-geometry-threads",
        type=int,
        default=2,
        help="an in-process row with this many geometry threads beside the default pipeline",
    )
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "serve.json")
    args = p.parse_args()
    hw = tuple(int(v) for v in args.image.lower().split("x"))
    assert len(hw) == 2

    from gendp_server.policy.testing import create_random_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="bench_serve_"))
    from gendp_server.fields import FieldsConfig
    from gendp_server.policy import preset_config

    fields = FieldsConfig(
        num_points=preset_config(args.preset).num_points, pixel_stride=args.pixel_stride
    )
    ckpt = create_random_checkpoint(
        tmp / "ckpt",
        preset=args.preset,
        image_size=hw,
        cameras=[f"camera_{i}" for i in range(4)],
        fields=fields,
    )
    from gendp_client.session import loopback, open_session
    from gendp_server.service.checkpoint_pipeline import CheckpointPipeline

    rows: list[dict] = []
    port = free_port()
    import torch

    torch.set_num_threads(args.torch_threads)
    server = start_server(
        ckpt, port, tmp / "server.log", max(args.robots), args.torch_threads, args.batch_window_s
    )
    pipe = CheckpointPipeline.load(ckpt)
    other = CheckpointPipeline.load(ckpt)
    other.fields.geometry_threads = args.compare_geometry_threads
    other_mode = f"in-process-{args.compare_geometry_threads}thr"
    load_before = os.getloadavg()
    try:
        with open_session(loopback(port)) as session:
            rows += bench_robots(
                pipe, other, other_mode, session, args.robots, args.steps, args.warmup, args.scene
            )
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)

    load_after = os.getloadavg()
    base = {r["robots"]: r for r in rows if r["mode"] == "in-process"}
    one = {r["mode"]: r["chunks_per_s"] for r in rows if r["robots"] == min(args.robots)}
    print(
        f"\nbench/serve.py: 4 cameras {hw[0]}x{hw[1]}, {args.scene} scene, preset {args.preset}, pixel stride "
        f"{args.pixel_stride}, torch threads {args.torch_threads}, {os.cpu_count()} CPUs, "
        f"{args.steps} rounds per row, load average {load_before[0]:.1f} before / "
        f"{load_after[0]:.1f} after"
    )
    print(f"{'mode':<17} {'robots':>6} {'n':>5} {'median':>8} {'p90':>8} {'p99':>8} "
          f"{'chunks/s':>9} {'x1 robot':>8} {'+median':>8} {'overhead':>8} {'batch':>6}  (ms)")  # fmt: skip
    for row in rows:
        extra = row["median_ms"] - base[row["robots"]]["median_ms"]
        row["added_median_ms"] = extra if row["mode"] == "zenoh" else 0.0
        row["chunks_per_s_over_fewest_robots"] = row["chunks_per_s"] / one[row["mode"]]
        print(
            f"{row['mode']:<17} {row['robots']:>6} {row['n']:>5} {row['median_ms']:>8.1f} "
            f"{row['p90_ms']:>8.1f} {row['p99_ms']:>8.1f} {row['chunks_per_s']:>9.2f} "
            f"{row['chunks_per_s_over_fewest_robots']:>8.2f} "
            f"{row['added_median_ms']:>8.1f} {row.get('overhead_median_ms', 0.0):>8.1f} "
            f"{row.get('mean_batch_size', row['robots']):>6.2f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "benchmark": "serve",
        "image_size": list(hw),
        "cameras": 4,
        "preset": args.preset,
        "scene": args.scene,
        "steps": args.steps,
        "torch_threads": args.torch_threads,
        "pixel_stride": args.pixel_stride,
        "geometry_threads": {
            "in-process": pipe.fields.geometry_threads,
            other_mode: other.fields.geometry_threads,
        },
        "batch_window_s": args.batch_window_s,
        "host": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "load_average_1m": {"before": load_before[0], "after": load_after[0]},
        "rows": rows,
        "target": "zenoh adds <= 5 ms median over in-process (1 robot); chunks/s with 4 robots "
        ">= 1.5x one robot",
        "columns": {
            "chunks_per_s_over_fewest_robots": "chunks/s / chunks/s of the same mode with the "
            "fewest robots (the x1 robot column)",
            "added_median_ms": "median zenoh latency - median in-process step (same robots)",
            "overhead_median_ms": "median of (latency - server fields - server policy) per chunk: "
            "encode, transfer, decode, checks, queueing, chunk back",
            "server_side_overhead_median_ms": "server receipt -> chunk ready, minus fields and "
            "policy (decode, checks, queue wait, history)",
            "client_and_wire_median_ms": "latency - server receipt-to-chunk (client encode, "
            "obs transfer, chunk publish, transfer, client decode and wake-up)",
        },
    }
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
