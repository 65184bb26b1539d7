"""How well the insert_pencil expert aims, through either source of demonstrations: how far
(mm, in the table's plane) the pencil's lower end is from the hole's centre when the
expert first opens the gripper after the grasp, read from the simulator's own poses.

    .venv/bin/python scripts/expert_aim.py --source sim --seeds 8   # gendp-sim collect's stepping
    .venv/bin/python scripts/expert_aim.py --source rig --seeds 8   # the operator, gendp-robot record

``sim``: the expert's ee-pose actions stepped as ``gendp-sim collect`` steps them
(``--delay N``: each action reaching the arm N steps late, an arm trailing its plan
further). ``rig``: the scripted operator plays the expert at the leaders of the simulated
ALOHA and ``gendp-robot record`` records it (one camera at 160x120: the pictures do not
matter here), exactly as ``gendp-rehearsal record-episodes --pace 1`` does; a thread
watches the scene for the release. Prints each seed's miss and their mean.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rehearsal_compare import CLOSED  # noqa: E402  (a gripper command below it is closed)


def lower_end_miss(task: Any) -> np.ndarray:
    """(2,) m: the pencil's lower end minus the hole's centre, in the table's plane (world
    axes), from the task's own :meth:`InsertPencil.lower_end_in_sharpener`."""
    from gendp_sim.tasks.base import entity_pose

    R = entity_pose(task.sharpener)[:3, :3]
    return (R @ task.lower_end_in_sharpener())[:2]


def sim_miss(env: Any, seed: int, delay: int = 0) -> np.ndarray:
    """The expert stepped as the collector steps it (each action ``delay`` steps late):
    :func:`lower_end_miss` at its first open command after the grasp."""
    env.reset(seed, "train")
    queue: deque = deque()
    closed = False
    for action in env.task.expert():
        grip = float(np.asarray(action).ravel()[-1])
        closed |= grip < CLOSED
        if closed and grip >= CLOSED:
            return lower_end_miss(env.task)
        queue.append(action)
        env.step(queue.popleft() if len(queue) > delay else queue[0], "ee_pose")
    raise RuntimeError(f"seed {seed}: the expert never let go")


def rig_misses(seeds: list[int], rtf: float) -> dict[int, np.ndarray]:
    """The operator's takes through ``gendp-robot record``: :func:`lower_end_miss` when
    the puppet's gripper target first opens with the pencil lifted."""
    from gendp_rehearsal.session import Rehearsal
    from gendp_rehearsal.world import SimWorld
    from gendp_sim.cameras import default_rig
    from gendp_sim.tasks.base import entity_pose

    world = SimWorld(
        "insert_pencil", seed=seeds[0], split="train", width=160, height=120,
        cameras=default_rig()[:1], rtf=rtf,
    )  # fmt: skip
    out: dict[int, np.ndarray] = {}
    done = threading.Event()

    def watch() -> None:
        closed: dict[int, bool] = {}
        while not done.is_set():
            with world.lock:
                seed, task = world.env.seed, world.task
                grip = float(world.target(0)[6])
                lifted = entity_pose(task.pencil)[2, 3] > task.instance.pencil.radius + 0.03
                if grip < CLOSED and lifted:  # the grasp (the ceremony's close is not lifted)
                    closed[seed] = True
                elif closed.get(seed) and grip >= CLOSED and seed not in out:
                    out[seed] = lower_end_miss(task)
            time.sleep(0.002)

    world.start()
    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            rows = Rehearsal(world, Path(tmp), fps=25).record_episodes(
                "insert_pencil", seeds, "train", pace=1.0
            )
        failed = [r["seed"] for r in rows if not r["success"]]
        if failed:
            print(f"the operator judged seeds {failed} failed", file=sys.stderr)
    finally:
        done.set()
        watcher.join(1.0)
        world.stop()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", choices=("sim", "rig"), required=True)
    ap.add_argument("--seeds", type=int, default=8, help="seeds 0..N-1 of the train split")
    ap.add_argument("--delay", type=int, default=0, help="sim: actions reach the arm N steps late")
    ap.add_argument("--rtf", type=float, default=0.5, help="rig: the real-time factor")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)  # the bridge's own clamps and prompts
    seeds = list(range(args.seeds))
    if args.source == "sim":
        from gendp_sim.env import SimEnv

        env = SimEnv("insert_pencil", render=False)
        misses = {s: sim_miss(env, s, args.delay) for s in seeds}
    else:
        misses = rig_misses(seeds, args.rtf)
    for seed, m in misses.items():
        print(f"seed {seed}: lower end - hole centre {1e3 * m[0]:+.2f}, {1e3 * m[1]:+.2f} mm")
    d = 1e3 * np.array(list(misses.values()))
    print(
        f"{args.source}: {len(d)} takes, miss {np.linalg.norm(d, axis=1).mean():.2f} mm on "
        f"average (mean {d[:, 0].mean():+.2f}, {d[:, 1].mean():+.2f} mm; spread "
        f"{d[:, 0].std():.2f}, {d[:, 1].std():.2f} mm)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
