"""In-process frame -> chunk: the server's per-frame path, timed and profiled.

    .venv/bin/python bench/frame_path.py [--image 480x640 240x320] [--runs 30]
        [--preset tiny] [--torch-threads 1] [--profile docs/bench-report/fields-profile.txt]

One step is what ``bench/serve.py`` times in-process and the server's worker does per
frame: ``CheckpointPipeline.compute_frames`` (decoded observation -> fields) and
``predict`` (two-frame history -> action chunk), for one robot, 4 cameras, a random
checkpoint of ``--preset``. Per image size and scene (``--scene``, see
``serve.SCENES``) these configurations are timed alternately in the same loop over the
same frames (so all see the same machine load):

- ``default``: the shipped settings (gather-sum fusion, surface filter over strided
  subsets and back-projection on the coarsest pixel grid that holds enough points,
  ``FieldsConfig.surface_filter_oversample`` = 16);
- ``exact``: ``fusion="reference"`` and ``surface_filter_oversample=None`` (every point
  filtered, the previous outputs; the crop, voxel and surface-distance code is the new
  exact code);
- ``onnx``: the default with the server's ``policy_backend: onnx`` (the denoiser and the
  DP3 encoder in ONNX Runtime);
- ``previous``: the code before issue 17 (the exact outputs through the previous crop,
  np.unique voxels and the full projection for the surface filter; reference fusion),
  kept here as :class:`PreviousFields` so its cost is timed beside the others.

Reports median and p90 of wall time and of this process's CPU time per step (the CPU
time is what a loaded machine changes least), the mean per-stage timings the pipeline
reports, and the load average. ``--profile FILE`` also runs pyinstrument over ``--runs``
default steps per image size and writes its text tree. Writes reports/bench/frame_path.json.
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
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
ROOT = Path(__file__).resolve().parent.parent

from serve import SCENES, Frames  # noqa: E402


def voxel_downsample_unique(points: np.ndarray, voxel_size: float, origin: np.ndarray):
    """The voxel downsample before issue 17 (np.unique with return_index)."""
    if voxel_size <= 0 or len(points) == 0:
        return np.arange(len(points))
    q = np.floor((points - origin) / np.float32(voxel_size)).astype(np.int64)
    q -= q.min(axis=0)
    dims = q.max(axis=0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    _, first = np.unique(key, return_index=True)
    first.sort()
    return first


def previous_fields_class():
    from gendp_server.fields import FieldsPipeline, geometry
    from gendp_server.fields.fusion import fused_depth_difference, project_and_weigh

    class PreviousFields(FieldsPipeline):
        """FieldsPipeline with the scene_points of before issue 17 (no robot removal:
        the bench's config has none)."""

        def scene_points(self, obs, views, T_frame_world, needed=None):
            cfg = self.config
            clouds = []
            for v, cam in enumerate(obs.cameras):
                T_fc = T_frame_world @ cam.T_world_camera.astype(np.float64)
                H, W = cam.image_size
                rays, origin = self._rays.rays(cam.K, T_fc, H, W, cfg.pixel_stride)
                pts_v = geometry.backproject_and_crop(
                    views.depth[v], rays, origin, self._lo, self._hi, cfg.pixel_stride
                )
                clouds.append(pts_v.cpu().numpy())
            pts = np.concatenate(clouds)
            pts = pts[voxel_downsample_unique(pts, cfg.voxel_size_m, self._lo)]
            p = torch.from_numpy(pts).to(self.device)[None]
            proj = project_and_weigh(
                p, views.intrinsics[None], views.T_camera_frame[None], views.depth[None], cfg.mu_m
            )
            dist = fused_depth_difference(proj, cfg.mu_m)[0]
            keep = (dist.abs() <= cfg.surface_threshold_m) & (proj.n_valid[0] > 0)
            return pts[keep.cpu().numpy()]

    return PreviousFields


TARGETS_MS = {(480, 640): 60.0, (240, 320): 40.0}
"""Issue 17: in-process frame -> chunk, rgb + tiny, 4 cameras, 2 CPU cores (median)."""


def pipelines(hw: tuple[int, int], preset: str, tmp: Path):
    from gendp_server.fields import FieldsConfig, FieldsPipeline
    from gendp_server.policy import preset_config
    from gendp_server.policy.testing import create_random_checkpoint
    from gendp_server.service.checkpoint_pipeline import CheckpointPipeline

    fields = FieldsConfig(num_points=preset_config(preset).num_points)
    ckpt = create_random_checkpoint(
        tmp / f"ckpt_{hw[0]}x{hw[1]}",
        preset=preset,
        image_size=hw,
        cameras=[f"camera_{i}" for i in range(4)],
        fields=fields,
    )
    default = CheckpointPipeline.load(ckpt)
    exact_cfg = default.fields.config.model_copy(update={"surface_filter_oversample": None})
    exact = CheckpointPipeline(
        default.policy,
        FieldsPipeline(
            exact_cfg,
            default.policy.reference_descriptors(),
            backbone=default.fields.backbone,
            fusion="reference",
        ),
    )
    previous = CheckpointPipeline(
        default.policy,
        previous_fields_class()(
            exact_cfg,
            default.policy.reference_descriptors(),
            backbone=default.fields.backbone,
            fusion="reference",
        ),
    )
    onnx = CheckpointPipeline.load(ckpt, backend="onnx")  # policy_backend: onnx
    return {"default": default, "onnx": onnx, "exact": exact, "previous": previous}


class Stepper:
    """compute_frames + predict on a two-frame history, like the worker for one robot."""

    def __init__(self, pipe, frames: Frames) -> None:
        self.pipe = pipe
        self.frames = frames
        self.prev = pipe.compute_frames([frames.next()])[0]

    def step(self, obs) -> dict[str, float]:
        cur = self.pipe.compute_frames([obs])[0]
        self.pipe.predict([[self.prev, cur]])
        self.prev = cur
        return cur.timings


def stats(a: list[float]) -> dict[str, float]:
    return {
        "n": len(a),
        "median_ms": float(np.median(a)),
        "p90_ms": float(np.percentile(a, 90)),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--image", nargs="+", default=["480x640", "240x320"], help="HxW per camera")
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--preset", default="tiny")
    p.add_argument(
        "--scene", nargs="+", default=list(SCENES), choices=SCENES, help="see serve.SCENES"
    )
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--profile", type=Path, default=None, help="write a pyinstrument text tree")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "frame_path.json")
    args = p.parse_args()
    torch.set_num_threads(args.torch_threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_frame_path_"))
    load_before = os.getloadavg()
    rows = []
    profiles = []
    for spec, scene in [(i, s) for i in args.image for s in args.scene]:
        hw = tuple(int(v) for v in spec.lower().split("x"))
        pipes = pipelines(hw, args.preset, tmp)
        frames = Frames("bench", hw, seed=0, scene=scene)
        steppers = {k: Stepper(pl, frames) for k, pl in pipes.items()}
        probe = frames.next()
        same = np.array_equal(
            *(pipes[k].compute_frames([probe])[0].points for k in ("exact", "previous"))
        )
        print(f"{hw[0]}x{hw[1]} {scene}: exact and previous give the same points: {same}")
        wall: dict[str, list[float]] = {k: [] for k in pipes}
        cpu: dict[str, list[float]] = {k: [] for k in pipes}
        stages: dict[str, dict[str, list[float]]] = {k: {} for k in pipes}
        with torch.inference_mode():
            for i in range(args.warmup + args.runs):
                obs = frames.next()
                for k, s in steppers.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    timings = s.step(obs)
                    w, c = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
                    if i >= args.warmup:
                        wall[k].append(w)
                        cpu[k].append(c)
                        for name, v in timings.items():
                            stages[k].setdefault(name, []).append(v)
            if args.profile is not None:
                from pyinstrument import Profiler

                prof = Profiler(interval=0.0005)
                prof.start()
                for _ in range(args.runs):
                    steppers["default"].step(frames.next())
                prof.stop()
                profiles.append(
                    f"# {hw[0]}x{hw[1]} {scene} scene, {args.runs} default steps\n"
                    + prof.output_text(unicode=False, color=False)
                )
        for k in pipes:
            rows.append(
                {
                    "image_hw": list(hw),
                    "scene": scene,
                    "config": k,
                    "wall": stats(wall[k]),
                    "cpu": stats(cpu[k]),
                    "stages_mean_ms": {n: float(np.mean(v)) for n, v in stages[k].items()},
                    "target_median_ms": TARGETS_MS.get(hw),
                }
            )
    load_after = os.getloadavg()
    print(
        f"\nbench/frame_path.py: in-process frame -> chunk, 4 cameras, preset {args.preset}, "
        f"rgb backbone, torch threads {args.torch_threads}, {os.cpu_count()} CPUs, "
        f"{args.runs} runs per row, load average {load_before[0]:.1f} -> {load_after[0]:.1f}"
    )
    print(
        f"{'image':>8} {'scene':>8} {'config':>8} {'wall med':>9} {'wall p90':>9} {'cpu med':>8} "
        f"{'cpu p90':>8} {'geometry':>9} {'fps':>5} {'backbone':>9} {'fusion':>7} "
        f"{'target':>7} {'met':>4}  (ms)"
    )
    base = {}
    for r in rows:
        hw = "x".join(map(str, r["image_hw"]))
        st = r["stages_mean_ms"]
        t = r["target_median_ms"]
        met = "-" if t is None or r["config"] != "default" else "yes" if r["wall"]["median_ms"] <= t else "no"  # fmt: skip
        print(
            f"{hw:>8} {r['scene']:>8} {r['config']:>8} {r['wall']['median_ms']:>9.1f} {r['wall']['p90_ms']:>9.1f} "
            f"{r['cpu']['median_ms']:>8.1f} {r['cpu']['p90_ms']:>8.1f} {st['geometry']:>9.1f} "
            f"{st['fps']:>5.1f} {st['backbone']:>9.1f} {st['fusion']:>7.1f} "
            f"{t if t else '-':>7} {met:>4}"
        )
        base.setdefault(f"{hw} {r['scene']}", {})[r["config"]] = r["wall"]["median_ms"]
    for hw, b in base.items():
        print(
            f"{hw}: speedup of default (wall median): {b['previous'] / b['default']:.2f}x over "
            f"previous, {b['exact'] / b['default']:.2f}x over exact"
        )
    report = {
        "benchmark": "frame_path",
        "preset": args.preset,
        "torch_threads": args.torch_threads,
        "runs": args.runs,
        "host": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "load_average_before": list(load_before),
        "load_average_after": list(load_after),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    if args.profile is not None:
        args.profile.parent.mkdir(parents=True, exist_ok=True)
        args.profile.write_text("\n\n".join(profiles))
        print(f"wrote {args.profile}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
