"""How fast gendp-view's viewer thread handles each message kind (decode + log to rerun).

A full observation is 4 x 640x480 RGBD; fields are K=4000 points x M=3 channels; chunks
are 16 x 14 joint_pos (kinematics) or 16 x 20 ee_pose. Logging goes to an .rrd file sink
(what `gendp-view --save` does). Prints median and p90 per kind, writes
reports/bench/viewer_throughput.json.

    .venv/bin/python bench/viewer_throughput.py [--runs 30]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from gendp_protocols.codec import COMPRESSED, decode, encode
from gendp_protocols.messages import ActionChunk, FieldsDebug
from gendp_protocols.synthetic import synthetic_observation
from gendp_view.sinks import Sink, open_recording
from gendp_view.view_logger import ViewLogger
from tqdm import tqdm


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=30)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    obs = synthetic_observation(n_cameras=4, height=480, width=640)
    fields = FieldsDebug(
        robot_id="r",
        obs_seq=0,
        capture_time_ns=obs.capture_time_ns,
        points=rng.uniform(-0.4, 0.4, (4000, 3)).astype(np.float32),
        semantic=rng.uniform(0, 1, (4000, 3)).astype(np.float32),
        channels=["a", "b", "c"],
    )

    def chunk(space: str, d: int) -> ActionChunk:
        return ActionChunk(
            robot_id="r",
            obs_seq=0,
            obs_capture_time_ns=obs.capture_time_ns,
            start_time_ns=obs.capture_time_ns,
            dt=0.1,
            action_space=space,
            actions=rng.uniform(-0.5, 0.5, (16, d)).astype(np.float32),
            timings={"policy": 1.0},
        )

    cases = {
        "obs 4x640x480 raw": (encode(obs), "obs", None),
        "obs 4x640x480 raw, --jpeg-quality 80": (encode(obs), "obs", 80),
        "obs 4x640x480 wire-compressed": (encode(obs, COMPRESSED), "obs", None),
        "fields K=4000 M=3": (encode(fields), "fields", None),
        "chunk joint_pos 16x14": (encode(chunk("joint_pos", 14)), "chunk", None),
        "chunk ee_pose 16x20": (encode(chunk("ee_pose", 20)), "chunk", None),
    }
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (payload, kind, jpeg) in cases.items():
            rec = open_recording(Sink("save", f"{tmp}/{kind}.rrd"), name)
            logger = ViewLogger(rec, jpeg_quality=jpeg)
            ms = []
            for i in tqdm(range(args.runs + 2), desc=name, leave=False):
                t0 = time.perf_counter()
                msg = decode(payload)
                if kind == "obs":
                    logger.log_observation(msg)
                elif kind == "fields":
                    logger.log_fields(msg)
                else:
                    logger.log_chunk(msg)
                if i >= 2:  # warm-up
                    ms.append((time.perf_counter() - t0) * 1e3)
            rec.flush()
            rec.disconnect()
            results[name] = {
                "median_ms": float(np.median(ms)),
                "p90_ms": float(np.percentile(ms, 90)),
                "payload_mb": len(payload) / 1e6,
                "runs": len(ms),
            }
    print(f"{'message':40s} {'payload MB':>10s} {'median ms':>10s} {'p90 ms':>8s}")
    for name, r in results.items():
        print(f"{name:40s} {r['payload_mb']:10.2f} {r['median_ms']:10.2f} {r['p90_ms']:8.2f}")
    out = Path("reports/bench/viewer_throughput.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
