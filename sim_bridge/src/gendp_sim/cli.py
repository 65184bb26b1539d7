"""``gendp-sim``: collect demonstrations, run a policy closed loop, evaluate success.

gendp-sim collect --task insert_pencil --episodes 100 --out data/pencil.zarr --workers 2
gendp-sim run --task insert_pencil --connect tcp/127.0.0.1:7447
gendp-sim eval --task insert_pencil --split unseen --episodes 20 [--policy expert]
gendp-sim labelled-frames --task insert_pencil --split train --episodes 8 --out frames.npz
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gendp_client.scheduling import EXECUTION_MODES

from gendp_sim.cameras import camera_specs
from gendp_sim.tasks import TASKS


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--split", default="train", help="train|test (aliases seen|unseen)")
    p.add_argument(
        "--width", type=int, default=None, help="camera width (default 640 or the server's)"
    )
    p.add_argument(
        "--height", type=int, default=None, help="camera height (default 480 or the server's)"
    )
    p.add_argument("--seed-start", type=int, default=0, help="first episode seed")
    p.add_argument(
        "--cameras",
        type=int,
        default=None,
        help="the first N cameras of the default rig (default: all 4, or the server's)",
    )


def _server_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect", action="append", default=None, help="zenoh endpoint(s) of the server"
    )
    p.add_argument("--robot-id", default="sim")
    p.add_argument("--server-id", default=None)
    p.add_argument("--connect-timeout", type=float, default=30.0)
    p.add_argument("--infer-timeout", type=float, default=30.0)
    p.add_argument(
        "--execution",
        "--scheduler",
        dest="execution",
        default="latest",
        choices=EXECUTION_MODES,
        help="how chunks are executed: latest, ensemble (sync and async); rtc, inpaint "
        "(async: real-time chunking, each frame carries the committed prefix; the server "
        "must serve that --prefix-mode, checked against its info)",
    )
    p.add_argument(
        "--replan-steps",
        type=int,
        default=None,
        help="sync: control steps (40 ms) between requests (default: the chunk's span; "
        "fewer overlap the chunks, which ensemble then averages)",
    )
    p.add_argument(
        "--requests",
        default="cadence",
        choices=["cadence", "every"],
        help="async: ask for a chunk when the plan in hand runs low and none is in flight, "
        "rendering only those frames and the history frames before them (cadence, "
        "gendp_client.ChunkRequests), or with every frame (every: a forward per frame)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="cut episodes (default: task's)")
    p.add_argument(
        "--no-tail",
        dest="tail",
        action="store_false",
        help="async: hold when the next chunk is late instead of going on along the newest "
        "chunk's actions past the executed horizon (the scheduler before its tail)",
    )
    p.add_argument(
        "--no-early-end",
        dest="early_end",
        action="store_false",
        help="run every episode to --max-steps (default: end once the strict check has "
        "held at rest), then judge it",
    )
    p.add_argument(
        "--mode",
        default="sync",
        choices=["sync", "async"],
        help="sync: the sim waits for each chunk; async: simulated time runs on at "
        "--real-time-factor while the server infers",
    )
    p.add_argument(
        "--real-time-factor",
        type=float,
        default=1.0,
        help="async: sim s per wall s; at any factor but 1 frames carry simulated time, so "
        "the server needs a freshness check as wide as the drift (gendp-server serve "
        "--max-obs-age-s below real time, --max-future-skew-s above)",
    )
    p.add_argument(
        "--expiry", type=float, default=1.0, help="async: hold on chunks older than this (s)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gendp-sim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    c = sub.add_parser("collect", help="scripted-expert demonstrations into an episode store")
    _common(c)
    c.add_argument("--episodes", type=int, required=True)
    c.add_argument("--out", required=True, help="episode store directory (zarr)")
    c.add_argument("--workers", type=int, default=1)
    c.add_argument("--action-space", default="ee_pose", choices=["ee_pose", "joint_pos"])
    c.add_argument("--record-every", type=int, default=1, help="record every k-th control step")
    c.add_argument("--keep-failures", action="store_true")
    c.add_argument("--color-codec", default="jpeg", choices=["jpeg", "zstd"])
    c.add_argument(
        "--labels",
        action="store_true",
        help="also store each camera's part-label image (descriptor training data)",
    )
    c.add_argument(
        "--resume",
        action="store_true",
        help="continue an existing store to --episodes kept episodes, skipping seeds "
        "already tried (without it, a non-empty --out is refused)",
    )
    c.add_argument(
        "--max-attempts", type=int, default=None, help="most takes to try (default 2N + 10)"
    )
    c.add_argument(
        "--inject-fault",
        action="append",
        default=[],
        metavar="SEED:raise|exit",
        help="testing: make the take of SEED raise, or its worker process die",
    )

    r = sub.add_parser("run", help="closed loop against a running server")
    _common(r)
    _server_args(r)
    r.add_argument("--episodes", type=int, default=1)
    r.add_argument("--out", default=None, help="write the report (and GIF) here")

    e = sub.add_parser("eval", help="success table (JSON + Markdown) and a GIF of rollouts")
    _common(e)
    _server_args(e)
    e.add_argument("--episodes", type=int, required=True)
    e.add_argument("--policy", default="server", choices=["server", "expert"])
    e.add_argument("--out", default=None, help="report directory (default reports/sim/TASK-SPLIT)")
    e.add_argument("--gif-episodes", type=int, default=4)
    e.add_argument("--gif-every", type=int, default=2, help="GIF frame every k replans/steps")
    e.add_argument(
        "--no-render",
        action="store_true",
        help="expert only: physics without cameras (no GIF), for measuring success cheaply",
    )
    e.add_argument("--workers", type=int, default=1, help="expert only: parallel processes")
    e.add_argument(
        "--oracle-images",
        action="store_true",
        help="privileged, for the ablation's upper bound: send each camera's part labels "
        "coded as colour (gendp_sim.labels.oracle_image) instead of its colour image",
    )

    lf = sub.add_parser(
        "labelled-frames",
        help="colour, depth and part labels of expert episodes to npz (descriptor training)",
    )
    _common(lf)
    lf.add_argument("--episodes", type=int, required=True)
    lf.add_argument("--steps", type=int, nargs="+", default=[0, 60, 120], help="expert steps")
    lf.add_argument("--out", required=True, help="output .npz")

    g = sub.add_parser("gallery", help="PNG grid of train and unseen instances, one camera")
    g.add_argument("--task", required=True, choices=sorted(TASKS))
    g.add_argument("--out", required=True)
    g.add_argument("--cols", type=int, default=6)
    g.add_argument("--rows-per-split", type=int, default=2)
    return parser


def _collect(args: argparse.Namespace) -> int:
    from gendp_sim.collect import CollectConfig, CollectionShort, collect

    faults = {}
    for spec in args.inject_fault:
        seed, _, kind = spec.partition(":")
        if kind not in ("raise", "exit") or not seed.lstrip("-").isdigit():
            print(f"--inject-fault {spec!r}: want SEED:raise or SEED:exit", file=sys.stderr)
            return 2
        faults[int(seed)] = kind

    cfg = CollectConfig(
        task=args.task,
        out=args.out,
        split=args.split,
        width=args.width or 640,
        height=args.height or 480,
        action_space=args.action_space,
        record_every=args.record_every,
        keep_failures=args.keep_failures,
        color_codec=args.color_codec,
        faults=faults,
        labels=args.labels,
        cameras=args.cameras,
    )
    try:
        results = collect(
            cfg, args.episodes, args.workers, args.seed_start, args.resume, args.max_attempts
        )
    except (FileExistsError, CollectionShort) as e:
        print(f"gendp-sim collect: {e}", file=sys.stderr)
        return 1
    summary = {
        "takes": len(results),
        "kept": sum(r.status == "kept" for r in results),
        "successes": sum(r.success for r in results),
        **{k: [r.seed for r in results if r.status == k] for k in ("failed", "error", "crashed")},
    }
    print(json.dumps(summary))
    return 0


def _rollouts(args: argparse.Namespace, policy: str) -> list:
    from gendp_sim.env import SimEnv
    from gendp_sim.rollout import run_async_policy_rollout, run_policy_rollout

    seeds = range(args.seed_start, args.seed_start + args.episodes)
    gif_every = getattr(args, "gif_every", 2)
    gif_eps = getattr(args, "gif_episodes", 4)
    if policy == "expert":
        return _expert_rollouts(args, list(seeds), gif_every, gif_eps)
    from gendp_client.policy_client import PolicyClient
    from gendp_client.session import SessionConfig, open_session

    if args.execution in ("rtc", "inpaint") and args.mode != "async":
        raise SystemExit(f"--execution {args.execution}: with --mode async only")
    cfg = SessionConfig.from_env()
    if args.connect:
        cfg = cfg.model_copy(update={"connect": args.connect})
    results = []
    with open_session(cfg) as session:
        client = PolicyClient(session, args.robot_id, server_id=args.server_id)
        try:
            info = client.connect(timeout_s=args.connect_timeout)
            if args.mode == "async":
                from gendp_client.scheduling import check_prefix_mode

                try:
                    check_prefix_mode(info, args.execution)
                except ValueError as e:
                    raise SystemExit(f"gendp-sim: {e}") from None
            h, w = info.image_size
            try:
                specs = camera_specs(args.cameras, info.cameras)
            except ValueError as e:
                raise SystemExit(f"gendp-sim: server {info.server_id}: {e}") from None
            env = SimEnv(args.task, args.width or w, args.height or h, robot_id=args.robot_id,
                         cameras=specs,
                         oracle_images=getattr(args, "oracle_images", False))  # fmt: skip
            for i, s in enumerate(seeds):
                every = gif_every if i < gif_eps else 0
                if args.mode == "async":
                    r, stats = run_async_policy_rollout(
                        env, client, s, args.split, args.real_time_factor, args.execution,
                        args.expiry, every, args.max_steps, args.requests, args.early_end,
                        getattr(args, "tail", True),
                    )  # fmt: skip
                    args.async_stats.append(stats)
                    line = {**_episode_line(r), "mode": "async", **stats.summary()}
                else:
                    r = run_policy_rollout(
                        env, client, s, args.split, args.execution, args.infer_timeout,
                        every, args.max_steps, args.replan_steps, args.early_end,
                    )  # fmt: skip
                    line = {**_episode_line(r), "mode": "sync", "execution": args.execution}
                print(json.dumps(line), flush=True)
                results.append(r)
        finally:
            client.close()
    return results


def _episode_line(r) -> dict:
    """The per-episode log line: it names the check its ``success`` is."""
    return {
        "seed": r.seed,
        "check": "strict",
        "success": r.success,
        "gendp_criterion": r.gendp_criterion,
        "steps": r.steps,
        "steps_to_success": r.steps_to_success,
        "milestones": r.milestones,
    }


def _expert_worker(job: tuple) -> list:
    from gendp_sim.env import SimEnv
    from gendp_sim.rollout import run_expert_rollout

    task, split, seeds, render, width, height = job
    env = SimEnv(task, width, height, render=render)
    out = []
    for s in seeds:
        r = run_expert_rollout(env, s, split)
        print(json.dumps(_episode_line(r)), flush=True)
        out.append(r)
    return out


def _expert_rollouts(args: argparse.Namespace, seeds: list[int], gif_every: int, gif_eps: int):
    from gendp_sim.env import SimEnv
    from gendp_sim.rollout import run_expert_rollout

    render = not args.no_render
    width, height = args.width or 320, args.height or 240
    if args.workers > 1:
        import multiprocessing as mp

        k = args.workers
        jobs = [(args.task, args.split, seeds[i::k], render, width, height) for i in range(k)]
        with mp.get_context("spawn").Pool(k) as pool:
            parts = pool.map(_expert_worker, jobs)
        return sorted((r for part in parts for r in part), key=lambda r: r.seed)
    env = SimEnv(args.task, width, height, render=render)
    results = []
    for i, s in enumerate(seeds):
        every = gif_every * 2 if (render and i < gif_eps) else 0
        results.append(run_expert_rollout(env, s, args.split, every))
        print(json.dumps(_episode_line(results[-1])), flush=True)
    return results


def _report(args: argparse.Namespace, results: list, default_out: str | None) -> int:
    from gendp_sim.evaluate import async_summary, markdown_table, success_table, write_report
    from gendp_sim.tasks.base import split_name

    table = success_table(args.task, split_name(args.split), results)
    table["mode"] = (
        getattr(args, "mode", "sync") if getattr(args, "policy", "server") != "expert" else "expert"
    )
    if table["mode"] != "expert":
        table["execution"] = args.execution
    if getattr(args, "async_stats", None):
        table["async"] = async_summary(args.async_stats)
    if getattr(args, "oracle_images", False):
        table["oracle_images"] = True  # privileged: the cameras sent coded part labels
    out = args.out or default_out
    if out:
        paths = write_report(Path(out), table, results, getattr(args, "gif_episodes", 4))
        table["files"] = {k: str(v) for k, v in paths.items()}
    print(markdown_table(table))
    print(json.dumps(table))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.async_stats = []
    if args.command == "collect":
        return _collect(args)
    if args.command == "labelled-frames":
        from gendp_sim.labelled_frames import render_labelled_frames, write_labelled_frames

        seeds = list(range(args.seed_start, args.seed_start + args.episodes))
        arrays = render_labelled_frames(
            args.task, args.split, seeds, args.steps, args.width or 320, args.height or 240
        )
        out = write_labelled_frames(args.out, arrays)
        print(f"wrote {len(arrays['color'])} labelled images ({args.task}, {args.split}) to {out}")
        return 0
    if args.command == "gallery":
        from gendp_sim.gallery import write_gallery

        path = write_gallery(
            args.task, Path(args.out), rows_per_split=args.rows_per_split, cols=args.cols
        )
        print(path)
        return 0
    if args.command == "run":
        return _report(args, _rollouts(args, "server"), None)
    default = f"reports/sim/{args.task}-{args.split}-{args.policy}"
    return _report(args, _rollouts(args, args.policy), default)


if __name__ == "__main__":
    sys.exit(main())
