"""PolicyClient round trip over loopback zenoh: observation out, ActionChunk back.

    .venv/bin/python bench/client_roundtrip.py [--runs 50] [--height 480] [--width 640]

A responder process (this script with ``--responder``) plays the server: it decodes each
4-camera observation and answers with a 16x14 chunk, so the time is wire + codec, no
policy. Measured for streaming (``publish`` -> ``on_chunk``) and request (``infer``),
with zenoh shared memory on and off. Prints a table (median, p90) and writes
reports/bench/client_roundtrip.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from gendp_client import PolicyClient, SessionConfig, loopback, open_session
from gendp_protocols import ActionChunk, Keys, Observation, ServerInfo, decode, encode
from gendp_protocols.synthetic import synthetic_observation
from tqdm import tqdm

ROBOT = "bench-robot"
SERVER = "bench-responder"


def session_config(port: int, listen: bool, shm: bool) -> SessionConfig:
    return loopback(port, listen).model_copy(update={"shared_memory": shm})


def responder(port: int, shm: bool) -> None:
    keys = Keys()
    info = ServerInfo(server_id=SERVER, state="ready", policy_name="echo")

    def chunk_for(payload: bytes) -> bytes:
        obs = decode(payload, expect=Observation)
        return encode(
            ActionChunk(
                robot_id=obs.robot_id,
                obs_seq=obs.seq,
                obs_capture_time_ns=obs.capture_time_ns,
                start_time_ns=obs.capture_time_ns,
                dt=0.1,
                actions=np.zeros((16, 14), np.float32),
                action_space="joint_pos",
                server_id=SERVER,
            )
        )

    with open_session(session_config(port, True, shm)) as s:
        pub = s.declare_publisher(
            keys.actions(ROBOT), congestion_control=zenoh.CongestionControl.BLOCK
        )
        keep = [  # dropping a declared entity undeclares it
            pub,
            s.declare_queryable(
                keys.server_info(SERVER), lambda q: q.reply(q.key_expr, encode(info))
            ),
            s.declare_subscriber(
                keys.obs(ROBOT), lambda smp: pub.put(chunk_for(smp.payload.to_bytes()))
            ),
            s.declare_queryable(
                keys.infer(ROBOT), lambda q: q.reply(q.key_expr, chunk_for(q.payload.to_bytes()))
            ),
            s.liveliness().declare_token(keys.alive_server(SERVER)),
        ]
        print("READY", flush=True)
        sys.stdin.read()  # until the parent closes our stdin
        for entity in reversed(keep):
            entity.undeclare()


def stats(ms: list[float]) -> dict[str, float]:
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90))}


def measure(port: int, shm: bool, obs_list: list[Observation], runs: int) -> dict[str, dict]:
    proc = subprocess.Popen(
        [sys.executable, __file__, "--responder", "--port", str(port), "--shm", str(int(shm))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "READY"
        arrived: dict[int, float] = {}
        got = threading.Condition()

        def on_chunk(c: ActionChunk) -> None:
            with got:
                arrived[c.obs_seq] = time.perf_counter()
                got.notify_all()

        with (
            open_session(session_config(port, False, shm)) as s,
            PolicyClient(s, ROBOT, on_chunk=on_chunk) as client,
        ):
            client.connect(10)
            stream, req = [], []
            for i in tqdm(range(runs + 5), desc=f"shm={'on' if shm else 'off'}", leave=False):
                obs = obs_list[i % len(obs_list)].model_copy(update={"seq": i})
                t0 = time.perf_counter()
                client.publish(obs)
                with got:
                    if not got.wait_for(lambda i=i: i in arrived, timeout=5):
                        raise TimeoutError(f"no chunk for seq {i}")
                t1 = arrived[i]
                t2 = time.perf_counter()
                client.infer(obs, timeout_s=5)
                t3 = time.perf_counter()
                if i >= 5:  # warm-up
                    stream.append(1e3 * (t1 - t0))
                    req.append(1e3 * (t3 - t2))
        return {"publish -> on_chunk": stats(stream), "infer": stats(req)}
    finally:
        proc.stdin.close()
        proc.wait(timeout=10)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--port", type=int, default=17461)
    ap.add_argument("--responder", action="store_true")
    ap.add_argument("--shm", type=int, default=1)
    args = ap.parse_args()
    if args.responder:
        responder(args.port, bool(args.shm))
        return
    obs_list = [
        synthetic_observation(4, args.height, args.width, seq=i, seed=i, robot_id=ROBOT)
        for i in range(3)
    ]
    size = len(encode(obs_list[0]))
    results = {}
    for n, shm in enumerate((True, False)):
        results[f"shm {'on' if shm else 'off'}"] = measure(args.port + n, shm, obs_list, args.runs)
    print(f"\n4 cameras {args.width}x{args.height} raw, {size / 1e6:.2f} MB, {args.runs} runs")
    print(f"{'setting':<10} {'path':<22} {'median ms':>10} {'p90 ms':>8}")
    for setting, paths in results.items():
        for path, st in paths.items():
            print(f"{setting:<10} {path:<22} {st['median_ms']:>10.2f} {st['p90_ms']:>8.2f}")
    out = Path("reports/bench/client_roundtrip.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "bytes": size,
                "runs": args.runs,
                "image": [args.height, args.width],
                "host": platform.node(),
                "results": results,
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
