"""Do the semantic fields tell parts apart? Measured from outside, on the simulator's labels.

    .venv/bin/python scripts/separation.py --task insert_pencil --split unseen --episodes 6 \\
        --backbone rgb --out reports/separation/insert_pencil-rgb
    ... --references docs/demo-report/insert_pencil/references   (references of a demo run)
    ... --config reports/demo/insert_pencil/train_config.yaml     (its fields settings)

For each episode seed of the split it renders the scene in SAPIEN at the given expert
steps (``--steps``, the scripted expert drives the scene between them), runs the
project's own fields pipeline (back-projection, crop, voxel, robot removal, surface
filter, FPS, backbone, D3Fields fusion, semantic fields) on colour + depth only, and
labels every scene point with the part it lies on from the simulator's part-label images
(``SimEnv.observe_labelled``; the pipeline never sees them): the point is projected into
every camera (the fusion's pixel rule) and takes the label of the view whose depth agrees
best, within ``--label-tol-m``; points no view agrees on are left out. Gripper model points
appended by the pipeline are left out (they are not on a rendered surface).

Per reference channel it reports the ROC AUC of the channel's value on its part's points
(a part name or an object name of ``gendp_sim.labels.part_table``) against every other
labelled point (0.5 = no information, 1 = perfect; the Mann-Whitney rank formula with
ties counted half), pooled over all frames and per frame (median, min), the channel's
standard deviation over all points, and its mean on each part. Without ``--references``
the references are made from the labels by the demo's rule
(:func:`gendp_sim.labels.reference_views`: the mean descriptor of up to 64 pixels spread
over the part's interior in every camera that sees it, in the first frames of train seeds
0-3); ``--picks deepest`` is the rule before it (in the first frame of train seed 0, the
pixel deepest inside the part's mask in every camera). Writes ``separation.json`` and
``SEPARATION.md`` to ``--out``.

It needs both the sim bridge and the server (torch), so it lives in ``scripts/``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def demo_fields_config():
    """The demo preset's fields settings (scripts/demo.py): K = 512, every 2nd pixel, the
    table dropped (z from 3 mm), the arm removed, 48 gripper points."""
    from gendp_server.fields.config import FieldsConfig

    return FieldsConfig(
        num_points=512,
        pixel_stride=2,
        workspace={"z": (0.003, 0.5)},
        remove_robot_radius_m=0.02,
        gripper_points_per_arm=48,
    )


def roc_auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counted half (Mann-Whitney U)."""
    n_pos, n_neg = len(positive), len(negative)
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    scores = np.concatenate([positive, negative]).astype(np.float64)
    _, inverse, counts = np.unique(scores, return_inverse=True, return_counts=True)
    # average rank (1-based) of each distinct value, then of each score
    ends = np.cumsum(counts)
    avg_rank = ends - (counts - 1) / 2.0
    ranks = avg_rank[inverse]
    u = ranks[:n_pos].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def make_label_references(args, backbone, channels: dict[str, str], out: Path):
    from gendp_server.fields.reference_maker import make_references
    from gendp_sim.labels import reference_views

    # the demo's rule, or (``--picks deepest``) the one before it: one pixel per camera
    rule = {} if args.picks == "demo" else {"seeds": (0,), "per_camera": 1}
    try:
        images, names, picks = reference_views(args.task, args.width, args.height, channels, **rule)
    except ValueError as e:
        raise SystemExit(f"separation: {e}") from None
    refs = make_references(
        backbone,
        images,
        picks,
        image_names=[f"train-{n}" for n in names],
        feature_sampling=args.fields_config.feature_sampling,
        backbone_model=args.model or args.backbone,
    )
    refs.save(out / "references")
    return refs


def summarize(
    channels: dict[str, str],
    table,
    per_frame: list[dict[str, Any]],
    sem_all: np.ndarray,
    lab_all: np.ndarray,
) -> dict[str, Any]:
    rows = {}
    for m, (name, part) in enumerate(channels.items()):
        ids = list(table.ids_of(part))
        pos = np.isin(lab_all, ids)
        aucs = [f["auc"][name] for f in per_frame if np.isfinite(f["auc"][name])]
        rows[name] = {
            "part": part,
            "auc": roc_auc(sem_all[pos, m], sem_all[~pos, m]),
            "auc_per_frame_median": float(np.median(aucs)) if aucs else float("nan"),
            "auc_per_frame_min": float(np.min(aucs)) if aucs else float("nan"),
            "std": float(sem_all[:, m].std()),
            "mean_on_part": float(sem_all[pos, m].mean()) if pos.any() else float("nan"),
            "mean_elsewhere": float(sem_all[~pos, m].mean()) if (~pos).any() else float("nan"),
            "n_part_points": int(pos.sum()),
            "mean_by_label": {
                table.names[k]: float(sem_all[lab_all == k, m].mean()) for k in np.unique(lab_all)
            },
        }
    return rows


def write_markdown(out: Path, result: dict[str, Any]) -> Path:
    lines = [
        f"# Semantic-field separation: {result['task']}, {result['split']} split, "
        f"backbone `{result['backbone']}`",
        "",
        f"`{result['command']}`",
        "",
        f"{result['n_episodes']} episodes (seeds {result['seeds'][0]}..{result['seeds'][-1]}) x "
        f"steps {result['steps']} = {result['n_frames']} frames, {result['image_size']} images, "
        f"K = {result['fields']['num_points']} (scene points only, "
        f"{result['n_labelled_points']} labelled, {result['n_unlabelled_points']} left out: no "
        f"view's depth within {result['label_tol_m']} m). References: {result['references']} "
        f"(descriptor space `{result['descriptor_space']}`). Ground truth: the simulator's "
        "part labels. Commit " + result["commit"] + ".",
        "",
        "| channel | its part | ROC AUC (pooled) | per-frame median / min | std | mean on part "
        "| mean elsewhere | part points |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in result["channels"].items():
        lines.append(
            f"| {name} | {r['part']} | {r['auc']:.3f} | {r['auc_per_frame_median']:.3f} / "
            f"{r['auc_per_frame_min']:.3f} | {r['std']:.3f} | {r['mean_on_part']:.3f} | "
            f"{r['mean_elsewhere']:.3f} | {r['n_part_points']} |"
        )
    labels = sorted({k for r in result["channels"].values() for k in r["mean_by_label"]})
    lines += [
        "",
        "Mean channel value by the label of the point:",
        "",
        "| channel | " + " | ".join(labels) + " |",
        "| --- | " + " | ".join("---" for _ in labels) + " |",
    ]
    for name, r in result["channels"].items():
        cells = [f"{r['mean_by_label'][k]:.3f}" if k in r["mean_by_label"] else "" for k in labels]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    counts = result["label_counts"]
    lines += ["", "Points per label: " + ", ".join(f"{k} {v}" for k, v in counts.items()), ""]
    path = out / "SEPARATION.md"
    path.write_text("\n".join(lines))
    return path


def git_commit() -> str:
    """The short commit of the checkout, with ``+dirty`` when the tree has changes."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return (head or "unknown") + ("+dirty" if dirty else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="insert_pencil", choices=["hang_mug", "insert_pencil"])
    ap.add_argument("--split", default="unseen")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument(
        "--steps", type=int, nargs="+", default=[0, 60, 120], help="expert steps to render"
    )
    ap.add_argument("--backbone", default="rgb", choices=["rgb", "dinov2", "onnx", "learned"])
    ap.add_argument(
        "--model", default="", help="hub id, local directory, .onnx path or learned backbone dir"
    )
    ap.add_argument("--config", help="fields settings (YAML/JSON, a 'fields' key or the config)")
    ap.add_argument("--references", help="reference directory (default: picked from labels)")
    ap.add_argument(
        "--picks",
        choices=["demo", "deepest"],
        default="demo",
        help="without --references: the demo's label picks (the part's interior in 4 train "
        "scenes) or the earlier rule (the deepest pixel per camera of train seed 0)",
    )
    ap.add_argument(
        "--channel",
        action="append",
        metavar="NAME=PART",
        help="reference channel and the part or object it should find (default: the demo's)",
    )
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--label-tol-m", type=float, default=0.01)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)

    import torch
    from gendp_server.fields.backbones import load_backbone
    from gendp_server.fields.calibration import point_labels
    from gendp_server.fields.cli import load_config
    from gendp_server.fields.config import BackboneConfig
    from gendp_server.fields.pipeline import FieldsPipeline
    from gendp_server.fields.references import ReferenceDescriptors
    from gendp_sim.env import SimEnv
    from gendp_sim.labelled_frames import labelled_expert_frames
    from gendp_sim.labels import part_table
    from gendp_sim.tasks.base import split_name

    torch.set_num_threads(1)
    t_start = time.monotonic()
    cfg = load_config(args.config) if args.config else demo_fields_config()
    bb = BackboneConfig(kind=args.backbone, model=args.model)
    cfg = cfg.model_copy(update={"backbone": bb})
    args.fields_config = cfg
    backbone = load_backbone(bb)
    table = part_table(args.task)
    from gendp_sim.tasks import TASKS

    channels = dict(TASKS[args.task].reference_channels)
    if args.channel:
        channels = dict(c.split("=", 1) for c in args.channel)
    for part in channels.values():
        table.ids_of(part)  # a KeyError names the task's parts
    args.out.mkdir(parents=True, exist_ok=True)
    if args.references:
        refs = ReferenceDescriptors.load(args.references)
        missing = [n for n in channels if n not in refs.names]
        if missing:
            raise SystemExit(f"separation: references {args.references} lack {missing}")
        ref_note = f"`{args.references}`"
    else:
        refs = make_label_references(args, backbone, channels, args.out)
        ref_note = (
            "picked from the labels by the demo's rule (the part's interior in the first "
            "frames of train seeds 0-3)"
            if args.picks == "demo"
            else "picked from the labels of train seed 0 (one pixel per camera)"
        )
    pipe = FieldsPipeline(cfg, refs, backbone=backbone)  # refuses references of another space
    order = [refs.names.index(n) for n in channels]

    env = SimEnv(args.task, args.width, args.height)
    split = split_name(args.split)
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    per_frame, sems, labs = [], [], []
    n_unlabelled = 0
    for seed in seeds:
        for step, obs, labels in labelled_expert_frames(env, seed, split, args.steps):
            out = pipe.compute([obs])[0]
            n = out.n_scene_points
            lab = point_labels(
                out.points[:n].astype(np.float64), obs.cameras, labels, args.label_tol_m
            )
            sem = out.semantic[:n][:, order]
            keep = lab >= 0
            n_unlabelled += int((~keep).sum())
            sem, lab = sem[keep], lab[keep]
            aucs = {}
            for m, (name, part) in enumerate(channels.items()):
                pos = np.isin(lab, list(table.ids_of(part)))
                aucs[name] = roc_auc(sem[pos, m], sem[~pos, m])
            per_frame.append({"seed": seed, "step": step, "n_points": int(len(lab)), "auc": aucs})
            sems.append(sem)
            labs.append(lab)
            print(json.dumps(per_frame[-1]), flush=True)
    sem_all, lab_all = np.concatenate(sems), np.concatenate(labs)
    commit = git_commit()
    result = {
        "task": args.task,
        "split": split,
        "backbone": args.backbone + (f" ({args.model})" if args.model else ""),
        "descriptor_space": backbone.descriptor_space,
        "command": " ".join(["scripts/separation.py", *(argv or sys.argv[1:])]),
        "commit": commit,
        "seeds": seeds,
        "steps": sorted(args.steps),
        "n_episodes": len(seeds),
        "n_frames": len(per_frame),
        "image_size": f"{args.width}x{args.height}",
        "fields": cfg.model_dump(mode="json"),
        "references": ref_note,
        "label_tol_m": args.label_tol_m,
        "label_table": table.to_dict(),
        "n_labelled_points": int(len(lab_all)),
        "n_unlabelled_points": n_unlabelled,
        "label_counts": {
            table.names[k]: int(c) for k, c in zip(*np.unique(lab_all, return_counts=True))
        },
        "channels": summarize(channels, table, per_frame, sem_all, lab_all),
        "per_frame": per_frame,
        "seconds": round(time.monotonic() - t_start, 1),
    }
    (args.out / "separation.json").write_text(json.dumps(result, indent=2))
    md = write_markdown(args.out, result)
    for name, r in result["channels"].items():
        print(f"{name:>12} ({r['part']}): AUC {r['auc']:.3f}  std {r['std']:.3f}")
    print(f"wrote {md} and separation.json in {result['seconds']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
