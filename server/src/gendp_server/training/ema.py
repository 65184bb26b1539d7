"""Exponential moving average of model weights (Diffusion Policy's EMA schedule)."""

from __future__ import annotations

import copy

import torch
from torch import nn

from gendp_server.training.config import EmaConfig


def ema_decay(step: int, cfg: EmaConfig) -> float:
    """``1 - (1 + s / inv_gamma) ** -power`` with ``s = step - update_after_step - 1``,
    0 for ``s <= 0``, clamped to ``[min_value, max_value]``."""
    s = max(0, step - cfg.update_after_step - 1)
    if s <= 0:
        return 0.0
    value = 1 - (1 + s / cfg.inv_gamma) ** -cfg.power
    return max(cfg.min_value, min(value, cfg.max_value))


class EMA:
    """Keeps ``averaged``, a copy of ``model`` whose parameters follow the EMA schedule."""

    def __init__(self, model: nn.Module, cfg: EmaConfig) -> None:
        self.cfg = cfg
        self.averaged = copy.deepcopy(model).eval().requires_grad_(False)
        self.step_count = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.step_count += 1
        decay = ema_decay(self.step_count, self.cfg) if self.cfg.enabled else 0.0
        ema_params = list(self.averaged.parameters())
        params = [p.detach() for p in model.parameters()]
        if decay == 0.0:
            torch._foreach_copy_(ema_params, params)
        else:
            torch._foreach_lerp_(ema_params, params, 1 - decay)
        for ema_b, b in zip(self.averaged.buffers(), model.buffers()):
            ema_b.copy_(b)
