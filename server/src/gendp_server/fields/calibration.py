"""Per-channel calibration of the semantic fields, measured on labelled train frames.

A channel is the clamped cosine of a point's descriptor with its reference. A learned
descriptor can rank a part's points above the rest (high AUC) and still move little
between the parts that matter: measured on hang_mug, the ``mug_handle`` channel is
0.975 on the handle and 0.928 on the mug body it belongs to, so the policy sees a
0.05 swing beside xyz (``docs/ablation-report/``). Calibration maps each channel
monotonically onto [0, 1] where it separates:

    value = clamp((cosine - lo) / (hi - lo), 0, 1)

``hi`` is the median of the channel on its own part's pixels and ``lo`` the largest
``quantile`` (0.9 by default) of it over the pixels of any *other* part of the task's
objects (the table, the robot and the background are not among them: the demo drops the
table and removes the arm). Both come from the part labels of train-split frames (an
episode store collected with ``--labels``): training data only, like the backbone's
weights; the policy never sees a label. A monotone map keeps each channel's ranking
(its AUC, up to ties at the clamp); what changes is the contrast the policy reads.

The constants live in the references (``references.json``'s ``calibration``), so the
checkpoint trained on calibrated channels is served with the same ones (they are part
of the references' content hash).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

COMMON_PARTS = ("background", "table", "robot")
"""Label names that are never a channel's negatives (see the module docstring)."""
DEFAULT_QUANTILE = 0.9
MIN_SPAN = 1e-3
"""A channel whose ``hi - lo`` is below this is left uncalibrated (identity)."""


@dataclass(frozen=True)
class ChannelCalibration:
    """``lo`` maps to 0 and ``hi`` to 1; ``stats`` says what they were measured on."""

    lo: float
    hi: float
    stats: dict[str, Any]

    @property
    def is_identity(self) -> bool:
        return self.lo == 0.0 and self.hi == 1.0


IDENTITY = ChannelCalibration(0.0, 1.0, {})


def resolve_parts(
    part_names: Sequence[str], objects: dict[str, Sequence[str]], target: str
) -> tuple[int, ...]:
    """Label ids of a channel's target: a part name, or every part of an object name."""
    names = list(objects[target]) if target in objects else [target]
    missing = [n for n in names if n not in part_names]
    if missing:
        raise ValueError(
            f"calibration: {target!r} names no part of the labels (parts: {list(part_names)}"
            + (f", objects: {sorted(objects)}" if objects else "")
            + ")"
        )
    return tuple(part_names.index(n) for n in names)


def object_part_ids(part_names: Sequence[str], objects: dict[str, Sequence[str]]) -> list[int]:
    """Label ids of the task's object parts (every part but the common ones)."""
    if objects:
        return sorted({part_names.index(p) for ps in objects.values() for p in ps})
    return [i for i, n in enumerate(part_names) if n not in COMMON_PARTS]


def fit_channel(
    values: np.ndarray,
    labels: np.ndarray,
    own: Iterable[int],
    against: Iterable[int],
    part_names: Sequence[str],
    quantile: float = DEFAULT_QUANTILE,
) -> ChannelCalibration:
    """One channel's ``lo``/``hi`` from its pixel values and their part labels (1-D)."""
    own = tuple(own)
    own_mask = np.isin(labels, own)
    if not own_mask.any():
        raise ValueError(
            f"calibration: no pixel of {[part_names[i] for i in own]} in the labelled frames"
        )
    hi = float(np.median(values[own_mask]))
    per_part: dict[str, dict[str, float]] = {}
    lo = 0.0
    for pid in against:
        if pid in own:
            continue
        v = values[labels == pid]
        if v.size == 0:
            continue
        q = float(np.quantile(v, quantile))
        per_part[part_names[pid]] = {"median": float(np.median(v)), f"q{quantile:g}": q}
        lo = max(lo, q)
    stats = {
        "own": [part_names[i] for i in own],
        "own_median": hi,
        "own_pixels": int(own_mask.sum()),
        "against": per_part,
        "quantile": quantile,
    }
    if hi - lo < MIN_SPAN:
        return ChannelCalibration(0.0, 1.0, {**stats, "identity": "the channel does not separate"})
    return ChannelCalibration(lo, hi, stats)


def to_json(channels: dict[str, ChannelCalibration], source: dict[str, Any]) -> dict[str, Any]:
    return {
        "method": "part-labels",
        "source": source,
        "channels": {n: {"lo": c.lo, "hi": c.hi, "stats": c.stats} for n, c in channels.items()},
    }


def from_json(d: dict[str, Any] | None, names: Sequence[str]) -> dict[str, ChannelCalibration]:
    """The channels of a ``calibration`` JSON (every reference name must be in it)."""
    if not d:
        return {}
    chans = d.get("channels", {})
    missing = [n for n in names if n not in chans]
    if missing:
        raise ValueError(f"references.calibration: no constants for channels {missing}")
    out = {}
    for n in names:
        lo, hi = float(chans[n]["lo"]), float(chans[n]["hi"])
        if not (np.isfinite(lo) and np.isfinite(hi)) or hi - lo < MIN_SPAN:
            raise ValueError(f"references.calibration.{n}: lo {lo}, hi {hi} is not a range")
        out[n] = ChannelCalibration(lo, hi, dict(chans[n].get("stats", {})))
    return out


def channel_values(
    backbone: Any,
    references: Any,
    color: np.ndarray,
    feature_sampling: str = "gendp",
    batch: int = 8,
) -> np.ndarray:
    """(N, H, W, M) clamped cosines of N (H, W, 3) uint8 images with every reference,
    sampled at every pixel the way the fusion samples features."""
    from gendp_server.fields.reference_maker import image_features, similarity_maps

    out = []
    for i in range(0, len(color), batch):
        imgs = list(color[i : i + batch])
        feats = image_features(backbone, imgs)
        out.append(
            np.stack(
                [
                    similarity_maps(
                        feats, ref, imgs[0].shape[:2], backbone.sampling_prescale,
                        feature_sampling,  # type: ignore[arg-type]
                    )
                    for ref in references.descriptors
                ],
                axis=-1,
            )
        )  # fmt: skip
    return np.concatenate(out)


def fit(
    values: np.ndarray,
    labels: np.ndarray,
    part_names: Sequence[str],
    channels: dict[str, str],
    objects: dict[str, Sequence[str]] | None = None,
    quantile: float = DEFAULT_QUANTILE,
) -> dict[str, ChannelCalibration]:
    """Every channel's constants. values: (..., M) in the order of ``channels``' keys;
    labels: (...) uint8 part ids (names ``part_names``); channels: name -> part/object."""
    objects = dict(objects or {})
    against = object_part_ids(part_names, objects)
    flat_l = labels.reshape(-1)
    flat_v = values.reshape(-1, values.shape[-1])
    return {
        name: fit_channel(
            flat_v[:, m],
            flat_l,
            resolve_parts(part_names, objects, target),
            against,
            part_names,
            quantile,
        )  # fmt: skip
        for m, (name, target) in enumerate(channels.items())
    }


def plot(
    path: Any,
    values: np.ndarray,
    labels: np.ndarray,
    part_names: Sequence[str],
    channels: dict[str, ChannelCalibration],
) -> None:
    """One panel per channel: the distribution of its cosine on every object part, with
    ``lo`` and ``hi`` marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(channels)
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.2), squeeze=False)
    flat_l = labels.reshape(-1)
    flat_v = values.reshape(-1, values.shape[-1])
    bins = np.linspace(0, 1, 101)
    for m, (ax, name) in enumerate(zip(axes[0], names)):
        c = channels[name]
        shown = list(c.stats.get("own", [])) + list(c.stats.get("against", {}))
        for part in shown:
            v = flat_v[flat_l == part_names.index(part), m]
            if v.size:
                ax.hist(v, bins=bins, density=True, histtype="step", label=part,
                        linewidth=2 if part in c.stats.get("own", []) else 1)  # fmt: skip
        for x, txt in ((c.lo, "lo -> 0"), (c.hi, "hi -> 1")):
            ax.axvline(x, color="k", linestyle="--", linewidth=0.8)
            ax.text(x, ax.get_ylim()[1] * 0.95, f" {txt}", fontsize=7, va="top")
        ax.set_title(f"{name}: cosine by part (train frames)", fontsize=9)
        ax.set_xlabel("clamped cosine")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
