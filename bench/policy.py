"""Policy speed: training steps per second and inference latency per action chunk.

    .venv/bin/python bench/policy.py [--device cpu|cuda] [--presets tiny small gendp]
        [--steps 8 16] [--runs N] [--compile] [--threads N]

``--backends torch onnx`` also times the ONNX Runtime backend (CPU). Inference = encoder on (1, obs_horizon, K, 3+2) + N DDIM denoiser steps + unnormalize,
batch 1, as the server runs it. Training = one AdamW step (forward, backward, EMA-free)
on a batch of random windows. On CUDA ``--compile`` wraps the denoiser in
``torch.compile(mode="reduce-overhead")`` (CUDA graphs). Prints a table (median, p90 in
ms) and writes reports/bench/policy.json (policy_cuda.json for CUDA).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from gendp_server.policy import DiffusionPolicy, preset_config
from gendp_server.policy.onnx_runtime import export_onnx, use_onnx
from tqdm import tqdm

NUM_FIELDS = 2
TRAIN_BATCH = {
    "cpu": {"tiny": 16, "small": 32, "gendp": 8},
    "cuda": {"tiny": 64, "small": 64, "gendp": 64},
}
RUNS = {
    "cpu": {"tiny": 40, "small": 25, "gendp": 4},
    "cuda": {"tiny": 100, "small": 100, "gendp": 50},
}
TRAIN_STEPS = {
    "cpu": {"tiny": 20, "small": 10, "gendp": 3},
    "cuda": {"tiny": 50, "small": 50, "gendp": 20},
}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "n": len(a)}


def bench_inference(
    preset: str, steps: int, runs: int, device: torch.device, compile_: bool, backend: str
) -> dict[str, object]:
    cfg = preset_config(preset, num_fields=NUM_FIELDS, action_space="joint_pos", action_dim=14)
    model = DiffusionPolicy(cfg).to(device).eval()
    model.set_num_inference_steps(steps)
    params_m = sum(p.numel() for p in model.parameters()) / 1e6
    if backend == "onnx":
        onnx_dir = Path(tempfile.mkdtemp(prefix=f"bench_onnx_{preset}_"))
        export_onnx(model, onnx_dir, model_sha256="bench")
        use_onnx(model, onnx_dir, threads=torch.get_num_threads())
    if compile_:
        model.denoiser = torch.compile(model.denoiser, mode="reduce-overhead", fullgraph=True)
    x = torch.rand(1, cfg.obs_horizon, cfg.num_points, cfg.in_channels, device=device) * 0.3
    gen = torch.Generator(device=device).manual_seed(0)
    with torch.inference_mode():
        for _ in range(3 if compile_ else 1):  # warm-up (and compile)
            model.predict_actions(x, gen)
        _sync(device)
        total, enc = [], []
        for _ in tqdm(range(runs), desc=f"infer {preset} x{steps}", leave=False):
            t0 = time.perf_counter()
            cond = model.encode(x)
            _sync(device)
            t1 = time.perf_counter()
            model.normalizer.unnormalize(model.sample(cond, gen)).cpu()
            _sync(device)
            t2 = time.perf_counter()
            total.append((t2 - t0) * 1e3)
            enc.append((t1 - t0) * 1e3)
    return {
        "preset": preset,
        "backend": backend,
        "ddim_steps": steps,
        "num_points": cfg.num_points,
        "params_m": params_m,
        "chunk": _stats(total),
        "encoder": _stats(enc),
    }


def bench_training(preset: str, batch: int, steps: int, device: torch.device) -> dict[str, object]:
    cfg = preset_config(preset, num_fields=NUM_FIELDS, action_space="joint_pos", action_dim=14)
    model = DiffusionPolicy(cfg).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, foreach=True)
    pts = torch.rand(batch, cfg.obs_horizon, cfg.num_points, cfg.in_channels, device=device) * 0.3
    act = torch.rand(batch, cfg.horizon, cfg.action_dim, device=device) * 2 - 1
    amp = (
        torch.autocast("cuda", dtype=torch.bfloat16)
        if device.type == "cuda"
        else torch.autocast("cpu", enabled=False)
    )
    times = []
    for i in tqdm(range(steps + 1), desc=f"train {preset} b{batch}", leave=False):
        t0 = time.perf_counter()
        with amp:
            loss = model.compute_loss(pts, act)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        if i:  # first step allocates
            times.append((time.perf_counter() - t0) * 1e3)
    s = _stats(times)
    return {"preset": preset, "batch": batch, "step": s, "steps_per_s": 1e3 / s["median_ms"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--presets", nargs="+", default=["tiny", "small", "gendp"])
    ap.add_argument("--steps", nargs="+", type=int, default=[8, 16], help="DDIM steps")
    ap.add_argument("--runs", type=int, default=None, help="inference runs (default per preset)")
    ap.add_argument("--train-steps", type=int, default=None)
    ap.add_argument("--no-train", action="store_true")
    ap.add_argument("--compile", action="store_true", help="torch.compile the denoiser (CUDA)")
    ap.add_argument(
        "--backends", nargs="+", default=["torch"], help="torch and/or onnx (CPU) for inference"
    )
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    device = torch.device(args.device)
    kind = device.type
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    infer, train = [], []
    for preset in args.presets:
        for backend in args.backends:
            for steps in args.steps:
                runs = args.runs or RUNS[kind][preset]
                infer.append(bench_inference(preset, steps, runs, device, args.compile, backend))
        if not args.no_train:
            n = args.train_steps or TRAIN_STEPS[kind][preset]
            train.append(bench_training(preset, TRAIN_BATCH[kind][preset], n, device))

    name = torch.cuda.get_device_name(device) if kind == "cuda" else platform.processor() or "cpu"
    print(
        f"\npolicy inference per chunk (batch 1, encoder + DDIM steps) on {name}, "
        f"{torch.get_num_threads()} threads, load {os.getloadavg()[0]:.1f}"
    )
    print(
        f"{'preset':8s} {'backend':7s} {'params':>8s} {'K':>5s} {'steps':>5s} {'median ms':>10s} {'p90 ms':>8s} {'encoder ms':>10s}"
    )
    for r in infer:
        print(
            f"{r['preset']:8s} {r['backend']:7s} {r['params_m']:7.1f}M {r['num_points']:5d} {r['ddim_steps']:5d} "
            f"{r['chunk']['median_ms']:10.1f} {r['chunk']['p90_ms']:8.1f} {r['encoder']['median_ms']:10.1f}"
        )
    if train:
        print("\ntraining step (AdamW, forward + backward)")
        print(f"{'preset':8s} {'batch':>5s} {'median ms':>10s} {'p90 ms':>8s} {'steps/s':>8s}")
        for r in train:
            print(
                f"{r['preset']:8s} {r['batch']:5d} {r['step']['median_ms']:10.1f} "
                f"{r['step']['p90_ms']:8.1f} {r['steps_per_s']:8.2f}"
            )
    out = args.out or Path("reports/bench") / (
        "policy.json" if kind == "cpu" else f"policy_{kind}.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "device": name,
                "threads": torch.get_num_threads(),
                "load_avg": os.getloadavg()[0],
                "compile": args.compile,
                "torch": torch.__version__,
                "inference": infer,
                "training": train,
            },
            indent=2,
        )
    )
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
