"""Replica take-over time: SIGKILL one of two ``gendp-server serve --replicas`` processes that
share four robots streaming 4 cameras of 96x128 at 10 Hz, and time, for every robot the
killed replica served, the kill to the first chunk from the survivor ("take-over") and the
kill to the robot's client seeing the liveliness DELETE ("detection"). The killed replica is
restarted (same id and port) and the robots are given back before the next kill; the victim
alternates between the replicas.

    .venv/bin/python bench/failover.py [--kills 20] [--out reports/bench/failover.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gendp_server.service.replicas import owner_of  # noqa: E402

from tests.conftest import free_port  # noqa: E402
from tests.e2e.server_fixture import ServerProcess, make_checkpoint  # noqa: E402
from tests.replicas.fleet import (  # noqa: E402
    REPLICA_IMAGE,
    StreamingRobot,
    replica_args,
    wait_for,
)

SERVERS = ("replica-a", "replica-b")
ROBOTS = tuple(f"robot-{i}" for i in range(4))


def owners_now(robots: list[StreamingRobot], window_s: float) -> dict[str, set[str]]:
    since = time.monotonic() - window_s
    return {r.robot_id: {a.server_id for a in r.arrivals(since)} for r in robots}


def summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1e3
    return {
        "n": int(a.size),
        "median_ms": float(np.median(a)),
        "p90_ms": float(np.percentile(a, 90)),
        "max_ms": float(a.max()),
        "mean_ms": float(a.mean()),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--out", type=Path, default=ROOT / "reports/bench/failover.json")
    args = p.parse_args()

    work = Path(tempfile.mkdtemp(prefix="gendp_failover_"))
    checkpoint = make_checkpoint(work / "ckpt", image_size=REPLICA_IMAGE)
    ports = {s: free_port() for s in SERVERS}
    expected = {r: owner_of(r, SERVERS, {}) for r in ROBOTS}
    restarts = {s: 0 for s in SERVERS}

    def make(sid: str) -> ServerProcess:
        others = [f"tcp/127.0.0.1:{ports[o]}" for o in SERVERS if o != sid]
        restarts[sid] += 1
        return ServerProcess(
            checkpoint,
            ports[sid],
            work / f"{sid}_{restarts[sid]}.log",
            server_id=sid,
            extra_args=replica_args(others),
        ).start()

    servers = {s: make(s) for s in SERVERS}
    for s in servers.values():
        s.wait_ready()
    endpoints = [s.endpoint for s in servers.values()]
    robots = [StreamingRobot(r, endpoints, rate_hz=args.rate_hz).start() for r in ROBOTS]
    by_id = {r.robot_id: r for r in robots}
    takeover: list[float] = []
    detection: list[float] = []
    per_kill: list[dict[str, object]] = []
    duplicates = 0
    try:
        for k in tqdm(range(args.kills), desc="kills"):
            settled = wait_for(
                lambda: owners_now(robots, 1.0) == {r: {expected[r]} for r in ROBOTS}, 30
            )
            if not settled:
                raise RuntimeError(
                    f"kill {k}: robots did not settle on their owners: {owners_now(robots, 1.0)}"
                )
            victim = SERVERS[k % 2]
            survivor = SERVERS[1 - k % 2]
            moved = [r for r in ROBOTS if expected[r] == victim]
            t_kill = time.monotonic()
            servers[victim].kill()
            ok = wait_for(
                lambda s=survivor, t=t_kill, m=moved: all(by_id[r].first_from(s, t) for r in m),
                10,
            )
            if not ok:
                raise RuntimeError(f"kill {k}: {victim}'s robots were not taken over in 10 s")
            row: dict[str, object] = {"kill": k, "victim": victim, "robots": {}}
            for r in moved:
                t_first = by_id[r].first_from(survivor, t_kill)
                t_down = by_id[r].server_down_at.get(victim, float("nan"))
                takeover.append(t_first - t_kill)  # type: ignore[operator]
                detection.append(t_down - t_kill)
                row["robots"][r] = {  # type: ignore[index]
                    "takeover_ms": round((t_first - t_kill) * 1e3, 1),  # type: ignore[operator]
                    "detection_ms": round((t_down - t_kill) * 1e3, 1),
                }
            per_kill.append(row)
            servers[victim] = make(victim)
            servers[victim].wait_ready()
        duplicates = sum(len(r.duplicates()) for r in robots)
        switches = sum(r.client.counters["server_switches"] for r in robots)
    finally:
        for r in robots:
            r.close()
        for s in servers.values():
            try:
                s.terminate(15)
            except Exception:
                s.kill()

    result = {
        "bench": "failover",
        "setup": {
            "replicas": len(SERVERS),
            "robots": len(ROBOTS),
            "cameras": 4,
            "image": list(REPLICA_IMAGE),
            "rate_hz": args.rate_hz,
            "kills": args.kills,
            "lease_ms": 1000,
            "host": platform.node(),
            "cpus": os.cpu_count(),
            "note": "kill = SIGKILL; take-over = kill to first chunk from the survivor",
        },
        "takeover": summary(takeover),
        "detection": summary(detection),
        "duplicated_chunks": duplicates,
        "server_switches_seen_by_clients": switches,
        "per_kill": per_kill,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"\n{'metric':<28}{'n':>5}{'median ms':>12}{'p90 ms':>10}{'max ms':>10}")
    for name in ("takeover", "detection"):
        s = result[name]
        print(
            f"{name:<28}{s['n']:>5}{s['median_ms']:>12.1f}{s['p90_ms']:>10.1f}{s['max_ms']:>10.1f}"
        )  # type: ignore[index]
    print(f"duplicated chunks: {duplicates}; switches seen by clients: {switches}")
    print(f"kills within 1 s: {sum(t < 1.0 for t in takeover)}/{len(takeover)} robot moves")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
