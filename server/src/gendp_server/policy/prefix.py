"""Chunks that know the delay: conditioning a new chunk on the robot's committed prefix.

Real-time chunking (Black, Galliker, Levine 2025): while the server thinks, the robot keeps
executing the actions it committed to (``Observation.committed_prefix``). The new chunk is
sampled so that it reproduces them and continues from them:

- `align_prefix` puts the prefix on the new chunk's time grid (horizon step ``j`` is meant
  for ``chunk_start + (j - first_index) * dt``): the steps whose times fall within the
  committed actions are *frozen* (weight 1, target = the prefix interpolated linearly at
  that time); the steps after them that the client's plan still covers get RTC's
  exponentially decaying weights over ``decay_steps``; the rest is free (weight 0).
- `DiffusionPolicy.sample` (``gendp_server.policy.diffusion``) then either overwrites the
  frozen steps of the noisy sample with the correspondingly noised prefix at each step
  (``inpaint``), or adds RTC's guidance to the predicted clean actions (``rtc``):
  ``x0' = x0 + sqrt(1 - a_t) * min(beta, (1 - tau) / (tau r^2)) * VJP``, the VJP being the
  weighted error ``W (y - x0)`` pulled back through ``dx0/dx_t``; ``tau`` and ``r^2`` are
  the paper's flow-matching time and ΠGDM variance at the VP time ``a_t`` (alpha bar),
  ``tau = sqrt(a) / (sqrt(a) + sqrt(1 - a))``, ``r^2 = (1-tau)^2 / (tau^2 + (1-tau)^2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from gendp_protocols.messages import CommittedPrefix

PrefixMode = Literal["none", "inpaint", "rtc"]
PREFIX_MODES: tuple[str, ...] = ("none", "inpaint", "rtc")


@dataclass(frozen=True)
class PrefixConditioning:
    """How a committed prefix is honoured (the server's ``prefix`` setting,
    `gendp_server.service.config.PrefixSettings`).

    mode: ``none`` ignores it (today's chunks), ``inpaint`` overwrites the frozen steps at
    every denoising step (no extra cost), ``rtc`` guides through the denoiser's
    vector-Jacobian product (a backward pass per step: torch autograd, or ONNX Runtime
    running the exported backward graph). beta: RTC's guidance clip. decay_steps: steps after the frozen ones that RTC guides with decaying weights
    toward the rest of the client's plan (None: as many as the plan covers).
    """

    mode: PrefixMode = "inpaint"
    beta: float = 5.0
    decay_steps: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in PREFIX_MODES:
            raise ValueError(f"prefix mode {self.mode!r} is not one of {', '.join(PREFIX_MODES)}")
        if not self.beta > 0:
            raise ValueError(f"prefix beta {self.beta} must be positive")
        if self.decay_steps is not None and self.decay_steps < 0:
            raise ValueError(f"prefix decay_steps {self.decay_steps} must be >= 0")


@dataclass
class PrefixTarget:
    """The prefix on one chunk's horizon grid.

    actions: (H, D) float32 data units (0 where the weight is 0); weights: (H,) float32,
    1 on frozen steps; frozen: (H,) bool.
    """

    actions: np.ndarray
    weights: np.ndarray
    frozen: np.ndarray

    @property
    def frozen_steps(self) -> int:
        return int(self.frozen.sum())


def decay_weights(n: int) -> np.ndarray:
    """RTC's soft-mask weights ``c (e^c - 1) / (e - 1)``, ``c = (n - k) / (n + 1)``,
    for the ``n`` steps after the frozen ones (k = 0 first); (n,) float32 in (0, 1)."""
    k = np.arange(n, dtype=np.float64)
    c = (n - k) / (n + 1)
    return (c * np.expm1(c) / (math.e - 1)).astype(np.float32)


def align_prefix(
    prefix: CommittedPrefix,
    chunk_start_ns: int,
    dt: float,
    horizon: int,
    first_index: int,
    decay_steps: int | None = None,
) -> PrefixTarget | None:
    """``prefix`` on the grid of a chunk whose horizon step ``first_index`` is at
    ``chunk_start_ns`` (steps ``dt`` seconds apart); None when no step is covered by a
    committed action. A step within 1% of ``dt`` of the committed span counts as in it."""
    acts = np.asarray(prefix.actions, dtype=np.float64)
    n, d_committed = acts.shape[0], prefix.n_committed
    p_times = prefix.start_time_ns + np.arange(n) * (prefix.dt * 1e9)
    t = chunk_start_ns + (np.arange(horizon) - first_index) * (dt * 1e9)
    tol = 0.01 * dt * 1e9
    frozen = (t >= p_times[0] - tol) & (t <= p_times[d_committed - 1] + tol)
    if not frozen.any():
        return None
    covered = (t >= p_times[0] - tol) & (t <= p_times[-1] + tol)
    target = np.zeros((horizon, acts.shape[1]), dtype=np.float64)
    tc = np.clip(t[covered], p_times[0], p_times[-1])
    for i in range(acts.shape[1]):
        target[covered, i] = np.interp(tc, p_times, acts[:, i])
    weights = frozen.astype(np.float32)
    last_frozen = int(np.nonzero(frozen)[0][-1])
    after = np.arange(last_frozen + 1, horizon)
    soft = after[covered[after]]
    n_decay = len(soft) if decay_steps is None else min(decay_steps, horizon - last_frozen - 1)
    if n_decay > 0 and len(soft):
        w = decay_weights(n_decay)
        k = soft - (last_frozen + 1)
        keep = k < n_decay
        weights[soft[keep]] = w[k[keep]]
    target[weights == 0] = 0.0
    return PrefixTarget(target.astype(np.float32), weights, frozen)


def rtc_guidance_scale(alpha_bar: float, beta: float) -> float:
    """The x0-space multiplier of the VJP at VP time ``alpha_bar``:
    ``sqrt(1 - a) * min(beta, (1 - tau) / (tau r^2))`` (see the module docstring)."""
    a = min(max(alpha_bar, 1e-12), 1.0)
    sa, s1 = math.sqrt(a), math.sqrt(1.0 - a)
    if s1 == 0.0:
        return 1.0
    tau = sa / (sa + s1)
    r2 = (1 - tau) ** 2 / (tau**2 + (1 - tau) ** 2)
    return s1 * min(beta, (1 - tau) / (tau * r2))
