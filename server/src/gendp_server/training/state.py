"""Resumable training state: weights, EMA, optimizer, scheduler, RNG, history — no pickle.

``DIR/train_state/``: ``model.safetensors`` (raw weights), ``ema.safetensors``,
``optimizer.safetensors`` (AdamW moments, keys ``<param index>.<name>``), ``rng.safetensors``
(torch RNG states as uint8) and ``state.json`` (step, scheduler, param groups, config,
split, loss history). Written to a temporary directory and swapped in, so an interrupted
save leaves the previous state intact.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

STATE_DIR = "train_state"


def _cpu(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in state.items()}


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split ``opt.state_dict()`` into tensors and JSON."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{pid}.{name}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[name] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def restore_optimizer(
    opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]
) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    for pid, st in meta.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(st)
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    opt.load_state_dict({"state": state, "param_groups": groups})


def rng_tensors() -> dict[str, torch.Tensor]:
    out = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            out[f"torch_cuda_{i}"] = s
    return out


def save_train_state(
    out_dir: Path,
    model: nn.Module,
    ema_model: nn.Module,
    opt: torch.optim.Optimizer,
    meta: dict[str, Any],
) -> Path:
    final = out_dir / STATE_DIR
    tmp = out_dir / (STATE_DIR + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_file(_cpu(model.state_dict()), str(tmp / "model.safetensors"))
    save_file(_cpu(ema_model.state_dict()), str(tmp / "ema.safetensors"))
    opt_tensors, opt_meta = optimizer_tensors(opt)
    save_file(opt_tensors, str(tmp / "optimizer.safetensors"))
    save_file(rng_tensors(), str(tmp / "rng.safetensors"))
    (tmp / "state.json").write_text(json.dumps({**meta, "optimizer": opt_meta}))
    old = out_dir / (STATE_DIR + ".old")
    if final.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)
    return final


def load_train_state(out_dir: Path) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, Any]]:
    """({"model", "ema", "optimizer", "rng"}: tensors, state.json) or a clear error."""
    d = out_dir / STATE_DIR
    if not (d / "state.json").is_file():
        raise FileNotFoundError(f"resume: {d} has no state.json (nothing to resume)")
    try:
        meta = json.loads((d / "state.json").read_text())
        tensors = {
            name: load_file(str(d / f"{name}.safetensors"))
            for name in ("model", "ema", "optimizer", "rng")
        }
    except (json.JSONDecodeError, SafetensorError, OSError) as e:
        raise RuntimeError(f"resume: {d} is damaged: {e}") from e
    return tensors, meta
