"""``gendp-train``: train a policy from an episode store, or inspect a checkpoint.

gendp-train --dataset STORE --config tiny|small|gendp|FILE --out DIR [--resume]
gendp-train inspect DIR

Several GPUs or machines: the same command under ``torchrun``, e.g.
torchrun --nproc-per-node 4 -m gendp_server.training.cli --dataset ... (docs/training.md).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# Before torch loads its OpenMP runtime: its threads spin-wait by default, and with anything
# else on the cores a training crawls (measured on 2 cores beside another training: under
# 1000 steps in 64 CPU-minutes spinning, 1.5 steps/s passive). A value the user sets wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from gendp_server.policy.checkpoint import CheckpointError  # noqa: E402


def _inspect(argv: list[str]) -> int:
    from gendp_server.policy.summary import describe_checkpoint

    ap = argparse.ArgumentParser(prog="gendp-train inspect", description="print a checkpoint")
    ap.add_argument("checkpoint", type=Path)
    args = ap.parse_args(argv)
    from gendp_server.policy.loaded import load_checkpoint

    try:
        print(describe_checkpoint(args.checkpoint))
        load_checkpoint(args.checkpoint)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def _train(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="gendp-train", description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True, type=Path, help="episode store directory")
    ap.add_argument("--config", required=True, help="preset name (tiny, small, gendp) or YAML/JSON")
    ap.add_argument("--out", required=True, type=Path, help="run directory")
    ap.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    ap.add_argument(
        "--cache-dir", type=Path, default=None, help="field cache (default STORE.field_cache)"
    )
    ap.add_argument("--device", default=None, help="auto, cpu, cuda, cuda:1 ...")
    ap.add_argument("--steps", type=int, default=None, help="override num_steps")
    ap.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="wall-clock budget: stop after the step that passes it, save, resumable",
    )
    ap.add_argument("--grad-accum-steps", type=int, default=None, help="override grad_accum_steps")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from gendp_protocols.episodes import EpisodeStore

    from gendp_server.memory import keep_freed_memory

    keep_freed_memory()  # every step allocates the same large activations

    from gendp_server.training.config import load_train_config
    from gendp_server.training.distributed import init_from_env, shutdown
    from gendp_server.training.from_store import default_cache_dir, load_store_data
    from gendp_server.training.trainer import train

    overrides = {}
    if args.device:
        overrides["device"] = args.device
    if args.steps:
        overrides["num_steps"] = args.steps
    if args.max_minutes is not None:
        overrides["max_minutes"] = args.max_minutes
    if args.grad_accum_steps is not None:
        overrides["grad_accum_steps"] = args.grad_accum_steps
    cfg = load_train_config(args.config, **overrides)
    if not args.dataset.exists():
        print(f"error: --dataset {args.dataset} does not exist", file=sys.stderr)
        return 2
    ctx = init_from_env(cfg.device)
    try:
        store = EpisodeStore(args.dataset, mode="r")
        cache_dir = args.cache_dir or default_cache_dir(args.dataset)
        # the field cache is filled by rank 0 alone; the others read it once it is complete
        if not ctx.is_main:
            ctx.barrier()
        data, stats = load_store_data(
            store, cfg, cache_dir, progress=not args.no_progress and ctx.is_main
        )
        if ctx.is_main:
            ctx.barrier()
            print(
                f"dataset {args.dataset}: {len(data.episodes)} episodes, "
                f"{sum(e.length for e in data.episodes)} frames; field cache {cache_dir} "
                f"({stats['hits']} cached, {stats['computed']} computed)"
                + (f"; {ctx.world_size} processes" if ctx.distributed else "")
            )
        result = train(
            cfg,
            data,
            args.out,
            resume=args.resume,
            progress=not args.no_progress,
            dist_ctx=ctx,
        )
    finally:
        shutdown(ctx)
    if ctx.is_main:
        stop = (
            " (stopped by --max-minutes; continue with --resume)" if result.stopped_by_time else ""
        )
        print(f"checkpoint: {result.checkpoint} (step {result.step}){stop}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "inspect":
        return _inspect(argv[1:])
    if argv and argv[0] == "train":
        argv = argv[1:]
    return _train(argv)


if __name__ == "__main__":
    sys.exit(main())
