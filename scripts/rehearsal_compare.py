"""The dress rehearsal's two comparisons (issue 26 items 3 and 4), end to end.

    .venv/bin/python scripts/rehearsal_compare.py --task insert_pencil --episodes 50 \\
        --steps 1200 --eval-episodes 20 --out reports/rehearsal/insert_pencil

1. **record**: ``gendp-rehearsal record-episodes``: N teleop episodes (seeds 0..N-1, train
   split) through ``gendp-robot record`` on the simulated ALOHA (the scripted operator at
   the leaders, the bridge's recorder, ``source: teleop``, leader joints as actions).
2. **collect**: ``gendp-sim collect`` of the same seeds with the same cameras (the rig's
   first C cameras at W x H), ``joint_pos`` actions, every control step (25 Hz, as the
   bridge records).
3. **train**: one policy on each store with the same configuration (the demo's preset, its
   learned backbone and references, every pixel back-projected at these small renders) and
   the same number of optimizer steps (``--steps``, no time cap).
4. **evaluate**, each checkpoint served alone (``gendp-server serve``), seeds 1000.. of
   the train split (the instances the demonstrations came from, new initial poses),
   every episode ``--duration`` seconds, judged at its end (``--no-early-end``: a
   ``gendp-robot run`` lasts its duration whatever the scene shows):
   - ``sim-sync``: ``gendp-sim eval`` synchronous: both checkpoints (item 3: the same
     evaluation for the two training sources);
   - ``sim-async``: ``gendp-sim eval --mode async --real-time-factor 1``;
   - ``robot``: ``gendp-rehearsal evaluate``: ``gendp-robot run`` on the simulated rig at
     real time (item 4: beside ``sim-async``, same seeds, same real-time factor).

``--checkpoint CKPT`` adds the source ``ckpt``: that checkpoint as it is (no recording,
collection or training), e.g. the demo's own, whose 4 cameras at 320x240 these 2 cores
cannot render at real time through the rig: ``--rtf 0.2`` then runs both real-time
evaluations at that real-time factor (the rig on simulated time, ``gendp-sim eval --mode
async --real-time-factor 0.2``; the server's frame-age check is widened, since the rig's
capture stamps are simulated time and fall behind the host's clock):

    .venv/bin/python scripts/rehearsal_compare.py --task insert_pencil \
        --checkpoint reports/demo/insert_pencil/train/checkpoint --cameras 4 --width 320 \
        --height 240 --fps 25 --rtf 0.2 --duration 10 --evals ckpt:sim-async ckpt:robot \
        --out reports/rehearsal/insert_pencil-demo-rtf0.2

Every step is skipped when its output is already there (delete it to redo). Writes
``--out/REPORT.md`` (table, per-arm figures), ``compare.json`` and ``compare.png``. It needs
the server, the trainer and both bridges, so it lives in ``scripts/``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import demo  # noqa: E402  (scripts/demo.py: run, free_port, wait_ready, stop_server, log)

ROOT = demo.ROOT
BIN = demo.BIN
SOURCES = ("rig", "sim", "ckpt")
SOURCE_NOTES = {
    "rig": "episodes recorded through gendp-robot record (teleop, the scripted operator)",
    "sim": "episodes collected by gendp-sim collect (the scripted expert)",
    "ckpt": "the checkpoint given by --checkpoint, as it is",
}
WIDE_OBS_AGE_S = 1e6
"""The server's ``--max-obs-age-s`` below real time: the rig's stamps are simulated time."""
EVALS = ("sim-sync", "sim-async", "robot")
EVAL_NOTES = {
    "sim-sync": "gendp-sim eval, synchronous (the sim waits for each chunk)",
    "sim-async": "gendp-sim eval --mode async at the real-time factor --rtf (default 1)",
    "robot": "gendp-robot run on the simulated ALOHA (gendp-rehearsal evaluate) at --rtf "
    "(default 1: real time; below 1 the bridge runs on simulated time)",
    "-MODE": "the real-time evaluations with `--execution MODE` (latest, ensemble, rtc, "
    "inpaint; the default is the bridge's own); `rtc` evaluations get a server with "
    "`--prefix-mode rtc`, the others the default server (`--prefix-mode inpaint`)",
}


def parse_kind(kind: str) -> tuple[str, str | None]:
    """``robot`` -> (robot, None); ``robot-rtc`` -> (robot, rtc); ``sim-async-inpaint`` ->
    (sim-async, inpaint). Raises ``ValueError`` naming what is wrong."""
    from gendp_client.scheduling import EXECUTION_MODES

    for base in EVALS:
        if kind == base:
            return base, None
        mode = kind.removeprefix(base + "-")
        if mode != kind and mode in EXECUTION_MODES:
            if base == "sim-sync":
                raise ValueError(f"{kind}: an execution mode needs a real-time evaluation")
            return base, mode
    raise ValueError(f"{kind}: EVAL in {EVALS}, optionally -MODE with MODE in {EXECUTION_MODES}")


def server_args(kind: str, rtf: float = 1.0) -> list[str]:
    """The server an evaluation needs: rtc guidance for ``-rtc``, the default otherwise;
    below real time a frame-age check wide enough for simulated capture stamps."""
    extra = ["--prefix-mode", "rtc"] if parse_kind(kind)[1] == "rtc" else []
    return extra + (["--max-obs-age-s", str(WIDE_OBS_AGE_S)] if rtf != 1.0 else [])


def demo_pixels(demo_dir: Path) -> int:
    """Pixels per render of the demo the configuration comes from: its collected
    demonstrations' ``image_size`` (the demo script's default size when it has none)."""
    store = demo_dir / "demos.zarr"
    if store.exists():
        from gendp_protocols.episodes import EpisodeStore

        episodes = EpisodeStore(store, mode="r").episodes()
        if episodes and "image_size" in episodes[0].meta:
            h, w = episodes[0].meta["image_size"]
            return int(h) * int(w)
    return demo.IMAGE_SIZE[0] * demo.IMAGE_SIZE[1]


def every_pixel(args: argparse.Namespace) -> bool:
    """Renders smaller than the demo's get every pixel back-projected."""
    return args.width * args.height < demo_pixels(args.demo)


def world_args(args: argparse.Namespace) -> list[str]:
    return ["--task", args.task, "--cameras", str(args.cameras),
            "--width", str(args.width), "--height", str(args.height)]  # fmt: skip


def rig_args(args: argparse.Namespace) -> list[str]:
    """The rig's world: the cameras, their frame rate and the real-time factor."""
    return [*world_args(args), "--fps", str(args.fps), "--rtf", str(args.rtf)]


def episodes_in(store: Path) -> int:
    if not store.exists():
        return 0
    from gendp_protocols.episodes import EpisodeStore

    return len(EpisodeStore(store, mode="r").episodes())


def record(args: argparse.Namespace, timings: dict, env: dict) -> Path:
    workdir = args.out / "rig"
    store = workdir / "episodes.zarr"
    have = episodes_in(store)
    if have >= args.episodes:
        demo.log(f"record: {store} has {have} episodes (delete it to record again)")
        return store
    if have:
        raise SystemExit(f"{store} holds {have} of {args.episodes} episodes: delete it")
    demo.run(
        [str(BIN / "gendp-rehearsal"), "--workdir", str(workdir), *rig_args(args),
         "record-episodes", "--episodes", str(args.episodes),
         "--first-seed", "0", "--pace", str(args.pace)],
        "record (rig)", timings, env,
    )  # fmt: skip
    return store


def collect(args: argparse.Namespace, timings: dict, env: dict) -> Path:
    store = args.out / "sim_collect.zarr"
    have = episodes_in(store)
    if have >= args.episodes:
        demo.log(f"collect: {store} has {have} episodes (delete it to collect again)")
        return store
    demo.run(
        [str(BIN / "gendp-sim"), "collect", *world_args(args), "--split", "train",
         "--episodes", str(args.episodes), "--out", str(store), "--action-space", "joint_pos",
         "--record-every", "1", "--workers", str(args.workers),
         *(["--resume"] if have else [])],
        "collect (sim)", timings, env,
    )  # fmt: skip
    return store


def frame_regularity(store: Path) -> dict[str, Any]:
    """How regular a store's pictures are, from its stamps: the share of steps where a
    camera repeats the previous step's frame, the spread of the cameras' capture times
    within a step, and each frame's offset from its step's instant (ms)."""
    import numpy as np
    from gendp_protocols.episodes import EpisodeStore

    st = EpisodeStore(store, mode="r")
    episodes = st.episodes()
    repeats = steps = 0
    spread: list[np.ndarray] = []
    offset: list[np.ndarray] = []
    for info in episodes:
        obs = st.capture_times(info.index)
        cams = np.stack([st.capture_times(info.index, c) for c in info.cameras])
        repeats += int((np.diff(cams, axis=1) == 0).any(axis=0).sum())
        steps += cams.shape[1] - 1
        spread.append((cams.max(0) - cams.min(0)) / 1e6)
        offset.append(np.abs(cams - obs).ravel() / 1e6)
    sp, off = np.concatenate(spread), np.concatenate(offset)
    return {
        "episodes": len(episodes),
        "steps": int(sp.size),
        "repeat_frame_steps": repeats / max(steps, 1),
        "camera_spread_ms_mean": float(sp.mean()),
        "camera_spread_over_10ms": float((sp > 10).mean()),
        "frame_offset_ms_p50": float(np.median(off)),
        "frame_offset_ms_p95": float(np.percentile(off, 95)),
    }


STILL_RAD = 2e-3  # an arm step moving the joints less than this in all (rad) is still


def motion_stats(episodes: list[tuple[Any, Any]], max_lag: int = 6) -> dict[str, Any]:
    """How a store's demonstrations move, from ``(actions, joint_pos)`` pairs ((T, 7)
    each, the arm's 6 joints then the gripper): how far apart the takes start (the
    largest per-joint standard deviation of the first state, rad), how many steps the
    state trails the action (the lag that fits them best), and the still steps at a take's
    end (median)."""
    import numpy as np

    starts = np.stack([q[0, :6] for _, q in episodes])
    err = np.zeros(max_lag + 1)
    still_end, lengths = [], []
    for a, q in episodes:
        for lag in range(max_lag + 1):
            err[lag] += np.abs(a[: len(a) - lag, :6] - q[lag:, :6]).mean()
        moving = np.abs(np.diff(a[:, :6], axis=0)).sum(axis=1) >= STILL_RAD
        last = np.flatnonzero(moving)
        still_end.append(len(moving) - 1 - last[-1] if last.size else len(moving))
        lengths.append(len(a))
    return {
        "episodes": len(episodes),
        "length_mean": float(np.mean(lengths)),
        "start_spread_rad": float(starts.std(axis=0).max()),
        "state_lag_steps": int(np.argmin(err)),
        "still_end_steps": float(np.median(still_end)),
    }


def demonstration_motion(store: Path) -> dict[str, Any]:
    """:func:`motion_stats` of every episode in ``store``."""
    from gendp_protocols.episodes import EpisodeStore

    st = EpisodeStore(store, mode="r")
    return motion_stats([(st.actions(i.index), st.proprio(i.index)) for i in st.episodes()])


CLOSED = 0.05  # a gripper action below this commands the gripper closed


def grasp_and_release(actions: Any) -> tuple[int, int]:
    """Steps of a take (one arm's ``(T, 7)`` actions) where its gripper is first commanded
    closed (the grasp) and first commanded open again after that (the release)."""
    import numpy as np

    closed = np.flatnonzero(np.asarray(actions)[:, 6] < CLOSED)
    if not closed.size:
        raise ValueError("the take never closes its gripper")
    return int(closed[0]), min(int(closed[-1]) + 1, len(actions) - 1)


def place_offsets(pairs: list[tuple[Any, Any, Any, Any]]) -> dict[str, Any]:
    """Where two stores' takes of the same instances hold the gripper at the grasp and at
    the release, from ``(actions_a, ee_a, actions_b, ee_b)`` per instance (``ee``: (T, 3)
    gripper positions, m): per axis, the mean and the standard deviation of a minus b
    (mm) at each event."""
    import numpy as np

    out: dict[str, Any] = {"pairs": len(pairs)}
    for k, event in enumerate(("grasp", "release")):
        d = np.stack(
            [
                ea[grasp_and_release(aa)[k]] - eb[grasp_and_release(ab)[k]]
                for aa, ea, ab, eb in pairs
            ]
        )
        out[event] = {"mean_mm": (1e3 * d.mean(0)).tolist(), "std_mm": (1e3 * d.std(0)).tolist()}
    return out


def paired_places(rig: Path, sim: Path) -> dict[str, Any]:
    """:func:`place_offsets` of the rig's takes (``rig/episodes.zarr``, the instance of each
    in ``rig/sim_episodes.jsonl``) against the sim collector's of the same instances."""
    import numpy as np
    from gendp_protocols.episodes import EpisodeStore

    seeds = {}
    for line in (rig.parent / "sim_episodes.jsonl").read_text().splitlines():
        row = json.loads(line)
        seeds[row["episode_id"]] = row["seed"]
    r, s = EpisodeStore(rig, mode="r"), EpisodeStore(sim, mode="r")
    by_seed = {i.meta.get("seed"): i.index for i in s.episodes()}

    def take(st: EpisodeStore, index: int) -> tuple[Any, Any]:
        return st.actions(index), np.asarray(st.proprio(index, "ee_pose"))[:, 0, :3, 3]

    pairs = [
        (*take(r, i.index), *take(s, by_seed[seeds[i.episode_id]]))
        for i in r.episodes()
        if seeds.get(i.episode_id) in by_seed
    ]
    return place_offsets(pairs)


def train_config(args: argparse.Namespace) -> Path:
    """The demo's training configuration (preset, backbone, references, scene handling)
    with a fixed number of steps; renders smaller than the demo's have every pixel
    back-projected (at 160x120 a quarter of the demo's pixels), at the demo's size its
    own stride."""
    cfg = json.loads((args.demo / "train_config.yaml").read_text())
    cfg["num_steps"] = args.steps
    cfg["seed"] = args.train_seed
    # the demo's config names its backbone and references beside itself: from --out
    # they are the demo's
    cfg["references"] = str((args.demo / cfg["references"]).resolve())
    backbone = cfg["fields"]["backbone"]
    if "model" in backbone:
        backbone["model"] = str((args.demo / backbone["model"]).resolve())
    if every_pixel(args):
        cfg["fields"]["pixel_stride"] = 1
    path = args.out / "train_config.yaml"
    path.write_text(json.dumps(cfg, indent=2))
    return path


def train(args: argparse.Namespace, source: str, store: Path, timings: dict, env: dict) -> Path:
    out = args.out / f"train-{source}"
    ckpt = out / "checkpoint"
    if ckpt.exists():
        demo.log(f"train {source}: reusing {ckpt} (delete {out} to retrain)")
        return ckpt
    cfg = train_config(args)
    demo.run(
        [str(BIN / "gendp-train"), "--dataset", str(store), "--config", str(cfg),
         "--out", str(out), "--no-progress"],
        f"train ({source})", timings, env,
    )  # fmt: skip
    return ckpt


def eval_command(
    args: argparse.Namespace, kind: str, port: int, out: Path, first_seed: int = 1000
) -> list[str]:
    """The evaluation ``kind`` of ``args.eval_episodes`` seeds from ``first_seed`` (train
    split) against the server on ``port``."""
    endpoint = f"tcp/127.0.0.1:{port}"
    base, execution = parse_kind(kind)
    mode = ["--execution", execution] if execution else []
    if base == "robot":
        return [str(BIN / "gendp-rehearsal"), "--workdir", str(args.out / "rig-eval"),
                *rig_args(args), "--split", "train",
                "evaluate", "--connect", endpoint, "--episodes", str(args.eval_episodes),
                "--first-seed", str(first_seed), "--duration", str(args.duration), "--out", str(out),
                *mode]  # fmt: skip
    steps = round(args.duration / 0.04)  # control steps of 40 ms
    cmd = [str(BIN / "gendp-sim"), "eval", "--task", args.task, "--split", "train",
           "--episodes", str(args.eval_episodes), "--seed-start", str(first_seed),
           "--connect", endpoint, "--robot-id", f"compare-{kind}", "--max-steps", str(steps),
           "--no-early-end", "--gif-episodes", "2", "--out", str(out)]  # fmt: skip
    if base == "sim-async":
        cmd += ["--mode", "async", "--real-time-factor", str(args.rtf), *mode]
    return cmd


def evaluate(
    args: argparse.Namespace, source: str, ckpt: Path, kinds: list[str], timings: dict, env: dict
) -> dict[str, Any]:
    """Serve ``ckpt`` alone (one server per prefix mode the evaluations need); each
    evaluation in turn (one robot at a time)."""
    results = {}
    todo = [k for k in kinds if not (args.out / f"eval-{source}-{k}" / "success.json").exists()]
    for extra in {tuple(server_args(k, args.rtf)) for k in todo}:
        rtc = "--prefix-mode" in extra
        log = args.out / f"server-{source}{'-rtc' if rtc else ''}.log"
        with demo.serving(ckpt, log, env, extra=list(extra)) as port:
            for kind in [k for k in todo if tuple(server_args(k, args.rtf)) == extra]:
                out = args.out / f"eval-{source}-{kind}"
                demo.run(eval_command(args, kind, port, out), f"eval {source} {kind}", timings, env)
    for kind in kinds:
        results[kind] = json.loads(
            (args.out / f"eval-{source}-{kind}" / "success.json").read_text()
        )
    return results


def cell(table: dict[str, Any]) -> dict[str, Any]:
    row = {"strict": table["success"], "gendp": table["gendp_criterion"]}
    if "executor" in table:
        row["executor"] = table["executor"]
        row["holds"] = table["holds"]
        row["refusals"] = table["refusals"]
        row["stops"] = table["stops"]
        row["outside_workspace"] = table["outside_workspace_samples"]
        row["sim_rtf"] = table["sim_rtf"]
        row["prefixes"] = {k: table.get(k, 0) for k in ("prefixes_sent", "chunks_with_prefix")}
    if "async" in table:
        a = table["async"]
        row["async"] = {
            k: a.get(k) for k in ("sustained_rtf_median", "latency_ms_median", "latency_ms_p90")
        }
    return row


def pct(r: dict) -> str:
    lo, hi = r["ci95"]
    return f"{100 * r['rate']:.0f}% ({r['successes']}/{r['n']}, {100 * lo:.0f}-{100 * hi:.0f}%)"


def overlap(a: dict, b: dict) -> bool:
    """Is each rate inside the other's Wilson interval?"""
    return a["ci95"][0] <= b["rate"] <= a["ci95"][1] and b["ci95"][0] <= a["rate"] <= b["ci95"][1]


def plot(rows: dict, path: Path, task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels, rates, los, his = [], [], [], []
    for (source, kind), r in rows.items():
        s = r["strict"]
        labels.append(f"{source}\n{kind}")
        rates.append(100 * s["rate"])
        los.append(100 * (s["rate"] - s["ci95"][0]))
        his.append(100 * (s["ci95"][1] - s["rate"]))
    fig, ax = plt.subplots(figsize=(1.6 * len(labels) + 2, 3.6))
    x = np.arange(len(labels))
    ax.bar(x, rates, yerr=[los, his], capsize=4, color="tab:blue")
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("strict success (%), Wilson 95%")
    ax.set_title(f"{task}: training source x evaluation path")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def rel(path: Path) -> str:
    """``path`` from the repository root where it lies inside it (reports name no machine)."""
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def section(title: str, columns: list[str], rows: list[list[str]]) -> list[str]:
    """A report section: its heading and a Markdown table."""
    return ["", f"## {title}", "", "| " + " | ".join(columns) + " |",
            "| " + " | ".join("---" for _ in columns) + " |",
            *("| " + " | ".join(r) + " |" for r in rows)]  # fmt: skip


def write_report(
    args: argparse.Namespace,
    rows: dict,
    timings: dict,
    frames: dict | None = None,
    motion: dict | None = None,
) -> None:
    lines = [
        f"# Dress rehearsal comparisons: {args.task}",
        "",
        f"Command: `.venv/bin/python scripts/rehearsal_compare.py --task {args.task} "
        f"--episodes {args.episodes} --steps {args.steps} --eval-episodes {args.eval_episodes} "
        f"--cameras {args.cameras} --width {args.width} --height {args.height} --fps {args.fps} "
        f"--duration {args.duration} --pace {args.pace} --rtf {args.rtf}"
        + (f" --checkpoint {rel(args.checkpoint)}" if args.checkpoint else "")
        + (f" --train-seed {args.train_seed}" if args.train_seed else "")
        + f" --evals {' '.join(args.evals)} --out {rel(args.out)}`",
        "",
    ]
    if any(s != "ckpt" for s, _ in rows):
        lines.append(
            f"- {args.episodes} demonstrations per source, seeds 0..{args.episodes - 1} (train "
            f"split); {args.cameras} cameras at {args.width}x{args.height}; `joint_pos` actions "
            f"at 25 Hz; {args.steps} optimizer steps each (training seed {args.train_seed}), "
            "the demo's configuration "
            f"(`{rel(args.demo)}/train_config.yaml`"
            + (", every pixel back-projected" if every_pixel(args) else "")
            + f"); the operator played the expert {args.pace}x slower than `gendp-sim "
            "collect` does."
        )
    if args.checkpoint is not None:
        lines.append(
            f"- `ckpt`: `{rel(args.checkpoint)}` as it is; the rig's {args.cameras} cameras at "
            f"{args.width}x{args.height}, {args.fps} fps."
        )
    lines += [
        f"- Evaluation: seeds 1000..{999 + args.eval_episodes} of the train split, "
        f"{args.duration} s per episode, the strict end-state check and GenDP's criterion, "
        "Wilson 95% intervals.",
        f"- Real-time factor of the real-time evaluations: {args.rtf}"
        + (
            " (simulated seconds per wall second; the rig's bridge on simulated time: its "
            "ticks, frame ages and frame -> chunk are simulated milliseconds, the sim "
            "bridge's frame -> chunk is wall milliseconds, x the factor for simulated)."
            if args.rtf != 1.0
            else "."
        ),
        "",
        "| trained on | evaluated by | strict | GenDP's criterion |",
        "| --- | --- | --- | --- |",
    ]
    for (source, kind), r in rows.items():
        lines.append(f"| {source} | {kind} | {pct(r['strict'])} | {pct(r['gendp'])} |")
    lines += ["", "![strict success](compare.png)", ""]
    lines += ["Sources: " + "; ".join(f"`{k}`: {v}" for k, v in SOURCE_NOTES.items()) + ".", ""]
    lines += ["Evaluations: " + "; ".join(f"`{k}`: {v}" for k, v in EVAL_NOTES.items()) + ".", ""]
    pairs = [
        ("item 3 (training source, same evaluation)", ("rig", "sim-sync"), ("sim", "sim-sync")),
        ("item 4 (bridge, same checkpoint, real time)", ("rig", "robot"), ("rig", "sim-async")),
        ("item 4 (sim-trained checkpoint)", ("sim", "robot"), ("sim", "sim-async")),
        ("item 4 (the given checkpoint)", ("ckpt", "robot"), ("ckpt", "sim-async")),
    ] + [
        (f"item 4 ({source}-trained, --execution {mode})", (source, f"robot-{mode}"),
         (source, f"sim-async-{mode}" if (source, f"sim-async-{mode}") in rows else "sim-async"))
        for source in SOURCES for mode in ("latest", "ensemble", "rtc", "inpaint")
    ]  # fmt: skip
    lines += [
        "| comparison | a | b | within each other's interval: strict | GenDP's criterion |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, a, b in pairs:
        if a in rows and b in rows:
            ok = ["yes" if overlap(rows[a][c], rows[b][c]) else "no" for c in ("strict", "gendp")]
            lines.append(
                f"| {name} | {'/'.join(a)} {pct(rows[a]['strict'])} | "
                f"{'/'.join(b)} {pct(rows[b]['strict'])} | {ok[0]} | {ok[1]} |"
            )
    if frames:
        lines += section(
            "The recorded pictures (from the stores' stamps)",
            ["source", "episodes / steps", "steps where a camera repeats its last frame",
             "cameras' spread within a step: mean, share over 10 ms",
             "frame to step's instant p50 / p95"],
            [[source, f"{f['episodes']} / {f['steps']}", f"{100 * f['repeat_frame_steps']:.1f}%",
              f"{f['camera_spread_ms_mean']:.1f} ms, {100 * f['camera_spread_over_10ms']:.1f}%",
              f"{f['frame_offset_ms_p50']:.1f} / {f['frame_offset_ms_p95']:.1f} ms"]
             for source, f in frames.items()],
        )  # fmt: skip
    if motion:
        lines += section(
            "How the demonstrations move (from the stores' actions and states)",
            ["source", "episodes", "mean length (steps)",
             "spread of the start poses (largest joint std)", "state trails the action by",
             "still steps at the end (median)"],
            [[source, str(m["episodes"]), f"{m['length_mean']:.0f}",
              f"{m['start_spread_rad']:.4f} rad", f"{m['state_lag_steps']} steps",
              f"{m['still_end_steps']:.0f}"]
             for source, m in motion.items() if source != "paired"],
        )  # fmt: skip
    if motion and "paired" in motion:
        pm = motion["paired"]

        def axes(event: str, key: str, sign: str) -> str:
            return ", ".join(f"{v:{sign}.2f}" for v in pm[event][key])

        lines += section(
            "Where the takes grasp and let go (same instances: rig minus sim, gripper "
            f"position in the world, mm, x/y/z, {pm['pairs']} pairs)",
            ["event", "mean", "standard deviation"],
            [[event, axes(event, "mean_mm", "+"), axes(event, "std_mm", "")]
             for event in ("grasp", "release")],
        )  # fmt: skip
    lines += ["", "## The robot bridge's own figures", ""]
    for (source, kind), r in rows.items():
        if "executor" not in r:
            continue
        ex = r["executor"]
        lines.append(
            f"- `{source}` / `{kind}`: executor median {ex['rate_hz'].get('median', 0):.2f} Hz, "
            f"tick p99 median {ex['tick_p99_ms'].get('median', 0):.1f} ms (worst "
            f"{ex['tick_p99_ms'].get('max', 0):.1f}), period error p99 median "
            f"{ex['period_err_p99_ms'].get('median', 0):.1f} ms, {ex['overruns']} overruns "
            f"in {ex['ticks']} ticks; holds {r['holds']}; refusals {r['refusals']}; "
            f"safety stops {len(r['stops'])} ("
            f"{'; '.join(s['reason'].split('. ')[0] for s in r['stops']) or 'none'}); "
            f"end effector outside the box in "
            f"{r['outside_workspace']} samples; simulated time {r['sim_rtf']}; requests with "
            f"a committed prefix {r['prefixes']['prefixes_sent']}, chunks conditioned on one "
            f"{r['prefixes']['chunks_with_prefix']}"
        )
    for (source, kind), r in rows.items():
        if r.get("async"):
            a = r["async"]
            lines.append(
                f"- `{source}` / `{kind}`: sustained real-time factor "
                f"{a['sustained_rtf_median']:.2f}, frame -> chunk p50 {a['latency_ms_median']:.0f} "
                f"ms, p90 {a['latency_ms_p90']:.0f} ms"
            )
    lines += ["", "## Time (s)", ""]
    ran = {k: v for k, v in timings.items() if k != "total"}
    lines += [f"- {k}: {v:.0f}" for k, v in ran.items()] or [
        "- every step was reused from an earlier run of this command (its times are in the "
        "logs beside this report)"
    ]
    (args.out / "REPORT.md").write_text("\n".join(lines) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="insert_pencil", choices=["insert_pencil", "hang_mug"])
    ap.add_argument("--episodes", type=int, default=50, help="demonstrations per source")
    ap.add_argument("--steps", type=int, default=1200, help="optimizer steps per policy")
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--duration", type=float, default=16.0, help="seconds per eval episode")
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--fps", type=int, default=30, help="the rig's cameras")
    ap.add_argument(
        "--rtf",
        type=float,
        default=1.0,
        help="real-time factor of the rig's recording and of the real-time evaluations",
    )
    ap.add_argument(
        "--checkpoint", type=Path, default=None, help="the source `ckpt`: evaluate this checkpoint"
    )
    ap.add_argument(
        "--train-seed", type=int, default=0, help="the trainings' seed (batches, noise, weights)"
    )
    ap.add_argument("--workers", type=int, default=1, help="gendp-sim collect")
    ap.add_argument(
        "--pace", type=float, default=1.5, help="record: the operator's pace (gendp-rehearsal)"
    )
    ap.add_argument("--demo", type=Path, default=None, help="default reports/demo/TASK")
    ap.add_argument("--out", type=Path, default=None, help="default reports/rehearsal/TASK")
    ap.add_argument(
        "--evals",
        nargs="+",
        default=["rig:sim-sync", "rig:sim-async", "rig:robot", "sim:sim-sync", "sim:robot"],
        help="SOURCE:EVAL pairs to run (sources rig, sim; evals sim-sync, sim-async, robot, "
        "the real-time ones optionally with -MODE, an execution mode: robot-rtc, "
        "sim-async-inpaint, ...)",
    )
    args = ap.parse_args()
    args.demo = (args.demo or ROOT / "reports" / "demo" / args.task).resolve()
    args.out = (args.out or ROOT / "reports" / "rehearsal" / args.task).resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    if not (args.demo / "train_config.yaml").exists():
        raise SystemExit(f"{args.demo}: no train_config.yaml (run `make demo` for the task first)")
    env = dict(os.environ)
    timings: dict[str, float] = {}
    t0 = time.monotonic()
    wanted: dict[str, list[str]] = {}
    for pair in args.evals:
        source, _, kind = pair.partition(":")
        if source not in SOURCES:
            raise SystemExit(f"--evals {pair}: SOURCE in {SOURCES}")
        try:
            parse_kind(kind)
        except ValueError as e:
            raise SystemExit(f"--evals {pair}: {e}") from None
        wanted.setdefault(source, []).append(kind)
    if "ckpt" in wanted and args.checkpoint is None:
        raise SystemExit("--evals ckpt:...: give the checkpoint (--checkpoint)")
    if args.checkpoint is not None:
        args.checkpoint = args.checkpoint.resolve()
    # only the demonstrations an evaluated policy is trained on
    makers = {"rig": record, "sim": collect}
    stores = {s: makers[s](args, timings, env) for s in wanted if s in makers}
    rows: dict[tuple[str, str], dict] = {}
    for source, kinds in wanted.items():
        if source == "ckpt":
            ckpt = args.checkpoint
        else:
            ckpt = train(args, source, stores[source], timings, env)
        for kind, table in evaluate(args, source, ckpt, kinds, timings, env).items():
            rows[(source, kind)] = cell(table)
    timings["total"] = time.monotonic() - t0
    (args.out / "compare.json").write_text(
        json.dumps({f"{s}:{k}": r for (s, k), r in rows.items()}, indent=2)
    )
    plot(rows, args.out / "compare.png", args.task)
    frames = {source: frame_regularity(store) for source, store in stores.items()}
    (args.out / "frames.json").write_text(json.dumps(frames, indent=2))
    motion = {source: demonstration_motion(store) for source, store in stores.items()}
    if {"rig", "sim"} <= set(stores):
        motion["paired"] = paired_places(stores["rig"], stores["sim"])
    (args.out / "motion.json").write_text(json.dumps(motion, indent=2))
    write_report(args, rows, timings, frames, motion)
    demo.log(f"report: {args.out / 'REPORT.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
