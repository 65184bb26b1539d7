"""Backbone latency on one CPU thread: the learned student beside rgb and DINOv2-small.

    .venv/bin/python bench/learned_backbone.py [--model STUDENT_DIR] [--runs 30]
        [--dinov2-runs 30] [--out reports/bench/learned_backbone.json]

4 views per call at 320x240 and 640x480 (random uint8 images; latency does not depend on
the content), ``torch.set_num_threads(1)``, each row timed in one interleaved loop (every
run times every backbone once, so a busy machine slows all rows alike): median and p90
(ms) of ``backbone.extract``. Rows: ``rgb`` (the weight-free stand-in), ``learned`` (the
student of ``--model``, or random weights of the default architecture: latency depends only
on the architecture), ``learned-ort`` (the same student exported and run with ONNX
Runtime, one intra-op thread: what the server serves on the CPU, ``fields_backend: auto``;
its descriptors are checked against torch's first), ``dinov2-small`` (random weights of the
real ViT-S/14, GenDP's input: prescale 0.5 then 336x448). Targets (issue 24, both learned
rows): <= 15 ms at 320x240 and <= 40 ms at 640x480. Writes JSON (the load average is in it: on a loaded machine the figures are high).

``--allocator``: ``kept`` (the default) measures the process as the server runs it, with
:func:`gendp_server.memory.keep_freed_memory` in effect; ``default`` with glibc's own
settings; ``both`` runs the two as child processes taking turns (``--rounds`` each, the
runs split between the rounds) and reports both, so a change in the machine's speed falls
on the two alike. Each row also counts the minor page faults of a call (median): a count
the machine's load does not change.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TARGET_MS = {"320x240": 15.0, "640x480": 40.0}


def dinov2_small():
    from gendp_server.fields.backbones import Dinov2Backbone
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6)
    return Dinov2Backbone(Dinov2Model(cfg).eval(), "0" * 64, (336, 448), 0.5, "cpu", "float32")


def learned(model: str | None):
    from gendp_server.fields.backbones import LearnedBackbone
    from gendp_server.fields.descriptor_net import (
        DenseDescriptorNet,
        DescriptorNetMeta,
        DescriptorNetSpec,
    )

    if model:
        return LearnedBackbone.from_dir(model)
    spec = DescriptorNetSpec()
    meta = DescriptorNetMeta(spec, (240, 320), "random")
    return LearnedBackbone(DenseDescriptorNet(spec), meta, "0" * 64, Path("random"))


def learned_ort(student, directory: Path):
    """``student`` exported to ONNX Runtime (one thread), refused unless it matches torch."""
    from gendp_server.fields.learned_onnx import (
        LearnedOnnxBackbone,
        agrees,
        check_agreement,
        export_learned_onnx,
    )

    path = export_learned_onnx(student, directory / "descriptor.onnx")
    bb = LearnedOnnxBackbone(path, student.weights_sha256, threads=1)
    max_abs, min_cos = check_agreement(student, bb)
    print(f"learned-ort: max |diff| {max_abs:.1e} of the largest value, min cosine {min_cos:.6f}")
    if not agrees(max_abs, min_cos):
        raise SystemExit("learned-ort: ONNX Runtime's descriptors differ from torch's")
    return bb


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", help="a trained learned backbone directory")
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--dinov2-runs", type=int, default=30)
    ap.add_argument("--out", type=Path, default=Path("reports/bench/learned_backbone.json"))
    ap.add_argument("--allocator", choices=["kept", "default", "both"], default="kept")
    ap.add_argument("--rounds", type=int, default=3, help="with --allocator both")
    args = ap.parse_args(argv)
    if args.allocator == "both":
        return _both(args)
    from gendp_server.memory import ENV, keep_freed_memory

    if args.allocator == "default":
        os.environ[ENV] = "0"
    kept = keep_freed_memory()
    from gendp_server.fields.backbones import RgbBackbone

    torch.set_num_threads(1)
    student = learned(args.model)
    export_dir = tempfile.TemporaryDirectory()
    backbones = {
        "rgb": RgbBackbone(),
        "learned": student,
        "learned-ort": learned_ort(student, Path(export_dir.name)),
        "dinov2-small": dinov2_small(),
    }
    rng = np.random.default_rng(0)
    rows = []
    for H, W in ((240, 320), (480, 640)):
        images = torch.from_numpy(rng.integers(0, 256, (4, H, W, 3), dtype=np.uint8))
        times: dict[str, list[float]] = {k: [] for k in backbones}
        faults: dict[str, list[int]] = {k: [] for k in backbones}
        for bb in backbones.values():  # warm-up
            bb.extract(images)
        for i in range(args.runs):
            for name, bb in backbones.items():
                if name == "dinov2-small" and i >= args.dinov2_runs:
                    continue
                f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                t = time.perf_counter()
                bb.extract(images)
                times[name].append((time.perf_counter() - t) * 1e3)
                faults[name].append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
        size = f"{W}x{H}"
        for name, ts in times.items():
            bb = backbones[name]
            row = {
                "backbone": name,
                "size": size,
                "runs": len(ts),
                "median_ms": float(np.median(ts)),
                "p90_ms": float(np.percentile(ts, 90)),
                "feature_map": list(bb.extract(images[:1]).shape[1:]),
                "target_ms": TARGET_MS[size] if name.startswith("learned") else None,
                "allocator": "kept" if kept else "default",
                "times_ms": [float(t) for t in ts],
                "minor_faults": [int(f) for f in faults[name]],
                "minor_faults_median": float(np.median(faults[name])),
            }
            rows.append(row)
            _print_row(row, "")
    _write(args, rows, allocator="kept" if kept else "default")
    return 0


def _print_row(row: dict, label: str) -> None:
    print(
        f"{row['size']:>8} {row['backbone']:>13}{label}: median {row['median_ms']:8.2f} ms  p90 "
        f"{row['p90_ms']:8.2f} ms  ({row['runs']} runs, features {row['feature_map']}, "
        f"{row['minor_faults_median']:.0f} page faults a call)"
        + (f"  target <= {row['target_ms']:.0f} ms" if row["target_ms"] else "")
    )


def _write(args: argparse.Namespace, rows: list[dict], **extra: object) -> None:
    result = {
        "bench": "learned_backbone",
        "views": 4,
        "threads": 1,
        "learned_model": args.model or "random weights, default architecture",
        **extra,
        "load_average_1_5_15": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out} (load average {result['load_average_1_5_15']})")


def _both(args: argparse.Namespace) -> int:
    """The two allocator settings in child processes taking turns; rows pooled per setting."""
    runs = max(1, -(-args.runs // args.rounds))
    dinov2_runs = max(0, -(-args.dinov2_runs // args.rounds))
    pooled: dict[tuple[str, str, str], dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for mode in ("default", "kept"):
                out = Path(tmp) / f"{mode}_{r}.json"
                cmd = [sys.executable, __file__, "--allocator", mode, "--runs", str(runs),
                       "--dinov2-runs", str(dinov2_runs), "--out", str(out)]  # fmt: skip
                if args.model:
                    cmd += ["--model", args.model]
                print(f"round {r + 1}/{args.rounds}: allocator {mode}", flush=True)
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                child = json.loads(out.read_text())
                if child["allocator"] != mode:
                    raise SystemExit(f"allocator {mode}: the child ran with {child['allocator']}")
                for row in child["rows"]:
                    key = (row["size"], row["backbone"], mode)
                    if key in pooled:
                        pooled[key]["times_ms"] += row["times_ms"]
                        pooled[key]["minor_faults"] += row["minor_faults"]
                    else:
                        pooled[key] = dict(row)
    rows = []
    for (_size, _name, mode), row in pooled.items():
        ts = row["times_ms"]
        row.update(
            runs=len(ts), median_ms=float(np.median(ts)), p90_ms=float(np.percentile(ts, 90))
        )
        row["minor_faults_median"] = float(np.median(row["minor_faults"]))
        rows.append(row)
        _print_row(row, f" {mode:>8}")
    rows.sort(key=lambda r: (r["size"], r["backbone"], r["allocator"]))
    _write(args, rows, allocator="both, child processes taking turns", rounds=args.rounds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
