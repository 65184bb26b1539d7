"""Data-parallel training across processes with PyTorch's own engine (``torchrun`` + DDP).

``torchrun`` sets ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` (and the rendezvous
``MASTER_ADDR``/``MASTER_PORT``); `init_from_env` reads them, joins the process group
(``nccl`` on CUDA, ``gloo`` on CPU) and picks the device of the local rank. Without them
it returns the single-process context and touches nothing.

Sharding rule: the global batch of a step is ``batch_size`` windows (the same indices a
single process would draw). It is cut into ``world_size * grad_accum_steps`` equal
micro-batches; rank ``r`` takes the ``r``-th contiguous ``batch_size / world_size`` rows
and walks through them in ``grad_accum_steps`` micro-batches. The diffusion noise and
timesteps of the whole global batch are drawn on every rank from the step's seeded
generator and each rank keeps its rows, so the averaged gradient equals the
single-process gradient up to floating-point summation order.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from gendp_server.policy.diffusion import DiffusionPolicy


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: ``rank`` of ``world_size``, ``local_rank`` on its machine."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device | None = None
    """The device of this rank (None: let the config's ``device`` decide)."""

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        if self.distributed:
            if self.device is not None and self.device.type == "cuda":
                dist.barrier(device_ids=[self.device.index or 0])
            else:
                dist.barrier()


SINGLE = DistContext()


def launched_by_torchrun() -> bool:
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def init_from_env(device_spec: str = "auto", timeout_s: float = 1800.0) -> DistContext:
    """The context from ``torchrun``'s variables; joins the process group when WORLD_SIZE > 1.

    ``device_spec`` is the config's ``device``: ``cpu`` forces gloo on CPU; ``auto`` or
    ``cuda`` use ``cuda:LOCAL_RANK`` when CUDA is available. An explicit ``cuda:N`` is
    refused with several processes (each rank needs its own GPU).
    """
    if not launched_by_torchrun():
        return SINGLE
    try:
        rank = int(os.environ["RANK"])
        world = int(os.environ["WORLD_SIZE"])
        local = int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError as e:
        raise ValueError(f"distributed: RANK/WORLD_SIZE/LOCAL_RANK must be integers: {e}") from e
    if world <= 1:
        return SINGLE
    use_cuda = device_spec in ("auto", "cuda") and torch.cuda.is_available()
    if device_spec.startswith("cuda:"):
        raise ValueError(
            f"device: {device_spec!r} names one GPU, but {world} processes each need their "
            "own; use device 'cuda' or 'auto' (rank -> cuda:LOCAL_RANK)"
        )
    if device_spec == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device: 'cuda' requested but CUDA is not available")
    if use_cuda:
        if local >= torch.cuda.device_count():
            raise RuntimeError(
                f"distributed: LOCAL_RANK {local} but only {torch.cuda.device_count()} GPUs; "
                "use --nproc-per-node <= the number of GPUs"
            )
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
        backend = "nccl"
    else:
        device = torch.device("cpu")
        backend = "gloo"
    if not dist.is_initialized():
        dist.init_process_group(
            backend=backend,
            rank=rank,
            world_size=world,
            timeout=datetime.timedelta(seconds=timeout_s),
            device_id=device if backend == "nccl" else None,
        )
    return DistContext(rank=rank, world_size=world, local_rank=local, device=device)


def shutdown(ctx: DistContext) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def micro_batch_rows(
    batch_size: int, world_size: int, rank: int, grad_accum_steps: int
) -> list[slice]:
    """The rows of the global batch this rank processes, one slice per micro-batch."""
    parts = world_size * grad_accum_steps
    if batch_size % parts:
        raise ValueError(
            f"batch_size: {batch_size} must be divisible by world_size x grad_accum_steps "
            f"= {world_size} x {grad_accum_steps} = {parts}"
        )
    micro = batch_size // parts
    first = rank * grad_accum_steps
    return [slice((first + m) * micro, (first + m + 1) * micro) for m in range(grad_accum_steps)]


def draw_noise(
    policy: DiffusionPolicy,
    batch_size: int,
    generator: torch.Generator,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``noise (B, H, D)`` and ``timesteps (B,)`` drawn exactly as `DiffusionPolicy.compute_loss`
    draws them for a batch of ``B`` (same generator calls in the same order)."""
    c = policy.config
    noise = torch.randn((batch_size, c.horizon, c.action_dim), generator=generator, device=device)
    t = torch.randint(
        0, c.noise.num_train_timesteps, (batch_size,), generator=generator, device=device
    )
    return noise, t


class DiffusionLoss(nn.Module):
    """``forward(points (b, To, K, C), actions (b, H, D), noise (b, H, D), t (b,)) -> loss``.

    The diffusion loss of `DiffusionPolicy.compute_loss` with given noise and timesteps,
    as a module so that `DistributedDataParallel` sees the forward pass.
    """

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(
        self,
        point_inputs: torch.Tensor,
        actions: torch.Tensor,
        noise: torch.Tensor,
        timesteps: torch.Tensor,
    ) -> torch.Tensor:
        p = self.policy
        cond = p.encode(point_inputs)
        target_actions = p.normalizer.normalize(actions)
        noisy = p.train_scheduler.add_noise(
            target_actions, noise.to(target_actions.dtype), timesteps
        )
        pred = p.denoiser(noisy, timesteps, cond)
        target = noise if p.config.noise.prediction_type == "epsilon" else target_actions
        return F.mse_loss(pred, target)
