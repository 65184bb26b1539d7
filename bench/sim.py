"""Simulation and rendering speed of the SAPIEN bridge on this machine.

Measures, for the insert_pencil scene with one vx300s arm:
- physics: one 25 Hz control step (10 substeps of 0.004 s, IK of an ee-pose action);
- render: one observation of 4 RGBD cameras (update_render, take_picture, colour +
  position readback, uint16 depth, Observation message) at 320x240 and 640x480;
- step+render: both, i.e. the rate of a demo collection or closed-loop episode.

Prints a table (median and p90 ms, steps per second at the median) and writes
reports/bench/sim.json.

    .venv/bin/python bench/sim.py [--repeats 30]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from gendp_sim.env import SimEnv

RESOLUTIONS = ((320, 240), (640, 480))


def _timed(fn, repeats: int) -> np.ndarray:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return np.asarray(out)


def measure(width: int, height: int, repeats: int) -> list[dict]:
    """Rows for one resolution: physics step, render, and both."""
    env = SimEnv("insert_pencil", width, height)
    env.reset(0)
    expert = env.task.expert()
    env.observe()  # shader compilation and first-frame allocation
    actions = iter([next(expert) for _ in range(2 * repeats)])

    def physics() -> None:
        env.step(next(actions))

    def both() -> None:
        env.step(next(actions))
        env.observe()

    rows = []
    for name, fn in (
        ("physics step", physics),
        ("render 4 cams", env.observe),
        ("step+render", both),
    ):
        ms = _timed(fn, repeats)
        rows.append(
            {
                "what": name,
                "resolution": f"{width}x{height}",
                "median_ms": float(np.median(ms)),
                "p90_ms": float(np.percentile(ms, 90)),
                "per_second": float(1e3 / np.median(ms)),
                "repeats": repeats,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--out", default="reports/bench/sim.json")
    args = parser.parse_args()
    rows = [r for w, h in RESOLUTIONS for r in measure(w, h, args.repeats)]
    print(f"{'what':<16}{'resolution':>12}{'median ms':>12}{'p90 ms':>10}{'per s':>9}")
    for r in rows:
        print(
            f"{r['what']:<16}{r['resolution']:>12}{r['median_ms']:>12.1f}"
            f"{r['p90_ms']:>10.1f}{r['per_second']:>9.1f}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "sim", "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
