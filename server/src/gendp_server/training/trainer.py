"""The training loop: AdamW + warm-up/cosine, EMA, validation, checkpoints, exact resume.

Randomness is keyed by (seed, step): each step reseeds torch and draws its batch from
seeded epoch permutations, so a resumed run repeats an uninterrupted one bit for bit
(on the same device and thread count).

Under ``torchrun`` (see `gendp_server.training.distributed`) every rank runs this loop on
its share of each global batch inside `DistributedDataParallel`; EMA, validation, logging
and every file in the run directory are rank 0's alone.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers.optimization import get_scheduler
from tqdm.auto import tqdm

from gendp_server.policy.checkpoint import save_checkpoint
from gendp_server.policy.config import PolicyConfig, preset_config
from gendp_server.policy.diffusion import DiffusionPolicy
from gendp_server.policy.normalizer import LinearNormalizer
from gendp_server.training.config import TrainConfig
from gendp_server.training.dataset import (
    EpisodeArrays,
    WindowDataset,
    batch_indices,
    position_dims,
    split_episodes,
    translate_windows,
    translation_shifts,
)
from gendp_server.training.distributed import (
    SINGLE,
    DiffusionLoss,
    DistContext,
    draw_noise,
    micro_batch_rows,
)
from gendp_server.training.ema import EMA
from gendp_server.training.plots import plot_loss_curve
from gendp_server.training.state import load_train_state, restore_optimizer, save_train_state

CHECKPOINT_DIR = "checkpoint"
STEP_CHECKPOINTS_DIR = "checkpoints"


@dataclass
class TrainData:
    """Everything training needs besides the config: per-episode arrays and their provenance."""

    episodes: list[EpisodeArrays]
    action_space: str
    cameras: list[str]
    image_size: tuple[int, int]
    fields: dict[str, Any] | None = None
    references: Any = None
    dataset_hash: str | None = None
    dt: float | None = None
    obs_interval_s: float | None = None


@dataclass
class TrainResult:
    checkpoint: Path
    step: int
    train_losses: list[float] = field(default_factory=list)
    val_losses: list[tuple[int, float]] = field(default_factory=list)
    stopped_by_time: bool = False
    """True when ``max_minutes`` ended the run before ``num_steps``."""


def resolve_device(spec: str) -> torch.device:
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(spec)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device: {spec!r} requested but CUDA is not available")
    return dev


def build_policy_config(cfg: TrainConfig, data: TrainData) -> PolicyConfig:
    """The preset with the config's overrides and the data's shapes (K, M, D, dt)."""
    k, c = data.episodes[0].points.shape[1:]
    over: dict[str, Any] = dict(cfg.policy)
    for name, value in (
        ("action_dim", int(data.episodes[0].actions.shape[1])),
        ("num_points", int(k)),
        ("num_fields", int(c) - 3),
        ("action_space", data.action_space),
    ):
        if name in over and over[name] != value:
            raise ValueError(f"policy.{name}: config says {over[name]!r}, the data has {value!r}")
        over[name] = value
    if data.dt is not None:
        over.setdefault("dt", data.dt)
    if data.obs_interval_s is not None:
        over.setdefault("obs_interval_s", data.obs_interval_s)
    return preset_config(cfg.preset, **over)


def _autocast(cfg: TrainConfig, device: torch.device) -> contextlib.AbstractContextManager:
    mp = cfg.mixed_precision
    if mp == "bf16" or (mp == "auto" and device.type == "cuda"):
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _step_seed(seed: int, step: int) -> int:
    return (seed * 1_000_003 + step * 7_919 + 17) % (2**63 - 1)


@torch.no_grad()
def validation_loss(
    model: DiffusionPolicy,
    ds: WindowDataset,
    cfg: TrainConfig,
    device: torch.device,
) -> float:
    """Mean diffusion loss over evenly spaced windows, with fixed noise (comparable over time)."""
    model.eval()
    n = min(len(ds), cfg.val_batches * cfg.batch_size)
    idx = np.linspace(0, len(ds) - 1, n).round().astype(np.int64)
    gen = torch.Generator(device=device).manual_seed(_step_seed(cfg.seed, -1))
    total, count = 0.0, 0
    for s in range(0, n, cfg.batch_size):
        pts, act = ds.batch(idx[s : s + cfg.batch_size], device)
        with _autocast(cfg, device):
            loss = model.compute_loss(pts, act, generator=gen)
        total += float(loss) * len(pts)
        count += len(pts)
    return total / max(count, 1)


def train(
    cfg: TrainConfig,
    data: TrainData,
    out_dir: str | Path,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    on_step: Callable[[int, float], None] | None = None,
    dist_ctx: DistContext | None = None,
) -> TrainResult:
    """Train (or resume) into ``out_dir``; returns the latest checkpoint.

    ``out_dir/checkpoint`` is the latest policy checkpoint (EMA weights),
    ``out_dir/checkpoints/step_N`` the periodic ones, ``out_dir/train_state`` what
    ``resume`` needs, ``out_dir/loss_curve.png`` and ``out_dir/metrics.json`` the curves.
    ``stop_after`` ends this call after that many total steps (an interruption), saving
    the state so that a resumed run can finish. ``dist_ctx`` is this process's place in a
    ``torchrun`` job (`distributed.init_from_env`); only its rank 0 writes files and validates;
    every rank returns the same train losses.
    """
    t_start = time.perf_counter()
    ctx = dist_ctx or SINGLE
    main = ctx.is_main
    progress = progress and main
    out = Path(out_dir)
    if main:
        out.mkdir(parents=True, exist_ok=True)
    device = ctx.device if ctx.device is not None else resolve_device(cfg.device)
    rows = micro_batch_rows(cfg.batch_size, ctx.world_size, ctx.rank, cfg.grad_accum_steps)
    split_batch = ctx.distributed or cfg.grad_accum_steps > 1
    pcfg = build_policy_config(cfg, data)
    train_eps, val_eps = split_episodes(len(data.episodes), cfg.val_fraction, cfg.seed)
    train_ds = WindowDataset(
        [data.episodes[i] for i in train_eps], pcfg.horizon, pcfg.obs_horizon, pcfg.n_action_steps
    )
    val_ds = (
        WindowDataset(
            [data.episodes[i] for i in val_eps], pcfg.horizon, pcfg.obs_horizon, pcfg.n_action_steps
        )
        if val_eps
        else None
    )
    normalizer = LinearNormalizer.fit(np.concatenate([data.episodes[i].actions for i in train_eps]))
    shift_dims = None
    if cfg.augment.enabled:
        # the positions the shifted windows reach are inside the normalizer's limits
        shift_dims = position_dims(pcfg.action_space, pcfg.action_dim)
        lo, hi = normalizer.input_min.copy(), normalizer.input_max.copy()
        for arm in shift_dims:
            lo[arm] -= cfg.augment.translate_m
            hi[arm] += cfg.augment.translate_m
        normalizer = LinearNormalizer(lo, hi)

    torch.manual_seed(cfg.seed)
    model = DiffusionPolicy(pcfg, normalizer).to(device)
    ema = EMA(model, cfg.ema)
    opt = torch.optim.AdamW(
        model.parameters(),
        lr=cfg.optim.lr,
        betas=cfg.optim.betas,
        eps=cfg.optim.eps,
        weight_decay=cfg.optim.weight_decay,
        foreach=True,
    )
    sched = get_scheduler(
        cfg.optim.lr_scheduler,
        opt,
        num_warmup_steps=cfg.optim.warmup_steps,
        num_training_steps=cfg.num_steps,
    )
    train_losses: list[float] = []
    val_losses: list[tuple[int, float]] = []
    step = 0
    state_dir = out / "train_state"
    if resume:
        tensors, meta = load_train_state(out)
        if meta["train_config"] != cfg.run_identity():
            diff = sorted(
                k
                for k in set(meta["train_config"]) | set(cfg.run_identity())
                if meta["train_config"].get(k) != cfg.run_identity().get(k)
            )
            raise ValueError(f"resume: the config differs from the interrupted run in {diff}")
        if meta["policy_config"] != pcfg.model_dump(mode="json"):
            raise ValueError("resume: the data gives another policy config than the saved run")
        if meta["split"] != {"train": train_eps, "val": val_eps}:
            raise ValueError("resume: the dataset has other episodes than the saved run")
        model.load_state_dict(tensors["model"])
        ema.averaged.load_state_dict(tensors["ema"])  # (only rank 0's EMA is ever used)
        ema.step_count = int(meta["ema_step"])
        restore_optimizer(opt, tensors["optimizer"], meta["optimizer"])
        sched.load_state_dict(meta["scheduler"])
        torch.set_rng_state(tensors["rng"]["torch_cpu"])
        step = int(meta["step"])
        train_losses = list(meta["history"]["train"])
        val_losses = [tuple(v) for v in meta["history"]["val"]]
    elif state_dir.exists():
        raise FileExistsError(
            f"out: {out} already holds a run ({state_dir}); pass --resume or use another --out"
        )

    loss_module: torch.nn.Module | None = None
    if split_batch:
        loss_module = DiffusionLoss(model)
        if ctx.distributed:
            loss_module = torch.nn.parallel.DistributedDataParallel(
                loss_module, device_ids=[device.index] if device.type == "cuda" else None
            )

    def save_everything() -> Path:
        meta = {
            "step": step,
            "ema_step": ema.step_count,
            "scheduler": sched.state_dict(),
            "train_config": cfg.run_identity(),
            "policy_config": pcfg.model_dump(mode="json"),
            "split": {"train": train_eps, "val": val_eps},
            "history": {"train": train_losses, "val": [list(v) for v in val_losses]},
        }
        save_train_state(out, model, ema.averaged, opt, meta)
        training = {
            "step": step,
            "train_loss": float(np.mean(train_losses[-cfg.log_every :])) if train_losses else None,
            "val_loss": val_losses[-1][1] if val_losses else None,
            "train_episodes": len(train_eps),
            "val_episodes": len(val_eps),
            "config": cfg.model_dump(mode="json"),
        }
        ckpt_kwargs = dict(
            cameras=data.cameras,
            image_size=data.image_size,
            fields=data.fields,
            references=data.references,
            dataset_hash=data.dataset_hash,
            training=training,
        )
        latest = save_checkpoint(out / CHECKPOINT_DIR, ema.averaged, **ckpt_kwargs)
        if cfg.keep_step_checkpoints:
            step_dir = out / STEP_CHECKPOINTS_DIR / f"step_{step:07d}"
            if step_dir.exists():
                shutil.rmtree(step_dir)
            shutil.copytree(latest, step_dir)
        plot_loss_curve(train_losses, val_losses, out / "loss_curve.png", smooth=cfg.log_every)
        (out / "metrics.json").write_text(
            json.dumps({"train": train_losses, "val": val_losses, "step": step})
        )
        return latest

    end = cfg.num_steps if stop_after is None else min(cfg.num_steps, stop_after)
    bar = tqdm(total=cfg.num_steps, initial=step, desc="train", unit="step", disable=not progress)
    t_loop = time.perf_counter()
    steps_this_run = 0
    stopped_by_time = False
    while step < end:
        seed = _step_seed(cfg.seed, step)
        torch.manual_seed(seed)
        gen = torch.Generator(device=device).manual_seed(seed)
        indices = batch_indices(len(train_ds), cfg.batch_size, step, cfg.seed)
        model.train()
        opt.zero_grad(set_to_none=True)
        shift = None
        if shift_dims is not None:
            shift = translation_shifts(len(indices), cfg.augment.translate_m, seed)
        if loss_module is None:
            pts, act = train_ds.batch(indices, device)
            if shift is not None:
                pts, act = translate_windows(pts, act, shift, shift_dims)
            with _autocast(cfg, device):
                loss = model.compute_loss(pts, act, generator=gen)
            loss.backward()
        else:
            loss = _split_batch_backward(
                loss_module,
                train_ds,
                indices,
                rows,
                draw_noise(model, len(indices), gen, device),
                cfg,
                device,
                None if shift is None else (shift, shift_dims),
            )
        over_time = (
            main
            and cfg.max_minutes is not None
            and (time.perf_counter() - t_start >= cfg.max_minutes * 60)
        )
        if ctx.distributed:
            # one collective: the global mean loss (for logging) and rank 0's stop decision
            shared = torch.stack(
                [loss.detach().float(), torch.tensor(float(over_time), device=device)]
            )
            torch.distributed.all_reduce(shared)
            loss, over_time = shared[0] / ctx.world_size, bool(shared[1] > 0)
        if cfg.optim.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.max_grad_norm)
        opt.step()
        sched.step()
        if main:
            ema.update(model)
        step += 1
        steps_this_run += 1
        value = float(loss.detach())
        if not math.isfinite(value):
            raise FloatingPointError(f"train: loss is {value} at step {step}")
        train_losses.append(value)
        if on_step is not None and main:
            on_step(step, value)
        stopped_by_time = over_time and step < end
        if main and val_ds is not None and (step % cfg.val_every == 0 or step == cfg.num_steps):
            val_losses.append((step, validation_loss(ema.averaged, val_ds, cfg, device)))
        if step % cfg.log_every == 0 or step == end:
            post = {"loss": f"{np.mean(train_losses[-cfg.log_every :]):.4f}"}
            post["lr"] = f"{sched.get_last_lr()[0]:.2e}"
            if val_losses:
                post["val"] = f"{val_losses[-1][1]:.4f}"
            bar.set_postfix(post)
        bar.update(1)
        if stopped_by_time:
            break
        if main and step % cfg.checkpoint_every == 0 and step != end:
            save_everything()
    bar.close()
    elapsed = time.perf_counter() - t_loop
    latest = save_everything() if main else out / CHECKPOINT_DIR
    ctx.barrier()  # every rank returns once the checkpoint exists
    if progress and steps_this_run:
        why = f" (max_minutes={cfg.max_minutes} reached)" if stopped_by_time else ""
        print(f"trained {steps_this_run} steps in {elapsed:.1f}s{why}; checkpoint {latest}")
    return TrainResult(latest, step, train_losses, val_losses, stopped_by_time)


def _split_batch_backward(
    loss_module: torch.nn.Module,
    ds: WindowDataset,
    indices: np.ndarray,
    rows: list[slice],
    noise_t: tuple[torch.Tensor, torch.Tensor],
    cfg: TrainConfig,
    device: torch.device,
    shift: tuple[torch.Tensor, np.ndarray] | None = None,
) -> torch.Tensor:
    """Backward of this rank's micro-batches of the global batch ``indices (B,)``; returns
    this rank's mean loss. ``shift``: the global batch's translation shifts (B, 3) and
    position dims (:func:`translate_windows`), sliced like the noise. Gradients are summed locally (``no_sync``) and all-reduced
    (averaged over ranks by DDP) on the last micro-batch only."""
    noise, t = noise_t
    total = torch.zeros((), device=device)
    for m, sl in enumerate(rows):
        pts, act = ds.batch(indices[sl], device)
        if shift is not None:
            pts, act = translate_windows(pts, act, shift[0][sl], shift[1])
        last = m == len(rows) - 1
        no_sync = getattr(loss_module, "no_sync", None)
        sync = contextlib.nullcontext() if last or no_sync is None else no_sync()
        with sync:
            with _autocast(cfg, device):
                loss = loss_module(pts, act, noise[sl], t[sl])
            (loss / len(rows)).backward()
        total = total + loss.detach().float() / len(rows)
    return total
