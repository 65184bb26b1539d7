"""Loss-curve picture of a training run."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_loss_curve(
    train_losses: list[float],
    val_losses: list[tuple[int, float]],
    path: Path,
    smooth: int = 10,
) -> Path:
    """Train loss per step (raw and moving average) and validation loss, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    if train_losses:
        steps = np.arange(1, len(train_losses) + 1)
        ax.plot(steps, train_losses, color="tab:blue", alpha=0.25, lw=0.8, label="train (step)")
        w = max(1, min(smooth, len(train_losses)))
        avg = np.convolve(train_losses, np.ones(w) / w, mode="valid")
        ax.plot(steps[w - 1 :], avg, color="tab:blue", lw=1.5, label=f"train ({w}-step mean)")
    if val_losses:
        vs, vl = zip(*val_losses)
        ax.plot(vs, vl, "o-", color="tab:orange", lw=1.5, ms=3, label="validation (EMA)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("diffusion loss (MSE)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
