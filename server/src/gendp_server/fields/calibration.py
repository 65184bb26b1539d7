"""Per-channel calibration of the semantic fields, measured on labelled train frames.

A channel is the clamped cosine of a point's descriptor with its reference. A learned
descriptor can rank a part's points above the rest (high AUC) and still move little
between the parts that matter: measured on hang_mug, the ``mug_handle`` channel is
0.975 on the handle and 0.928 on the mug body it belongs to, so the policy sees a
0.05 swing beside xyz (``docs/ablation-report/``). Calibration maps each channel
monotonically onto [0, 1] where it separates:

    value = clamp((cosine - lo) / (hi - lo), 0, 1)

``hi`` is the median of the channel on its own part's points and ``lo`` the largest
``quantile`` (the median by default) of it over the points of any *other* part of the
task's objects: the typical value of the part most like it goes to 0, its own typical
value to 1. (On hang_mug's train frames the 0.9 quantile of the mug body lies within
0.004 of the handle's median, which would make the channel a hard threshold inside the
noise; the medians keep it graded.) The table, the robot and the background are not
among the other parts: the demo drops the table and removes the arm. Both constants are
measured on the fields as the policy gets them (the training config's fused scene
points, each labelled by projecting it into the cameras' part labels) on train-split
frames of an episode store collected with ``--labels``: training data only, like the
backbone's weights; the policy never sees a label. A monotone map keeps each channel's
ranking (its AUC, up to ties at the clamp); what changes is the contrast the policy
reads.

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
DEFAULT_QUANTILE = 0.5
MIN_SPAN = 1e-3
"""A channel whose ``hi - lo`` is below this is left uncalibrated (identity)."""


@dataclass(frozen=True)
class ChannelCalibration:
    """``lo`` maps to 0 and ``hi`` to 1; ``stats`` says what they were measured on."""

    lo: float
    hi: float
    stats: dict[str, Any]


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
    """One channel's ``lo``/``hi`` from its values on labelled points (both 1-D)."""
    own = tuple(own)
    own_mask = np.isin(labels, own)
    if not own_mask.any():
        raise ValueError(
            f"calibration: no point of {[part_names[i] for i in own]} in the labelled frames"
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
        "own_points": int(own_mask.sum()),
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


def point_labels(
    points: np.ndarray, cameras: Sequence[Any], labels: Sequence[np.ndarray], tol_m: float
) -> np.ndarray:
    """Label (N,) int of each world point (N, 3): the label image's pixel where the point
    projects (rounded, like the fusion) in the view whose depth agrees best; -1 where no
    view's depth is within ``tol_m``. ``cameras``: the observation's (``K``,
    ``T_world_camera``, ``depth_m()``), ``labels``: one (H, W) image per camera."""
    best_err = np.full(len(points), np.inf)
    out = np.full(len(points), -1, dtype=np.int64)
    for cam, lab in zip(cameras, labels):
        T = np.linalg.inv(cam.T_world_camera)
        pc = points @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        safe = np.where(z > 1e-6, z, 1e-6)
        u = np.round(cam.K[0, 0] * pc[:, 0] / safe + cam.K[0, 2]).astype(np.int64)
        v = np.round(cam.K[1, 1] * pc[:, 1] / safe + cam.K[1, 2]).astype(np.int64)
        H, W = lab.shape
        inside = (z > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        depth = cam.depth_m()
        err = np.full(len(points), np.inf)
        observed = depth[v[inside], u[inside]]
        err[inside] = np.where(observed > 0, np.abs(observed - z[inside]), np.inf)
        better = (err < best_err) & (err <= tol_m)
        out[better] = lab[v[better], u[better]]
        best_err = np.minimum(best_err, np.where(better, err, np.inf))
    return out


def field_values(
    pipeline: Any,
    store: Any,
    every: int = 10,
    max_frames: int = 200,
    tol_m: float = 0.01,
    batch: int = 8,
    progress: bool = True,
) -> tuple[np.ndarray, np.ndarray, list[str], str]:
    """The fields as the policy sees them on a labelled store's frames, each scene point
    labelled by projecting it into the label images (:func:`point_labels`).

    ``pipeline``: a FieldsPipeline with the (uncalibrated) references; ``store`` an
    EpisodeStore collected with ``--labels``. Every ``every``-th frame of every labelled
    episode, thinned evenly to ``max_frames``. Returns values (N, M), labels (N,), the
    part names and a sha256 naming the episodes and frames taken."""
    import hashlib

    from tqdm import tqdm

    infos = [i for i in store.episodes() if store.has_labels(i.index)]
    if not infos:
        raise ValueError("no episode has part labels (collect with `gendp-sim collect --labels`)")
    names = [str(n) for n in infos[0].meta.get("part_labels", [])]
    picks = [(i, t) for i in infos for t in range(0, i.length, max(1, every))]
    if len(picks) > max_frames:
        keep = np.unique(np.linspace(0, len(picks) - 1, max_frames).round().astype(int))
        picks = [picks[k] for k in keep]
    digest = hashlib.sha256()
    values, labels = [], []
    bar = tqdm(total=len(picks), desc="calibrate", unit="frame", disable=not progress)
    for b in range(0, len(picks), batch):
        chunk = picks[b : b + batch]
        obs = [store.read_observation(info.index, t) for info, t in chunk]
        for (info, t), o, out in zip(chunk, obs, pipeline.compute(obs)):
            digest.update(f"{info.episode_id}:{t};".encode())
            n = out.n_scene_points
            lab_imgs = [store.read_labels(info.index, c.name, t, t + 1)[0] for c in o.cameras]
            lab = point_labels(out.points[:n].astype(np.float64), o.cameras, lab_imgs, tol_m)
            keep = lab >= 0
            values.append(out.semantic[:n][keep])
            labels.append(lab[keep])
        bar.update(len(chunk))
    bar.close()
    return np.concatenate(values), np.concatenate(labels), names, digest.hexdigest()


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
