"""``gendp-rehearsal``: ``gendp-robot``'s bring-up and commands on the simulated ALOHA.

    gendp-rehearsal --workdir runs/rig checklist                 # check, grippers, board, record, stop
    gendp-rehearsal --workdir runs/rig record-episodes --episodes 20   # seeds 0..19, teleop
    gendp-rehearsal --workdir runs/rig evaluate --connect tcp/127.0.0.1:7447 --episodes 20
    gendp-rehearsal --workdir runs/rig robot -- check --seconds 3
    gendp-rehearsal --workdir runs/rig robot -- record --task insert_pencil --duration 60
    gendp-rehearsal --workdir runs/rig robot -- run --connect tcp/127.0.0.1:7447 --duration 20

``robot -- ARGS`` is ``gendp-robot --config WORKDIR/robot.yaml ARGS`` with the drivers on
the simulated rig; ``record`` gets the scripted operator at the leaders.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from gendp_client.scheduling import EXECUTION_MODES


def _world(args: argparse.Namespace):
    from gendp_sim.cameras import default_rig

    from gendp_rehearsal.world import SimWorld

    return SimWorld(
        args.task,
        seed=args.seed,
        split=args.split,
        width=args.width,
        height=args.height,
        cameras=default_rig()[: args.cameras],
        rtf=args.rtf,
    )


def checklist(rehearsal, task: str, seconds: float = 3.0) -> dict:
    """The bring-up checklist's rehearsable steps in order; a dict of what each gave."""
    from gendp_protocols.episodes import EpisodeStore
    from gendp_robot.config import SLEEP_POSE_RAD, RobotConfig

    out: dict = {"steps": {}}
    t = time.monotonic()

    def step(name: str, argv: list[str], **kw) -> None:
        nonlocal t
        rc = rehearsal.robot(argv, **kw)
        out["steps"][name] = {"rc": rc, "seconds": round(time.monotonic() - t, 2)}
        t = time.monotonic()
        if rc != 0:
            raise SystemExit(f"rehearsal: {name} failed (exit {rc})")

    check_json = rehearsal.workdir / "check.json"
    step("check", ["check", "--seconds", str(seconds), "--json", str(check_json)])
    out["check"] = json.loads(check_json.read_text())["control_loop"]
    step("calibrate-grippers", ["calibrate-grippers", "--sample-s", "0.5"])
    if rehearsal.world.env.width >= 320:
        out["board_calibration"] = rehearsal.calibrate_cameras(touch_points=4)
        out["steps"]["calibrate (board)"] = {"seconds": round(time.monotonic() - t, 2)}
        t = time.monotonic()
    else:
        out["board_calibration"] = "skipped: renders under 320 px wide are too small for it"
    cfg = RobotConfig.load(rehearsal.config_path)
    out["grippers"] = {
        a.name: {"puppet": a.puppet_gripper.model_dump(), "leader": a.leader_gripper.model_dump()}
        for a in cfg.arms
    }
    n_before = len(EpisodeStore(cfg.episode_store).episodes())
    step(
        "record + safe stop",
        ["record", "--task", task, "--duration", "180"],
        before_run=lambda op: op.teleop(after="x"),
    )
    take = rehearsal.operator.take
    episodes = EpisodeStore(cfg.episode_store, mode="r").episodes()[n_before:]
    out["episodes"] = [{"length": e.length, "success": e.success} for e in episodes]
    out["operator"] = {"success": take.success, "milestones": sorted(take.reached)}
    import numpy as np

    q = rehearsal.rig.sim_joints()[:, :6]
    out["sleep_pose_error_rad"] = float(np.abs(q - np.asarray(SLEEP_POSE_RAD)).max())
    step("check again", ["check", "--seconds", "1"])
    w = rehearsal.world
    out["sim"] = {"rtf": round(w.achieved_rtf(), 3), "slipped_s": round(w.slipped_s, 2)}
    return out


def _evaluate(rehearsal, args: argparse.Namespace) -> int:
    from gendp_client.session import SessionConfig

    from gendp_rehearsal.evaluate import evaluate

    cfg = rehearsal.config()
    cfg.zenoh = SessionConfig(
        mode="peer", connect=list(args.connect), multicast_scouting=False, gossip_scouting=False
    )
    cfg.dump(rehearsal.config_path)
    first = args.seed if args.first_seed is None else args.first_seed
    seeds = list(range(first, first + args.episodes))
    t0 = time.monotonic()
    table = evaluate(
        rehearsal,
        args.task,
        seeds,
        args.split,
        args.duration,
        args.out,
        args.connect_timeout,
        execution=args.execution,
    )
    s, g = table["success"], table["gendp_criterion"]
    print(
        f"{table['episodes']} episodes in {time.monotonic() - t0:.0f} s: strict "
        f"{s['successes']}/{s['n']}, GenDP's criterion {g['successes']}/{g['n']}; "
        f"report {args.out / 'REPORT.md'}"
    )
    return 0 if not table["failed_runs"] else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="gendp-rehearsal", description=__doc__.split("\n")[0])
    p.add_argument("--workdir", type=Path, required=True, help="robot.yaml, calibration, episodes")
    p.add_argument("--task", default="insert_pencil")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="train")
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--cameras", type=int, default=4, help="the first N of the sim's rig")
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--rtf", type=float, default=1.0, help="simulated s per wall s")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("checklist", help="the bring-up checklist's rehearsable steps")
    e = sub.add_parser("record-episodes", help="N teleop episodes (one record session each)")
    e.add_argument("--episodes", type=int, default=1)
    e.add_argument("--first-seed", type=int, help="default: --seed")
    e.add_argument(
        "--pace",
        type=float,
        default=1.5,
        help="the operator plays the expert this many times slower than its 25 Hz script "
        "(1.5: a person's pace, inside the bridge's 2.5 rad/s step limit; 1: the expert's)",
    )
    v = sub.add_parser(
        "evaluate", help="closed loop: one `gendp-robot run` per seed, judged by the task"
    )
    v.add_argument("--connect", nargs="+", required=True, help="the server's zenoh endpoint(s)")
    v.add_argument("--episodes", type=int, default=20)
    v.add_argument("--first-seed", type=int, help="default: --seed")
    v.add_argument("--duration", type=float, default=16.0, help="seconds per episode")
    v.add_argument("--connect-timeout", type=float, default=60.0)
    v.add_argument("--out", type=Path, required=True, help="report directory")
    v.add_argument(
        "--execution",
        choices=EXECUTION_MODES,
        help="gendp-robot run --execution (rtc / inpaint: real-time chunking; the server "
        "must serve that --prefix-mode); default: the rig config's control.scheduler_mode",
    )
    r = sub.add_parser("robot", help="one gendp-robot command on the simulated rig")
    r.add_argument("robot_args", nargs=argparse.REMAINDER)
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from gendp_rehearsal.session import Rehearsal

    world = _world(args)
    world.start()
    try:
        rehearsal = Rehearsal(world, args.workdir, fps=args.fps)
        if args.command == "checklist":
            t0 = time.monotonic()
            result = checklist(rehearsal, args.task)
            result["total_s"] = round(time.monotonic() - t0, 1)
            (args.workdir / "checklist.json").write_text(json.dumps(result, indent=2))
            print(json.dumps(result, indent=2))
            return 0
        if args.command == "record-episodes":
            first = args.seed if args.first_seed is None else args.first_seed
            seeds = list(range(first, first + args.episodes))
            t0 = time.monotonic()
            rows = rehearsal.record_episodes(args.task, seeds, args.split, pace=args.pace)
            ok = sum(bool(r["success"]) for r in rows)
            for r in rows:
                print(
                    f"seed {r['seed']}: {r['length']} steps, success {r['success']}, "
                    f"milestones {r['milestones']}"
                )
            print(
                f"{len(rows)} episodes in {time.monotonic() - t0:.0f} s, {ok} judged successful "
                f"by the operator (strict end state); sim episodes in "
                f"{args.workdir / 'sim_episodes.jsonl'}"
            )
            return 0 if all(r["rc"] == 0 for r in rows) else 1
        if args.command == "evaluate":
            return _evaluate(rehearsal, args)
        robot_args = [a for a in args.robot_args if a != "--"] or ["check"]
        before = None
        if robot_args[0] == "record":
            before = lambda op: op.teleop(after="x")  # noqa: E731
        rc = rehearsal.robot(robot_args, before_run=before)
        if robot_args[0] == "run":  # the task's own verdict on the scene the policy left
            print(f"end state ({args.task}, seed {args.seed}): {world.judge_end_state()}")
        return rc
    finally:
        world.stop()


if __name__ == "__main__":
    sys.exit(main())
