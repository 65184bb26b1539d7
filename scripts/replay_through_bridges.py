"""Known-good actions through both bridges: is the task lost on the way from chunk to joint?

    .venv/bin/python scripts/replay_through_bridges.py --task insert_pencil --episodes 20

A closed-loop figure mixes how good the policy's chunks are with what the bridge does with
them. Here a real server (this process, zenoh on loopback) serves
:class:`gendp_server.service.replay.ReplayPipeline`: each observation is answered with the
stored actions of the sim-collected demonstration of the same seed (they did the task),
timed from the episode's first observation, through the same protocol, request cadence and
scheduler as a policy's chunks. Then, for the same seeds:

- ``sim-async``: ``gendp-sim eval --mode async --real-time-factor 1`` (the sim bridge);
- ``robot``: ``gendp-rehearsal evaluate``: ``gendp-robot run`` on the simulated ALOHA (the
  robot bridge's capture threads, gate, scheduler, limiter, 50 Hz executor, Dynamixel
  packets and servo model);

each judged by the task's strict check and GenDP's criterion, as the rehearsal's
evaluations are (``scripts/rehearsal_compare.py``, whose commands these are). A bridge that
executes chunks faithfully redoes the demonstrations; the difference between the two rows is
what the bridge's own path costs, with the policy taken out. ``--inject-delay-ms`` delays
every reply (the served experiment setting). Both bridges run in real time: the replay is
timed by capture times, which the synchronous eval stamps with the wall clock, so it is not
one of the rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import demo  # noqa: E402  (scripts/demo.py: run, free_port, log)
import rehearsal_compare as rc  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("sim-async", "robot")


def replay_server(checkpoint: Path, store: Path, indices: list[int], port: int, delay_ms: float):
    """A started in-process server replaying ``indices`` of ``store`` with the spec (cameras,
    image size, horizons, dt) of ``checkpoint``."""
    from gendp_client.session import loopback
    from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
    from gendp_server.service.config import ServerSettings
    from gendp_server.service.replay import ReplayPipeline, replay_spec
    from gendp_server.service.server import build_service

    spec = replay_spec(CheckpointPipeline.load(checkpoint, "cpu").spec, store)
    pipeline = ReplayPipeline.from_store(store, spec, indices)
    settings = ServerSettings(
        checkpoint=checkpoint,
        server_id="replay",
        device="cpu",
        zenoh=loopback(port, listen=True),
        grpc_port=None,
        metrics_port=None,
        warmup_iterations=1,
        inject_delay_ms=delay_ms,
    )
    server = build_service(settings, pipeline)
    server.start()
    return server, pipeline


def seed_of(s, store: Path, index: int) -> int | None:
    """The sim seed of a stored episode: its meta's (``gendp-sim collect``), else the
    rehearsal's ``sim_episodes.jsonl`` beside the store (``gendp-robot record`` on the rig
    stores what the robot saw, not the simulation's seed)."""
    info = s.info(index)
    if info.meta.get("seed") is not None:
        return int(info.meta["seed"])
    sidecar = store.parent / "sim_episodes.jsonl"
    if sidecar.exists():
        for line in sidecar.read_text().splitlines():
            row = json.loads(line)
            if row.get("episode_id") == info.episode_id:
                return int(row["seed"])
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="insert_pencil", choices=["insert_pencil", "hang_mug"])
    ap.add_argument("--episodes", type=int, default=20, help="stored episodes 0..N-1 replayed")
    ap.add_argument("--store", type=Path, default=None, help="default REHEARSAL/sim_collect.zarr")
    ap.add_argument(
        "--checkpoint", type=Path, default=None, help="its spec; default REHEARSAL/train-sim"
    )
    ap.add_argument("--rehearsal", type=Path, default=None, help="default reports/rehearsal/TASK")
    ap.add_argument("--out", type=Path, default=None, help="default REHEARSAL/replay")
    ap.add_argument(
        "--label",
        default="sim",
        help="names the outputs (LABEL-KIND[-delayMS]); rig for a rig store",
    )
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    ap.add_argument("--inject-delay-ms", type=float, default=0.0)
    ap.add_argument("--duration", type=float, default=16.0, help="seconds per episode")
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--fps", type=int, default=30, help="the rig's cameras")
    args = ap.parse_args()
    base = (args.rehearsal or ROOT / "reports" / "rehearsal" / args.task).resolve()
    store = (args.store or base / "sim_collect.zarr").resolve()
    ckpt = (args.checkpoint or base / "train-sim" / "checkpoint").resolve()
    out = (args.out or base / "replay").resolve()
    out.mkdir(parents=True, exist_ok=True)

    from gendp_protocols.episodes import EpisodeStore

    s = EpisodeStore(store, mode="r")
    indices = list(range(args.episodes))
    seeds = [seed_of(s, store, i) for i in indices]
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise SystemExit(f"{store}: episodes 0..{args.episodes - 1} have seeds {seeds}, not a run")
    # rehearsal_compare's commands, on the stored seeds
    ns = argparse.Namespace(
        task=args.task, eval_episodes=args.episodes, duration=args.duration, out=out,
        cameras=args.cameras, width=args.width, height=args.height, fps=args.fps,
    )  # fmt: skip
    tag = f"-delay{args.inject_delay_ms:g}" if args.inject_delay_ms else ""
    results = {}
    timings: dict[str, float] = {}
    for kind in args.kinds:
        port = demo.free_port()
        server, pipeline = replay_server(ckpt, store, indices, port, args.inject_delay_ms)
        dest = out / f"{args.label}-{kind}{tag}"
        try:
            demo.run(rc.eval_command(ns, kind, port, dest, first_seed=seeds[0]),
                     f"replay {kind}", timings, None)  # fmt: skip
        finally:
            server.stop()
        table = json.loads((dest / "success.json").read_text())
        results[kind] = {
            "strict": table["success"],
            "gendp": table["gendp_criterion"],
            "milestones": {k: v["successes"] for k, v in table.get("milestones", {}).items()},
            "episodes_served": dict(pipeline.assigned),
        }
        demo.log(f"replay {kind}: {rc.pct(table['success'])} strict, "
                 f"{rc.pct(table['gendp_criterion'])} GenDP; milestones "
                 f"{results[kind]['milestones']}")  # fmt: skip
    summary = {
        "store": rc.rel(store),
        "seeds": seeds,
        "inject_delay_ms": args.inject_delay_ms,
        "results": results,
        "timings_s": timings,
    }
    (out / f"{args.label}{tag}.json").write_text(json.dumps(summary, indent=2))
    time.sleep(0.1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
