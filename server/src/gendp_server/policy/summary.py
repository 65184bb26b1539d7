"""A human-readable summary of a checkpoint directory (``gendp-train inspect DIR``)."""

from __future__ import annotations

import os
from pathlib import Path

from gendp_server.policy.checkpoint import (
    MODEL_FILE,
    CheckpointError,
    read_checkpoint_config,
    sha256_file,
)
from gendp_server.policy.loaded import load_checkpoint


def _count(module: object) -> str:
    n = sum(p.numel() for p in module.parameters())  # type: ignore[attr-defined]
    return f"{n / 1e6:.2f}M" if n >= 1e5 else f"{n / 1e3:.1f}k"


def describe_checkpoint(path: str | os.PathLike[str]) -> str:
    """Lines describing the checkpoint; raises `CheckpointError` if it does not load."""
    d = Path(path)
    cfg = read_checkpoint_config(d)
    p = cfg.policy
    lines = [f"checkpoint {d}", f"  format            {cfg.format} v{cfg.format_version}"]
    files = sorted(f for f in d.iterdir() if f.is_file())
    for f in files:
        lines.append(f"  file              {f.name:26s} {f.stat().st_size / 1e6:9.3f} MB")
    ok = sha256_file(d / MODEL_FILE) == cfg.model_sha256 if (d / MODEL_FILE).is_file() else False
    lines.append(f"  model sha256      {cfg.model_sha256[:16]}... {'OK' if ok else 'MISMATCH'}")
    lines += [
        f"  action space      {p.action_space} (D={p.action_dim}, {p.num_arms} arm(s))",
        f"  horizons          horizon={p.horizon} obs_horizon={p.obs_horizon} "
        f"n_action_steps={p.n_action_steps} (executed from index {p.obs_horizon - 1})",
        f"  timing            dt={p.dt}s obs_interval={p.obs_interval_s}s",
        f"  input             (B, {p.obs_horizon}, K={p.num_points}, 3+{p.num_fields})",
        f"  encoder           {p.encoder.model_dump()}",
        f"  denoiser          {p.denoiser.model_dump()}",
        f"  noise             {p.noise.model_dump()}",
        f"  cameras           {cfg.cameras} image (H, W)={tuple(cfg.image_size)}",
    ]
    if cfg.references is not None:
        lines.append(f"  references        {cfg.references.names} (dim {cfg.references.dim})")
    else:
        lines.append("  references        none")
    lines.append(f"  fields            {cfg.fields}")
    lo, hi = cfg.normalizer["input_min"], cfg.normalizer["input_max"]
    rng = ", ".join(f"[{a:.3g},{b:.3g}]" for a, b in zip(lo, hi))
    lines.append(f"  normalizer        {cfg.normalizer.get('mode')}: {rng}")
    lines.append(f"  dataset hash      {cfg.dataset_hash}")
    lines.append(f"  code hash         {cfg.code_hash}")
    lines.append(f"  created           {cfg.created}")
    for k, v in cfg.training.items():
        if not isinstance(v, dict):
            lines.append(f"  training.{k:9s} {v}")
    try:
        loaded = load_checkpoint(d)
        m = loaded.model
        lines.append(
            f"  parameters        encoder {_count(m.encoder)}, denoiser {_count(m.denoiser)}"
        )
        lines.append("  status            loads OK")
    except CheckpointError as e:
        lines.append(f"  status            DOES NOT LOAD: {e}")
    return "\n".join(lines)


__all__ = ["describe_checkpoint"]
