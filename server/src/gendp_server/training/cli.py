"""``gendp-train``: train a policy from an episode store, or inspect a checkpoint.

gendp-train --dataset STORE --config tiny|small|gendp|FILE --out DIR [--resume]
gendp-train inspect DIR
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gendp_server.policy.checkpoint import CheckpointError


def _inspect(argv: list[str]) -> int:
    from gendp_server.policy.summary import describe_checkpoint

    ap = argparse.ArgumentParser(prog="gendp-train inspect", description="print a checkpoint")
    ap.add_argument("checkpoint", type=Path)
    args = ap.parse_args(argv)
    from gendp_server.policy.checkpoint import load_checkpoint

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
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from gendp_protocols.episodes import EpisodeStore

    from gendp_server.training.config import load_train_config
    from gendp_server.training.from_store import default_cache_dir, load_store_data
    from gendp_server.training.trainer import train

    overrides = {}
    if args.device:
        overrides["device"] = args.device
    if args.steps:
        overrides["num_steps"] = args.steps
    cfg = load_train_config(args.config, **overrides)
    if not args.dataset.exists():
        print(f"error: --dataset {args.dataset} does not exist", file=sys.stderr)
        return 2
    store = EpisodeStore(args.dataset, mode="r")
    cache_dir = args.cache_dir or default_cache_dir(args.dataset)
    data, stats = load_store_data(store, cfg, cache_dir, progress=not args.no_progress)
    print(
        f"dataset {args.dataset}: {len(data.episodes)} episodes, "
        f"{sum(e.length for e in data.episodes)} frames; field cache {cache_dir} "
        f"({stats['hits']} cached, {stats['computed']} computed)"
    )
    result = train(cfg, data, args.out, resume=args.resume, progress=not args.no_progress)
    print(f"checkpoint: {result.checkpoint} (step {result.step})")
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
