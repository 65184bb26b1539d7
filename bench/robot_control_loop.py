"""Control-loop timing of the ALOHA bridge at 50 Hz on the fake Dynamixel bus.

Every tick does the execution's bus traffic (one sync read + one sync write per arm, two
arms) while two fake cameras capture at 30 fps. Prints median and p90 over runs of the
per-run start-jitter p50/p99, and writes reports/bench/robot_control_loop.json.

    .venv/bin/python bench/robot_control_loop.py --runs 5 --seconds 4
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
from gendp_robot.check import measure_control_loop
from gendp_robot.config import fake_config
from gendp_robot.hardware import fake_hardware
from tqdm import tqdm


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--out", type=Path, default=Path("reports/bench/robot_control_loop.json"))
    p.add_argument(
        "--latency-timer-ms",
        type=float,
        default=1.0,
        help="the fake U2D2's FTDI latency timer (1 = ALOHA's udev rule, 16 = Linux default)",
    )
    args = p.parse_args()
    cfg = fake_config(num_cameras=2, num_arms=2)
    hw = fake_hardware(cfg, bus={"latency_timer_ms": args.latency_timer_ms})
    cams, rig = hw.cameras(), hw.arms()
    cams.start()
    rig.connect(leaders=False)
    runs = []
    try:
        for _ in tqdm(range(args.runs), desc="runs"):
            runs.append(asdict(measure_control_loop(rig, args.rate, args.seconds)))
    finally:
        cams.stop()
        rig.close()
    keys = [
        "late_p50_ms",
        "late_p99_ms",
        "period_err_p50_ms",
        "period_err_p99_ms",
        "tick_p50_ms",
        "tick_p99_ms",
        "rate_hz",
    ]
    table = {
        k: (float(np.median([r[k] for r in runs])), float(np.percentile([r[k] for r in runs], 90)))
        for k in keys
    }
    print(
        f"{'metric':<20} {'median':>10} {'p90':>10}   ({args.runs} runs x {args.seconds} s at {args.rate} Hz)"
    )
    for k, (med, p90) in table.items():
        print(f"{k:<20} {med:10.3f} {p90:10.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {"config": vars(args) | {"out": str(args.out)}, "runs": runs, "summary": table},
            indent=2,
        )
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
