"""What the semantic fields buy (issue 24 item 6, GenDP's Table 2, our version).

    .venv/bin/python scripts/ablation.py --task insert_pencil --steps 1057 \\
        --variants xyz rgb learned --out reports/ablation/insert_pencil

On one `make demo` run's demonstrations (``--demo``, default ``reports/demo/TASK``: its
``demos.zarr``, ``train_config.yaml``, ``reference_picks.json`` and learned backbone), it
trains one policy per variant with the same preset, the same demonstrations, the same seed
and the same number of optimizer steps (``--steps``, no time cap), and evaluates each on
the seen and unseen splits (``gendp-sim eval``, synchronous, seeds 1000 on, strict check
and GenDP's criterion, Wilson 95% intervals). Variants:

- ``xyz``: no semantic channels (the policy sees the point cloud only: DP3).
- ``rgb``: the channels from the ``rgb-centred`` weight-free stand-in, references picked
  at the demo's reference pixels.
- ``learned``: the demo's learned backbone and references (the demo's own configuration).
  ``--reuse-learned`` takes the demo's trained checkpoint and its committed evaluation
  instead, when that checkpoint stopped at exactly ``--steps`` steps.
- ``oracle`` (privileged, the upper bound): the simulator's part labels as the channels.
  The demonstrations are copied with each camera's colour replaced by its part labels
  coded as colour (`gendp_sim.labels.oracle_image`: each reference part a primary, the
  rest grey; the store must have been collected with ``--labels``), the ``rgb`` backbone
  reads them (cosine 1 on the part, 0 elsewhere), and the evaluation's cameras send the
  same coded labels (``gendp-sim eval --oracle-images``).

Writes ``--out/VARIANT/`` (train config, checkpoint, eval reports, logs), ``ablation.json``
and ``ABLATION.md``. It needs the server, the trainer and the sim bridge, so it lives in
``scripts/``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import demo  # noqa: E402  (scripts/demo.py: run, run_concurrently, free_port, wait_ready)

ROOT = demo.ROOT
BIN = demo.BIN
VARIANTS = ("xyz", "rgb", "learned", "oracle")
NOTES = {
    "xyz": "no semantic channels (point cloud only)",
    "rgb": "rgb-centred stand-in channels (pixel colour centred on mid-grey)",
    "learned": "learned backbone channels (the demo's)",
    "oracle": "the simulator's part labels (privileged: the upper bound)",
}


def variant_config(base: dict[str, Any], variant: str, demo_dir: Path, out: Path) -> dict:
    """The demo's training config with the variant's fields (paths made absolute)."""
    cfg = json.loads(json.dumps(base))
    fields = cfg.setdefault("fields", {})
    backbone = fields.get("backbone", {})
    if backbone.get("model") and not Path(backbone["model"]).is_absolute():
        backbone["model"] = str((demo_dir / backbone["model"]).resolve())
    refs = cfg.get("references")
    if refs and not Path(refs).is_absolute():
        cfg["references"] = str((demo_dir / refs).resolve())
    if variant == "xyz":
        cfg["references"] = None
        fields["backbone"] = {"kind": "rgb"}  # computed, then unused: no references
    elif variant in ("rgb", "oracle"):
        cfg["references"] = str(out / "references")
        fields["backbone"] = {"kind": "rgb"}
    elif variant != "learned":
        raise SystemExit(f"variant {variant!r}: one of {VARIANTS}")
    return cfg


def rgb_references(picks_dir: Path, out: Path, step: str, timings: dict, env: dict) -> None:
    """Reference descriptors in the rgb space at ``picks_dir/reference_picks.json``'s
    pixels (image paths relative to ``picks_dir``), written to ``out/references``."""
    picks = json.loads((picks_dir / "reference_picks.json").read_text())
    images = sorted({i for p in picks.values() for i in p})
    demo.run(
        [str(BIN / "gendp-fields"), "make-references", "--backbone", "rgb", "--images", *images,
         "--points", "reference_picks.json", "--out", str(out / "references")],
        step, timings, env, cwd=picks_dir,
    )  # fmt: skip


def oracle_store(src: Path, dst: Path, task: str) -> None:
    """``src``'s finished episodes with every camera's colour replaced by its coded part
    labels (lossless), labels and everything else unchanged; resumed by episode count."""
    from gendp_protocols.episodes import EpisodeStore
    from gendp_sim.labels import oracle_image, oracle_lut, part_table
    from gendp_sim.tasks import TASKS

    source = EpisodeStore(src, mode="r")
    episodes = source.episodes()
    if not episodes or not source.has_labels(episodes[0].index):
        raise SystemExit(f"oracle: {src} has no part labels (collect with --labels)")
    lut = oracle_lut(part_table(task), TASKS[task].reference_channels)
    target = EpisodeStore(dst, mode="a", color_codec="zstd")
    done = len(target.episodes())
    for n, info in enumerate(episodes[done:], start=done):
        w = target.begin_episode({**info.meta, "oracle_images": True, "oracle_of": info.name})
        labels = {c: source.read_labels(info.index, c) for c in info.cameras}
        for t in range(info.length):
            obs = source.read_observation(info.index, t)
            lab = [labels[c.name][t] for c in obs.cameras]
            cams = [c.model_copy(update={"color": oracle_image(x, lut)})
                    for c, x in zip(obs.cameras, lab)]  # fmt: skip
            w.append(obs.model_copy(update={"cameras": cams}), labels=lab)
        w.finish(success=info.success)
        demo.log(f"oracle store: episode {n + 1}/{len(episodes)}")


def oracle_references(demo_dir: Path, out: Path, task: str, timings: dict, env: dict) -> None:
    """References in the rgb space on oracle images of the demo's reference scenes (the
    first frames of train seeds ``gendp_sim.labels.REFERENCE_SEEDS``) at the demo's
    reference pixels (they lie on the parts by construction)."""
    import cv2
    from gendp_protocols.episodes import EpisodeStore
    from gendp_sim.env import SimEnv
    from gendp_sim.labels import REFERENCE_SEEDS

    store = EpisodeStore(demo_dir / "demos.zarr", mode="r")
    h, w = store.read_observation(store.episodes()[0].index, 0).cameras[0].color.shape[:2]
    sim = SimEnv(task, w, h, oracle_images=True)
    (out / "reference_images").mkdir(parents=True, exist_ok=True)
    for seed in REFERENCE_SEEDS:
        sim.reset(seed=seed, split="train")
        for cam in sim.observe().cameras:
            img = cv2.cvtColor(cam.color, cv2.COLOR_RGB2BGR)
            # the demo's names (demo.reference_picks), and seed 0's as a run from before
            # the four-seed rule named them
            names = [f"seed{seed}_{cam.name}.png"] + ([f"{cam.name}.png"] if seed == 0 else [])
            for name in names:
                cv2.imwrite(str(out / "reference_images" / name), img)
    shutil.copy(demo_dir / "reference_picks.json", out / "reference_picks.json")
    rgb_references(out, out, "oracle references", timings, env)


def oracle_channels_match(demo_dir: Path, task: str) -> None:
    """The oracle codes the task's reference channels (`gendp_sim.labels.oracle_lut`, the
    same table `gendp-sim eval --oracle-images` uses); a demo run with other channels
    (``demo.py --channels``) would be compared against labels of other parts. The demo
    writes its channels' parts to ``channels.json``; a run from before it only has the
    names in ``reference_picks.json``, which is all that can be compared there."""
    from gendp_sim.tasks import TASKS

    default = dict(TASKS[task].reference_channels)
    mapping = demo_dir / "channels.json"
    if mapping.exists():
        channels = json.loads(mapping.read_text())
        if channels != default:
            raise SystemExit(
                f"oracle: {demo_dir} has channels {channels} (name: part), the oracle codes "
                f"the task's reference channels {default}; run the oracle on a demo with those"
            )
        return
    picks = json.loads((demo_dir / "reference_picks.json").read_text())
    if sorted(picks) != sorted(default):
        raise SystemExit(
            f"oracle: {demo_dir} has channels {sorted(picks)}, the oracle codes the task's "
            f"reference channels {sorted(default)}; run the oracle on a demo with those"
        )
    demo.log(
        f"oracle: {demo_dir} has no channels.json (a run from before it): its channel "
        f"names match the task's, their parts are not recorded and taken to be the task's"
    )


def trained_steps(train_dir: Path) -> int | None:
    try:
        return int(json.loads((train_dir / "metrics.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return None


def evaluate(
    ckpt: Path, task: str, episodes: int, out: Path, timings: dict, env: dict,
    oracle: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Serve ``ckpt`` alone and run the seen and unseen evals at once against it."""
    with demo.serving(ckpt, out / "server.log", env) as port:
        cmds = {
            split: [str(BIN / "gendp-sim"), "eval", "--task", task, "--split", split,
                    "--episodes", str(episodes), "--seed-start", "1000",
                    "--robot-id", f"ablation-{split}", "--connect", f"tcp/127.0.0.1:{port}",
                    "--gif-episodes", "0", "--out", str(out / f"eval-{split}"),
                    *(["--oracle-images"] if oracle else [])]
            for split in ("seen", "unseen")
        }  # fmt: skip
        demo.run_concurrently(cmds, out, "eval", timings, env)
    return {s: json.loads((out / f"eval-{s}" / "success.json").read_text()) for s in cmds}


def saved_rows(out: Path) -> dict[str, dict]:
    """Every variant's row on disk (``VARIANT/row.json``), in `VARIANTS` order: runs of
    different variants into the same ``--out`` (one after another or at once) add up."""
    rows = {}
    for v in VARIANTS:
        if (out / v / "row.json").is_file():
            rows[v] = json.loads((out / v / "row.json").read_text())
    return rows


def plot(out: Path, task: str, rows: dict[str, dict]) -> None:
    """``ablation.png``: strict success per variant and split, with Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, check, title in zip(axes, ("success", "gendp_criterion"),
                                ("strict", "GenDP's criterion")):  # fmt: skip
        for j, split in enumerate(("seen", "unseen")):
            xs = [i + (j - 0.5) * 0.38 for i in range(len(rows))]
            r = [row["tables"][split][check] for row in rows.values()]
            y = [100 * x["rate"] for x in r]
            err = [[y[i] - 100 * x["ci95"][0] for i, x in enumerate(r)],
                   [100 * x["ci95"][1] - y[i] for i, x in enumerate(r)]]  # fmt: skip
            ax.bar(xs, y, 0.36, yerr=err, capsize=3, label=split)
        ax.set_xticks(range(len(rows)), list(rows))
        ax.set_title(f"{task}: {title} (n = 20, Wilson 95%)")
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("success (%)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "ablation.png", dpi=110)
    plt.close(fig)


def write_report(out: Path, args: argparse.Namespace, rows: dict[str, dict]) -> None:
    def format_rate(r: dict[str, Any]) -> str:
        lo, hi = r["ci95"]
        return f"{r['successes']}/{r['n']} ({100 * r['rate']:.0f}%, {100 * lo:.0f}-{100 * hi:.0f}%)"

    seed = args.seed
    if seed is None:  # the demo's (TrainConfig's default when its config sets none)
        seed = json.loads((args.demo / "train_config.yaml").read_text()).get("seed", 0)
    lines = [
        f"# Semantic-field ablation: {args.task}",
        "",
        f"Same demonstrations (`{os.path.relpath(args.demo / 'demos.zarr', ROOT)}`), preset "
        f"and training seed ({seed}); "
        f"**{args.steps} optimizer steps** each; evaluation synchronous, seeds "
        f"1000-{999 + args.eval_episodes} per split, n = {args.eval_episodes}. Rates with "
        "Wilson 95% intervals.",
        "",
        "| variant | channels | strict seen | strict unseen | GenDP seen | GenDP unseen |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for name, row in rows.items():
        t = row["tables"]
        cells = [format_rate(t[s]["success"]) for s in ("seen", "unseen")]
        cells += [format_rate(t[s]["gendp_criterion"]) for s in ("seen", "unseen")]
        lines.append(f"| {name} | {NOTES[name]} | " + " | ".join(cells) + " |")
    # where the episodes stop: each milestone of the task's check, reached at any step
    stages = next((list(r["tables"]["seen"].get("milestones", {})) for r in rows.values()), [])
    if stages:
        lines += ["", "Where episodes stop (episodes that reached each milestone, of "
                  f"{args.eval_episodes}):", "",
                  "| variant | split | " + " | ".join(stages) + " | strict |",
                  "| --- | --- | " + " | ".join("---:" for _ in stages) + " | ---: |"]  # fmt: skip
        for name, row in rows.items():
            for split in ("seen", "unseen"):
                t = row["tables"][split]
                m = t.get("milestones", {})
                cells = [str(m[k]["successes"]) if k in m else "-" for k in stages]
                cells.append(str(t["success"]["successes"]))
                lines.append(f"| {name} | {split} | " + " | ".join(cells) + " |")
    lines += ["", "How each row was made:", ""]
    for name, row in rows.items():
        lines.append(f"- `{name}`: {row['how']}")
    if not args.report_only:  # a rewrite from the rows on disk has no command of its own
        lines += ["", "Last command:", "", "```", " ".join(["python", *sys.argv]), "```"]
    lines.append("")
    if rows:
        plot(out, args.task, rows)
        lines += ["![ablation](ablation.png)", ""]
    (out / "ABLATION.md").write_text("\n".join(lines))
    (out / "ablation.json").write_text(
        json.dumps(
            {
                "args": vars(args)
                | {"demo": os.path.relpath(args.demo, ROOT), "out": os.path.relpath(out, ROOT)},
                "rows": rows,
            },
            indent=2,
            default=str,
        )
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="insert_pencil", choices=["insert_pencil", "hang_mug"])
    ap.add_argument("--demo", type=Path, default=None, help="default reports/demo/TASK")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--steps", type=int, required=True, help="optimizer steps per variant")
    ap.add_argument("--eval-episodes", type=int, default=20, help="per split")
    ap.add_argument("--seed", type=int, default=None,
                    help="training seed of every trained row (default: the demo's)")  # fmt: skip
    ap.add_argument("--reuse-learned", action="store_true",
                    help="the demo's checkpoint and evaluation for `learned` (same steps)")  # fmt: skip
    ap.add_argument("--out", type=Path, default=None, help="default reports/ablation/TASK")
    ap.add_argument(
        "--report-only", action="store_true", help="rewrite the report from the rows on disk"
    )
    args = ap.parse_args()
    args.demo = (args.demo or ROOT / "reports" / "demo" / args.task).resolve()
    args.out = (args.out or ROOT / "reports" / "ablation" / args.task).resolve()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    base = json.loads((args.demo / "train_config.yaml").read_text())
    store = args.demo / "demos.zarr"
    if args.report_only:
        write_report(out, args, saved_rows(out))
        return 0
    if "oracle" in args.variants:
        oracle_channels_match(args.demo, args.task)
    if args.seed is not None and args.reuse_learned:
        raise SystemExit("--seed with --reuse-learned: the demo's checkpoint has its own seed")
    for variant in args.variants:
        timings: dict[str, float] = {}
        vdir = out / variant
        vdir.mkdir(exist_ok=True)
        if variant == "learned" and args.reuse_learned:
            steps = trained_steps(args.demo / "train")
            if steps != args.steps:
                raise SystemExit(f"--reuse-learned: the demo's checkpoint has {steps} steps, "
                                 f"not {args.steps}")  # fmt: skip
            tables = {s: json.loads((args.demo / f"eval-{s}" / "success.json").read_text())
                      for s in ("seen", "unseen")}  # fmt: skip
            row = {
                "tables": tables,
                "steps": steps,
                "how": (
                    f"the demo's checkpoint ({steps} steps) and its own evaluation, same seeds"
                ),
            }
            (vdir / "row.json").write_text(json.dumps(row, indent=2, default=str))
            continue
        data = store
        if variant == "rgb":
            rgb_references(args.demo, vdir, "rgb references", timings, env)
        if variant == "oracle":
            data = vdir / "demos-oracle.zarr"
            t0 = time.monotonic()
            oracle_store(store, data, args.task)
            timings["oracle store"] = time.monotonic() - t0
            oracle_references(args.demo, vdir, args.task, timings, env)
        cfg = variant_config(base, variant, args.demo, vdir)
        cfg["num_steps"] = args.steps
        if args.seed is not None:
            cfg["seed"] = args.seed
        (vdir / "train_config.yaml").write_text(json.dumps(cfg, indent=2))
        train_dir = vdir / "train"
        if trained_steps(train_dir) != args.steps:
            if train_dir.exists():
                shutil.rmtree(train_dir)
            demo.run(
                [str(BIN / "gendp-train"), "--dataset", str(data), "--config",
                 str(vdir / "train_config.yaml"), "--out", str(train_dir)],
                f"train {variant}", timings, env,
            )  # fmt: skip
        t0 = time.monotonic()
        tables = evaluate(train_dir / "checkpoint", args.task, args.eval_episodes, vdir,
                          timings, env, oracle=variant == "oracle")  # fmt: skip
        timings["eval"] = time.monotonic() - t0
        row = {
            "tables": tables, "steps": trained_steps(train_dir), "timings_s": timings,
            "how": f"trained here ({trained_steps(train_dir)} steps, "
                   f"{timings.get(f'train {variant}', 0) / 60:.1f} min), evaluated here",
        }  # fmt: skip
        (vdir / "row.json").write_text(json.dumps(row, indent=2, default=str))
        write_report(out, args, saved_rows(out))
        demo.log(f"{variant}: strict seen {tables['seen']['success_rate']:.0%}, "
                 f"unseen {tables['unseen']['success_rate']:.0%}")  # fmt: skip
    write_report(out, args, saved_rows(out))
    demo.log(f"report: {out / 'ABLATION.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
