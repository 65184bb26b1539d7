"""Semantic-fields benchmark: per-stage latency for 4 x 640x480 RGBD frames.

    .venv/bin/python bench/fields.py [--device cpu|cuda] [--reps 20] [--reps-vit 4] [--reps-large 1]
        [--backbones rgb dinov2-small dinov2-large] [--points 1000 4000]

Per backbone and K: median and p90 (ms) of every pipeline stage (geometry = back-project
+ crop + voxel + surface filter; fps; backbone; fusion; semantic) and of
geometry + fps + fusion (the target: <= 40 ms for K = 4000 on 2 CPU cores). DINOv2 models
have random weights of the real size (ViT-S/14, ViT-L/14 at 336x448, fp16 on CUDA). In
the same run the per-view loop fusion of ``bench/naive_fusion.py`` is timed on the same
points and feature maps, and the speedup of the vectorized fusion is reported.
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
    project_and_weigh,
    sample_features,
)
from gendp_server.fields.synthetic import SyntheticScene  # noqa: E402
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


def time_fusion(
    pipe: FieldsPipeline, obs, out, feats: torch.Tensor, reps: int
) -> tuple[dict, dict, float]:
    """Vectorized vs naive fusion on the same points and feature maps; max |difference|.

    out: a FieldsOutput of ``obs`` (its points); feats: (V, C, h, w) of ``obs``'s images.
    """
    views = pipe._views(obs, np.eye(4))
    pts = torch.from_numpy(out.points).to(pipe.device)[None]
    cfg = pipe.config
    hw = tuple(views.depth.shape[-2:])

    def ours() -> torch.Tensor:
        proj = project_and_weigh(
            pts, views.intrinsics[None], views.T_camera_frame[None], views.depth[None], cfg.mu_m
        )
        f = sample_features(feats[None], proj.uv, hw, pipe.backbone.sampling_prescale, "gendp")
        r = fuse_descriptors(proj, f, "count")
        if pipe.device.type == "cuda":
            torch.cuda.synchronize()
        return r

    args = (
        out.points,
        views.intrinsics.cpu().numpy(),
        views.T_camera_frame.cpu().numpy(),
        views.depth.cpu().numpy(),
        feats.float().cpu().numpy(),
        cfg.mu_m,
        pipe.backbone.sampling_prescale,
    )
    t_ours, t_naive = [], []
    with torch.inference_mode():
        ref = ours()
        for _ in range(reps):
            t0 = time.perf_counter()
            ours()
            t_ours.append((time.perf_counter() - t0) * 1e3)
        naive = naive_fuse(*args)
        for _ in range(max(1, reps // 2)):
            t0 = time.perf_counter()
            naive_fuse(*args)
            t_naive.append((time.perf_counter() - t0) * 1e3)
    diff = float(np.abs(ref[0].float().cpu().numpy() - naive).max())
    return stats(t_ours), stats(t_naive), diff


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--reps-vit", type=int, default=4, help="repetitions for dinov2-small/base")
    ap.add_argument("--reps-large", type=int, default=1, help="repetitions for dinov2-large")
    ap.add_argument("--backbones", nargs="+", default=["rgb", "dinov2-small", "dinov2-large"])
    ap.add_argument("--points", type=int, nargs="+", default=[1000, 4000])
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
        with torch.inference_mode():
            feats = backbone.extract(torch.from_numpy(np.stack([c.color for c in obs.cameras])))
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
            fusion_ours, fusion_naive, diff = time_fusion(pipe, obs, out, feats, max(reps, 5))
            entry = {
                "backbone": name,
                "K": k,
                "stages": {s: stats(v) for s, v in per_stage.items()},
                "fusion_vectorized": fusion_ours,
                "fusion_naive_loop": fusion_naive,
                "fusion_speedup": fusion_naive["median_ms"] / fusion_ours["median_ms"],
                "fusion_max_abs_difference": diff,
            }
            results.append(entry)
            st = entry["stages"]
            rows.append(
                f"{name:<13} {k:>5} "
                + " ".join(f"{st[s]['median_ms']:>7.1f}/{st[s]['p90_ms']:<7.1f}" for s in STAGES)
                + f" {st['geometry+fps+fusion']['median_ms']:>7.1f}/{st['geometry+fps+fusion']['p90_ms']:<7.1f}"
                + f" {fusion_naive['median_ms']:>8.1f} {entry['fusion_speedup']:>6.1f}x"
            )
        del backbone
    header = (
        f"{'backbone':<13} {'K':>5} "
        + " ".join(f"{s:>15}" for s in STAGES)
        + f" {'geo+fps+fuse':>15} {'naive':>8} {'speedup':>7}"
    )
    print(
        f"\nfields, 4 x 640x480, device={args.device}, ms median/p90, torch threads "
        f"{torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f}"
    )
    print(header)
    print("\n".join(rows))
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
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
