"""Semantic-fields benchmark: per-stage latency for 4 x 640x480 RGBD frames.

    .venv/bin/python bench/fields.py [--device cpu|cuda] [--reps 20] [--reps-vit 4] [--reps-large 1]
        [--backbones rgb dinov2-small dinov2-large] [--points 1000 4000]
        [--feature-dim 3 384 1024] [--fusion-runs 30] [--fusion-points 4000]

Per backbone and K: median and p90 (ms) of every pipeline stage (geometry = back-project
+ crop + voxel + surface filter; fps; backbone; fusion; semantic) and of
geometry + fps + fusion (the target: <= 40 ms for K = 4000 on 2 CPU cores). DINOv2 models
have random weights of the real size (ViT-S/14, ViT-L/14 at 336x448, fp16 on CUDA).

Fusion table, per feature dim C (3: rgb maps at 640x480; 384, 1024: random 24x32 maps,
GenDP's ViT patch grid), V = 4 and K = 4000 scene points: the reference fusion
(``sample_features`` + ``fuse_descriptors``), the default gather-sum (``fuse_features``)
and the numpy per-view loop of ``bench/naive_fusion.py``, each timed ``--fusion-runs``
times in one interleaved loop on the same inputs; speedup = reference median / gather
median; targets (issue 17): C = 384 <= 8 ms, C = 1024 <= 15 ms median on 2 CPU cores.
Writes reports/bench/fields.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gendp_protocols.synthetic import SyntheticScene  # noqa: E402
from gendp_server.fields import (  # noqa: E402
    Dinov2Backbone,
    FieldsConfig,
    FieldsPipeline,
    ReferenceDescriptors,
    RgbBackbone,
)
from gendp_server.fields.backbones import BackboneConfig, sha256_state_dict  # noqa: E402
from gendp_server.fields.fusion import (  # noqa: E402
    fuse_descriptors,
    fuse_features,
    project_and_weigh,
    sample_features,
)
from naive_fusion import naive_fuse  # noqa: E402

VIT_SIZES = {  # hidden, layers, heads (facebook/dinov2-*)
    "dinov2-small": (384, 12, 6),
    "dinov2-base": (768, 12, 12),
    "dinov2-large": (1024, 24, 16),
}
STAGES = ("geometry", "fps", "backbone", "fusion", "semantic", "total")


def stats(ms: list[float]) -> dict[str, float]:
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)), "n": len(ms)}


def random_dinov2(name: str, device: str) -> Dinov2Backbone:
    from transformers import Dinov2Config, Dinov2Model

    hidden, layers, heads = VIT_SIZES[name]
    cfg = Dinov2Config(
        hidden_size=hidden,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        intermediate_size=4 * hidden,
        patch_size=14,
        image_size=518,
    )
    torch.manual_seed(0)
    model = Dinov2Model(cfg).eval()
    return Dinov2Backbone(model, sha256_state_dict(model), (336, 448), 0.5, device, name=name)


def make_pipeline(name: str, k: int, device: str, backbone) -> FieldsPipeline:
    if name == "rgb":
        bcfg = BackboneConfig()
    else:
        bcfg = BackboneConfig(kind="dinov2", model=f"facebook/{name}")
    cfg = FieldsConfig(backbone=bcfg, num_points=k)
    rng = np.random.default_rng(0)
    refs = ReferenceDescriptors(
        ["a", "b", "c"],
        rng.uniform(0, 1, (3, backbone.feature_dim)),
        backbone.descriptor_space,
    )
    return FieldsPipeline(cfg, refs, device=device, backbone=backbone)


FUSION_TARGETS_MS = {384: 8.0, 1024: 15.0}
"""Issue 17's fusion targets on 2 CPU cores (V = 4, K = 4000): median ms per feature dim."""


def fusion_inputs(obs, points: np.ndarray, C: int, device: str):
    """Views of ``obs``, the (1, K, 3) points and (1, V, C, h, w) feature maps of dim ``C``.

    C = 3: the rgb backbone's full-resolution colour maps (prescale 1). Otherwise random
    24x32 maps, GenDP's ViT-L/14 patch grid at 336x448 (prescale 0.5), in the
    channels-last memory the ViT produces.
    """
    pipe = FieldsPipeline(FieldsConfig(), backbone=RgbBackbone(device), device=device)
    views = pipe._views(obs, np.eye(4))
    pts = torch.from_numpy(points).to(pipe.device)[None]
    V = views.depth.shape[0]
    if C == 3:
        images = torch.from_numpy(views.images)
        return views, pts, pipe.backbone.extract(images)[None], 1.0
    gen = torch.Generator().manual_seed(C)
    feats = torch.randn(V, 24, 32, C, generator=gen).permute(0, 3, 1, 2).to(pipe.device)
    return views, pts, feats[None], 0.5


def time_fusion_dims(obs, points: np.ndarray, dims: list[int], runs: int, device: str) -> list:
    """Reference (sample every view + sum), gather-sum and the numpy per-view loop, per C.

    The three are timed in the same loop (one run of each per iteration, so they see the
    same machine load), over ``runs`` iterations, on the same points and feature maps;
    each includes the projection (``project_and_weigh``), like GenDP's ``Fusion.eval``.
    """
    return [time_fusion(obs, points, C, runs, device) for C in dims]


def time_fusion(obs, points: np.ndarray, C: int, runs: int, device: str) -> dict:
    mu = FieldsConfig().mu_m
    views, pts, feats, prescale = fusion_inputs(obs, points, C, device)
    hw = tuple(views.depth.shape[-2:])
    sync = torch.cuda.synchronize if device.startswith("cuda") else lambda: None

    def project():
        return project_and_weigh(
            pts, views.intrinsics[None], views.T_camera_frame[None], views.depth[None], mu
        )

    def reference() -> torch.Tensor:
        proj = project()
        r = fuse_descriptors(proj, sample_features(feats, proj.uv, hw, prescale, "gendp"))
        sync()
        return r

    def gather() -> torch.Tensor:
        r = fuse_features(project(), feats, hw, prescale, "gendp")
        sync()
        return r

    naive_args = (
        points,
        views.intrinsics.cpu().numpy(),
        views.T_camera_frame.cpu().numpy(),
        views.depth.cpu().numpy(),
        feats[0].float().cpu().numpy(),
        mu,
        prescale,
    )
    fns = {"reference": reference, "gather": gather, "naive": lambda: naive_fuse(*naive_args)}
    times: dict[str, list[float]] = {k: [] for k in fns}
    with torch.inference_mode():
        outs = {k: f() for k, f in fns.items()}  # warm-up
        for _ in tqdm(range(runs), desc=f"fusion C={C}", leave=False):
            for k, f in fns.items():
                t0 = time.perf_counter()
                f()
                times[k].append((time.perf_counter() - t0) * 1e3)
    ref = outs["reference"][0].float().cpu().numpy()
    st = {k: stats(v) for k, v in times.items()}
    target = FUSION_TARGETS_MS.get(C)
    return {
        "feature_dim": C,
        "feature_hw": list(feats.shape[-2:]),
        "K": int(points.shape[0]),
        "views": int(feats.shape[1]),
        "runs": runs,
        "fusion_reference": st["reference"],
        "fusion_gather": st["gather"],
        "fusion_naive_loop": st["naive"],
        "speedup_gather_over_reference": st["reference"]["median_ms"] / st["gather"]["median_ms"],
        "max_abs_difference_gather": float(np.abs(outs["gather"][0].cpu().numpy() - ref).max()),
        "max_abs_difference_naive": float(np.abs(outs["naive"] - ref).max()),
        "target_median_ms": target,
        "target_met": None if target is None else st["gather"]["median_ms"] <= target,
    }


def fusion_table(rows: list[dict]) -> str:
    lines = [
        f"{'C':>5} {'h x w':>9} {'reference':>15} {'gather':>15} {'naive loop':>15} "
        f"{'speedup':>8} {'max|diff|':>9} {'target':>7} {'met':>4}"
    ]
    for r in rows:
        t = r["target_median_ms"]
        lines.append(
            f"{r['feature_dim']:>5} {'x'.join(map(str, r['feature_hw'])):>9} "
            + " ".join(
                f"{r[k]['median_ms']:>7.1f}/{r[k]['p90_ms']:<7.1f}"
                for k in ("fusion_reference", "fusion_gather", "fusion_naive_loop")
            )
            + f" {r['speedup_gather_over_reference']:>7.1f}x"
            + f" {r['max_abs_difference_gather']:>9.1e}"
            + (
                f" {t:>7.0f} {'yes' if r['target_met'] else 'no':>4}"
                if t
                else f" {'-':>7} {'-':>4}"
            )
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--reps-vit", type=int, default=4, help="repetitions for dinov2-small/base")
    ap.add_argument("--reps-large", type=int, default=1, help="repetitions for dinov2-large")
    ap.add_argument(
        "--backbones",
        nargs="*",
        default=["rgb", "dinov2-small", "dinov2-large"],
        help="pipelines whose stages are timed (none: only the fusion table)",
    )
    ap.add_argument("--points", type=int, nargs="+", default=[1000, 4000])
    ap.add_argument(
        "--feature-dim",
        type=int,
        nargs="*",
        default=[3, 384, 1024],
        help="fusion table: descriptor sizes (3 = rgb at full resolution, else 24x32 maps)",
    )
    ap.add_argument("--fusion-runs", type=int, default=30, help="runs per fusion row (>= 30)")
    ap.add_argument("--fusion-points", type=int, default=4000, help="K of the fusion table")
    ap.add_argument("--out", default="reports/bench/fields.json")
    ap.add_argument(
        "--threads", type=int, default=0, help="torch intra-op threads (0 = torch default)"
    )
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    obs = SyntheticScene().observation()  # 4 x 640x480, depth uint16 mm
    results = []
    rows = []
    for name in args.backbones:
        backbone = RgbBackbone(args.device) if name == "rgb" else random_dinov2(name, args.device)
        reps = args.reps if name == "rgb" else args.reps_large if "large" in name else args.reps_vit
        for k in args.points:
            pipe = make_pipeline(name, k, args.device, backbone)
            if "large" not in name or args.device != "cpu":
                pipe.compute([obs])  # warm-up (ray cache, allocator, threads)
            per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
            per_stage["geometry+fps+fusion"] = []
            for _ in tqdm(range(reps), desc=f"{name} K={k}", leave=False):
                out = pipe.compute([obs])[0]
                t = out.timings
                for s in STAGES:
                    per_stage[s].append(t[s])
                per_stage["geometry+fps+fusion"].append(t["geometry"] + t["fps"] + t["fusion"])
            entry = {
                "backbone": name,
                "K": k,
                "fusion": pipe.fusion,
                "stages": {s: stats(v) for s, v in per_stage.items()},
            }
            results.append(entry)
            st = entry["stages"]
            rows.append(
                f"{name:<13} {k:>5} "
                + " ".join(f"{st[s]['median_ms']:>7.1f}/{st[s]['p90_ms']:<7.1f}" for s in STAGES)
                + f" {st['geometry+fps+fusion']['median_ms']:>7.1f}/{st['geometry+fps+fusion']['p90_ms']:<7.1f}"
            )
        del backbone
    fusion_rows = []
    if args.feature_dim:
        with torch.inference_mode():
            pts = FieldsPipeline(FieldsConfig(num_points=args.fusion_points), device=args.device)
            points = pts.compute([obs])[0].points
        fusion_rows = time_fusion_dims(obs, points, args.feature_dim, args.fusion_runs, args.device)
    header = (
        f"{'backbone':<13} {'K':>5} "
        + " ".join(f"{s:>15}" for s in STAGES)
        + f" {'geo+fps+fuse':>15}"
    )
    print(
        f"\nfields, 4 x 640x480, device={args.device}, ms median/p90, torch threads "
        f"{torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f}"
    )
    if rows:
        print(header)
        print("\n".join(rows))
    if fusion_rows:
        print(
            f"\nfusion (project + fuse), V = 4, K = {args.fusion_points}, "
            f"{args.fusion_runs} runs of each in one loop, ms median/p90; speedup = reference "
            "median / gather median; max|diff| = gather vs reference"
        )
        print(fusion_table(fusion_rows))
    report = {
        "benchmark": "fields",
        "device": args.device,
        "cuda_device": torch.cuda.get_device_name() if args.device.startswith("cuda") else None,
        "host": platform.node(),
        "cpu_threads": torch.get_num_threads(),
        "load_average": list(os.getloadavg()),
        "cameras": len(obs.cameras),
        "image_hw": list(obs.cameras[0].image_size),
        "results": results,
        "fusion_by_feature_dim": fusion_rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
