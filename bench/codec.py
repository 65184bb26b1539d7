"""Codec benchmark: encode + decode time and size of a 4-camera 640x480 Observation.

    .venv/bin/python bench/codec.py [--runs 30] [--cameras 4] [--height 480] [--width 640]

Prints a table (median and p90 over ``--runs``) and writes reports/bench/codec.json.
Images are textured (gradients, shapes, sensor noise) and depth is a plausible table
scene with holes, so the sizes mean something. A second table measures the episode
store: append time and bytes on disk per frame for each colour codec.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from gendp_protocols import Compression, Observation, decode, encode
from gendp_protocols.synthetic import synthetic_observation
from tqdm import tqdm

OPTIONS: dict[str, Compression] = {
    "raw": Compression(),
    "raw color + zstd depth": Compression(depth="zstd"),
    "jpeg90 + raw depth": Compression(color="jpeg"),
    "jpeg90 + zstd1 depth": Compression(color="jpeg", depth="zstd"),
    "jpeg90 + zstd3 depth": Compression(color="jpeg", depth="zstd", zstd_level=3),
    "jpeg90 + lz4 depth": Compression(color="jpeg", depth="lz4"),
    "jpeg75 + lz4 depth": Compression(color="jpeg", depth="lz4", jpeg_quality=75),
}


def stats(ms: list[float]) -> dict[str, float]:
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90))}


def bench_wire(obs: Observation, runs: int) -> dict[str, dict]:
    raw_size = len(encode(obs))
    out = {}
    for name, opts in tqdm(OPTIONS.items(), desc="wire codecs"):
        enc, dec = [], []
        for _ in range(runs):
            t0 = time.perf_counter()
            buf = encode(obs, opts)
            t1 = time.perf_counter()
            back = decode(buf, expect=Observation)
            t2 = time.perf_counter()
            enc.append(1e3 * (t1 - t0))
            dec.append(1e3 * (t2 - t1))
        err = float(
            np.mean([np.abs(a.color.astype(np.float32) - b.color).mean()
                     for a, b in zip(obs.cameras, back.cameras)])
        )  # fmt: skip
        out[name] = {
            "bytes": len(buf),
            "ratio": raw_size / len(buf),
            "encode": stats(enc),
            "decode": stats(dec),
            "color_mean_abs_error": err,
        }
    return out


def bench_store(frames: list[Observation]) -> dict[str, dict]:
    from gendp_protocols.episodes import EpisodeStore

    out = {}
    for codec in tqdm(("jpeg", "zstd"), desc="episode store"):
        tmp = Path(tempfile.mkdtemp(prefix="gendp-bench-"))
        try:
            store = EpisodeStore(tmp / "s.zarr", color_codec=codec)
            append, read = [], []
            with store.begin_episode({"task": "bench"}) as w:
                for obs in frames:
                    t0 = time.perf_counter()
                    w.append(obs, np.zeros(14, np.float32))
                    append.append(1e3 * (time.perf_counter() - t0))
            for t in range(len(frames)):
                t0 = time.perf_counter()
                store.read_observation(0, t)
                read.append(1e3 * (time.perf_counter() - t0))
            size = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
            out[codec] = {
                "bytes_per_frame": size / len(frames),
                "append": stats(append),
                "read_observation": stats(read),
            }
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--store-frames", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("reports/bench/codec.json"))
    args = ap.parse_args()

    obs = synthetic_observation(args.cameras, args.height, args.width, seed=0)
    wire = bench_wire(obs, args.runs)
    frames = [
        synthetic_observation(args.cameras, args.height, args.width, seq=i, seed=i)
        for i in range(args.store_frames)
    ]
    store = bench_store(frames)

    print(f"\n{args.cameras} cameras {args.width}x{args.height}, {args.runs} runs")
    print(
        f"{'option':24s} {'size MB':>8s} {'ratio':>6s} {'enc med':>8s} {'enc p90':>8s} "
        f"{'dec med':>8s} {'dec p90':>8s} {'col err':>7s}"
    )
    for name, r in wire.items():
        print(
            f"{name:24s} {r['bytes'] / 1e6:8.3f} {r['ratio']:6.1f} {r['encode']['median_ms']:8.2f} "
            f"{r['encode']['p90_ms']:8.2f} {r['decode']['median_ms']:8.2f} "
            f"{r['decode']['p90_ms']:8.2f} {r['color_mean_abs_error']:7.2f}"
        )
    print(f"\nepisode store, {args.store_frames} frames (ms per frame, all cameras)")
    print(f"{'colour':8s} {'MB/frame':>9s} {'append med':>10s} {'append p90':>10s} "
          f"{'read med':>9s} {'read p90':>9s}")  # fmt: skip
    for codec, r in store.items():
        print(
            f"{codec:8s} {r['bytes_per_frame'] / 1e6:9.3f} {r['append']['median_ms']:10.2f} "
            f"{r['append']['p90_ms']:10.2f} {r['read_observation']['median_ms']:9.2f} "
            f"{r['read_observation']['p90_ms']:9.2f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "observation": {"cameras": args.cameras, "height": args.height, "width": args.width},
        "runs": args.runs,
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "wire": wire,
        "episode_store": store,
    }
    args.out.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
