"""A simulated rollout in the GenDP view: SAPIEN frames, the expert's plan as chunks.

Runs ``gendp_sim``'s scripted expert on a task, observes every few control steps, and
records each observation plus an ActionChunk holding the expert's next 16 ee_pose
actions (a stand-in for a policy's prediction: no server or checkpoint needed) with
:class:`gendp_view.rollout.RolloutRecording`, then renders a PNG of the view headless.

    .venv/bin/python viewer/examples/sim_rollout.py --out reports/viewer/sim_rollout

Needs gendp-sim installed (this example is not part of the gendp_view package).
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import numpy as np
from gendp_protocols.messages import ActionChunk
from gendp_sim.env import SimEnv
from gendp_sim.scene import CONTROL_DT
from gendp_view.rollout import RolloutRecording
from gendp_view.screenshot import screenshot_rrd
from tqdm import tqdm


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="insert_pencil")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=120, help="control steps to run")
    ap.add_argument("--every", type=int, default=8, help="observe every N control steps")
    ap.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    ap.add_argument("--out", default="reports/viewer/sim_rollout")
    args = ap.parse_args()
    out = Path(args.out)
    env = SimEnv(args.task, width=args.size[0], height=args.size[1])
    env.reset(args.seed)
    plan = np.stack(list(itertools.islice(env.task.expert(), args.steps + 16)))  # (T, D)
    with RolloutRecording(out.with_suffix(".rrd"), name=f"{args.task} seed {args.seed}") as view:
        for step in tqdm(range(args.steps), desc="rollout", unit="step"):
            if step % args.every == 0:
                t_render = time.perf_counter()
                obs = env.observe()
                view.observation(obs)
                render_ms = (time.perf_counter() - t_render) * 1e3
                view.chunk(
                    ActionChunk(
                        robot_id=obs.robot_id,
                        episode_id=obs.episode_id,
                        obs_seq=obs.seq,
                        obs_capture_time_ns=obs.capture_time_ns,
                        start_time_ns=obs.capture_time_ns,
                        dt=CONTROL_DT,
                        actions=plan[step : step + 16].astype(np.float32),
                        action_space="ee_pose",
                        server_id="scripted-expert",
                        timings={"render": render_ms},
                    )
                )
            env.step(plan[step], "ee_pose")
        view.finish(env.success(), note=f"{args.steps} steps")
    png = screenshot_rrd(out.with_suffix(".rrd"), out.with_suffix(".png"))
    print(f"wrote {out.with_suffix('.rrd')} and {png}")


if __name__ == "__main__":
    main()
