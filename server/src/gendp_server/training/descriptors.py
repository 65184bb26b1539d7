"""Training the ``learned`` backbone: dense descriptors from the simulator's part labels.

    gendp-sim labelled-frames --task insert_pencil --split train --episodes 8 --out train.npz
    gendp-sim labelled-frames --task insert_pencil --split unseen --episodes 4 --out unseen.npz
    gendp-fields train-backbone --frames train.npz --eval-frames unseen.npz --out DIR
    gendp-fields train-backbone --episodes demos.zarr --eval-frames unseen.npz --out DIR
    gendp-fields train-backbone ... --teacher dinov2 --model facebook/dinov2-small

The student (:class:`~gendp_server.fields.descriptor_net.DenseDescriptorNet`) is trained
on label-balanced pixel samples of augmented frames (random per-channel gain, channel
order, grey, brightness: colours are random per instance; scale 0.75-1.33, crop, flip).
Objectives (``objective``):

- ``prototype``: a learnable prototype per part; cross-entropy of the cosine to each
  prototype / temperature (part-prototype head; the prototypes are not served).
- ``contrastive``: Dense Object Nets' pixelwise loss on unit descriptors: same part label
  (across instances, views and frames of the batch) = match, squared distance; different
  label = non-match, squared hinge ``max(0, margin - d)^2`` divided by the number of hard
  (non-zero) negatives (DON's hard-negative scaling).
- ``both`` (the default) sums them.

With a teacher (``dinov2``) its patch features are distilled: a 1x1 head maps the student's
descriptors to the teacher's dimension, and ``(1 - cos) + L1`` of the unit vectors,
both sampled bilinearly at the same original pixels (the teacher map is upsampled), is
added to the label loss (skipped where the frames have no labels). Teacher features are
computed once per frame on the unaugmented colour.

Writes to ``out``: the backbone (``descriptor.safetensors`` + ``descriptor.json``),
``part_references/`` (the mean train descriptor of every part, references in the new
descriptor space), ``loss.png``, and ``training.json`` (settings, losses, and on the eval
frames the per-part pixel accuracy and IoU of nearest-reference assignment, and the
student/teacher agreement).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from gendp_server.fields.descriptor_net import (
    DenseDescriptorNet,
    DescriptorNetMeta,
    DescriptorNetSpec,
    save_descriptor_net,
)
from gendp_server.fields.fusion import sample_features


@dataclass
class LabelledFrames:
    """color (N, H, W, 3) uint8, labels (N, H, W) uint8 (or None), part names, sha256."""

    color: np.ndarray
    labels: np.ndarray | None
    part_names: list[str]
    sha256: str
    task: str = ""
    split: str = ""

    @classmethod
    def load(cls, path: str | Path) -> LabelledFrames:
        p = Path(path)
        h = hashlib.sha256(p.read_bytes()).hexdigest()
        with np.load(p) as d:
            labels = d["labels"] if "labels" in d.files else None
            return cls(
                color=np.ascontiguousarray(d["color"], dtype=np.uint8),
                labels=None if labels is None else np.ascontiguousarray(labels, dtype=np.uint8),
                part_names=[str(n) for n in d["part_names"]] if "part_names" in d.files else [],
                sha256=h,
                task=str(d["task"]) if "task" in d.files else "",
                split=str(d["split"]) if "split" in d.files else "",
            )

    @classmethod
    def from_store(cls, path: str | Path, every: int = 10, max_images: int = 480) -> LabelledFrames:
        """Colour and part labels of a store recorded with labels (``gendp-sim collect
        --labels``): every ``every``-th frame of every camera of every finished episode,
        thinned evenly to at most ``max_images`` images. The hash names the store's
        episode ids and the frames taken."""
        from gendp_protocols.episodes import EpisodeStore

        store = EpisodeStore(path, mode="r")
        infos = [i for i in store.episodes() if store.has_labels(i.index)]
        if not infos:
            raise ValueError(
                f"{path}: no episode has part labels (collect with `gendp-sim collect --labels`)"
            )
        names = [str(n) for n in infos[0].meta.get("part_labels", [])]
        picks = [(i, t) for i in infos for t in range(0, i.length, max(1, every))]
        n_cams = len(infos[0].cameras)
        if len(picks) * n_cams > max_images:
            keep = np.linspace(0, len(picks) - 1, max(1, max_images // n_cams)).round()
            picks = [picks[int(k)] for k in np.unique(keep)]
        color, labels = [], []
        digest = hashlib.sha256()
        by_episode: dict[int, list[int]] = {}
        for info, t in picks:
            by_episode.setdefault(info.index, []).append(t)
        for info in infos:
            ts = by_episode.get(info.index, [])
            digest.update(f"{info.episode_id}:{ts};".encode())
            if not ts:
                continue
            for cam in info.cameras:  # images are stored one frame per chunk: read only these
                for t in ts:
                    color.append(store.read_camera(info.index, cam, t, t + 1)["color"][0])
                    labels.append(store.read_labels(info.index, cam, t, t + 1)[0])
        return cls(
            color=np.ascontiguousarray(np.stack(color), dtype=np.uint8),
            labels=np.ascontiguousarray(np.stack(labels), dtype=np.uint8),
            part_names=names,
            sha256=digest.hexdigest(),
            task=str(infos[0].meta.get("task", "")),
            split=str(infos[0].meta.get("split", "")),
        )


@dataclass
class TrainSettings:
    steps: int = 1500
    batch_size: int = 8
    crop_hw: tuple[int, int] | None = None
    """Training crop (multiples of 16); default 80% of the frame size."""
    samples_per_image: int = 256
    lr: float = 3e-3
    objective: Literal["prototype", "contrastive", "both"] = "both"
    temperature: float = 0.1
    margin: float = 0.8
    """Non-match margin on unit descriptors (0.8 is cosine 0.68). Measured at 320x240, 1500
    steps, unseen separation AUC pencil / sharpener / mug_handle / branch: margin 0.5 (Dense
    Object Nets') 0.996 / 0.998 / 0.973 / 0.993; 0.8: 0.997 / 0.999 / 0.967 / 0.991; 1.2:
    0.999 / 0.997 / 0.913 / 0.987 (more contrast, but the thin mug handle merges into the
    body). docs/separation-report."""
    descriptor_dim: int = 16
    widths: tuple[int, int, int, int] = (8, 16, 32, 32)
    teacher_weight: float = 1.0
    seed: int = 0


# ------------------------------------------------------------------ augmentation
def _colour_jitter(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """x (B, 3, H, W) in [0, 1]: per image random channel order, per-channel gain,
    brightness, and grey with probability 0.2."""
    B = x.shape[0]
    perm = torch.stack([torch.randperm(3, generator=g) for _ in range(B)])
    x = torch.gather(x, 1, perm[:, :, None, None].expand_as(x))
    gain = 0.6 + 0.8 * torch.rand(B, 3, 1, 1, generator=g)
    bright = 0.7 + 0.6 * torch.rand(B, 1, 1, 1, generator=g)
    x = x * gain * bright
    grey = torch.rand(B, 1, 1, 1, generator=g) < 0.2
    x = torch.where(grey, x.mean(1, keepdim=True).expand_as(x), x)
    return x.clamp(0, 1)


def _sample_pixels(
    labels: np.ndarray, k: int, rng: np.random.Generator, valid: np.ndarray | None = None
) -> np.ndarray:
    """(k, 2) original (x, y) pixels of one (H, W) label image, each label present equally
    often (small parts such as a pencil tip get as many samples as the table)."""
    ok = np.ones_like(labels, dtype=bool) if valid is None else valid
    present = np.unique(labels[ok])
    per = rng.choice(present, size=k)
    out = np.empty((k, 2), dtype=np.float32)
    for lab in present:
        ys, xs = np.nonzero((labels == lab) & ok)
        sel = per == lab
        idx = rng.integers(0, len(xs), size=int(sel.sum()))
        out[sel, 0], out[sel, 1] = xs[idx], ys[idx]
    return out


def _augment_batch(
    frames: LabelledFrames,
    idx: np.ndarray,
    crop_hw: tuple[int, int],
    k: int,
    rng: np.random.Generator,
    g: torch.Generator,
):
    """Augmented crops (B, 3, h, w) in [-0.5, 0.5], sample pixels in the crop (B, K, 2),
    the same pixels in the original frames (B, K, 2), and their labels (B, K)."""
    H, W = frames.color.shape[1:3]
    ch, cw = crop_hw
    B = len(idx)
    src = torch.from_numpy(frames.color[idx]).permute(0, 3, 1, 2).float() / 255.0
    theta = torch.zeros(B, 2, 3)
    crop_uv, orig_uv, labs = [], [], []
    for b in range(B):
        s = math.exp(rng.uniform(math.log(0.75), math.log(1.33)))
        flip = rng.random() < 0.5
        # crop pixel centre u + 0.5 <- original x + 0.5 = cx + sx * (u + 0.5 - cw / 2)
        ox, oy = rng.uniform(0, W), rng.uniform(0, H)
        sx = -1 / s if flip else 1 / s
        cx, cy = np.clip(ox, cw / 2 / s, W - cw / 2 / s), np.clip(oy, ch / 2 / s, H - ch / 2 / s)
        if cw / s > W:
            cx = W / 2
        if ch / s > H:
            cy = H / 2
        # the same map in grid_sample's normalized coordinates (align_corners=False)
        theta[b, 0, 0], theta[b, 0, 2] = sx * cw / W, 2 * cx / W - 1
        theta[b, 1, 1], theta[b, 1, 2] = ch / s / H, 2 * cy / H - 1
        u = np.arange(cw, dtype=np.float64)
        v = np.arange(ch, dtype=np.float64)
        x_of_u = cx + sx * ((u + 0.5) - cw / 2) - 0.5
        y_of_v = cy + (1 / s) * ((v + 0.5) - ch / 2) - 0.5
        lab = frames.labels[idx[b]]
        xr = np.clip(np.round(x_of_u).astype(int), 0, W - 1)
        yr = np.clip(np.round(y_of_v).astype(int), 0, H - 1)
        inside_x = (x_of_u > -0.5) & (x_of_u < W - 0.5)
        inside_y = (y_of_v > -0.5) & (y_of_v < H - 0.5)
        crop_lab = lab[yr][:, xr]
        valid = inside_y[:, None] & inside_x[None, :]
        uv = _sample_pixels(crop_lab, k, rng, valid)
        crop_uv.append(uv)
        xo = x_of_u[uv[:, 0].astype(int)]
        yo = y_of_v[uv[:, 1].astype(int)]
        orig_uv.append(np.stack([xo, yo], 1).astype(np.float32))
        labs.append(crop_lab[uv[:, 1].astype(int), uv[:, 0].astype(int)])
    grid = F.affine_grid(theta, (B, 3, ch, cw), align_corners=False)
    x = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)
    x = _colour_jitter(x, g) - 0.5
    return (
        x,
        torch.from_numpy(np.stack(crop_uv)),
        torch.from_numpy(np.stack(orig_uv)),
        torch.from_numpy(np.stack(labs).astype(np.int64)),
    )


def _at(features: torch.Tensor, uv: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Descriptors (B, K, C) at pixels uv (B, K, 2) of (B, C, h, w) maps of images of
    ``image_hw``, sampled exactly as the fusion samples them (GenDP mode)."""
    return sample_features(features[None], uv[None], image_hw, 1.0, "gendp")[0]


# ------------------------------------------------------------------ losses
def prototype_loss(
    desc: torch.Tensor, labels: torch.Tensor, prototypes: torch.Tensor, temperature: float
) -> torch.Tensor:
    """desc (P, D), labels (P,), prototypes (L, D): CE of cosine / temperature."""
    logits = F.normalize(desc, dim=1) @ F.normalize(prototypes, dim=1).T / temperature
    return F.cross_entropy(logits, labels)


def contrastive_loss(desc: torch.Tensor, labels: torch.Tensor, margin: float) -> torch.Tensor:
    """Dense Object Nets' pixelwise loss on unit descriptors (P, D) with labels (P,)."""
    z = F.normalize(desc, dim=1)
    d = torch.cdist(z, z).clamp_min(0)
    same = labels[:, None] == labels[None, :]
    eye = torch.eye(len(labels), dtype=torch.bool)
    match = (d[same & ~eye] ** 2).mean()
    hinge = F.relu(margin - d[~same]) ** 2
    n_hard = (hinge > 0).sum().clamp_min(1)
    return match + hinge.sum() / n_hard


def distill_loss(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """(P, C) each: (1 - cos) + L1 of the unit vectors."""
    s, t = F.normalize(student, dim=1), F.normalize(teacher, dim=1)
    return (1 - (s * t).sum(1)).mean() + (s - t).abs().sum(1).mean()


# ------------------------------------------------------------------ evaluation
@torch.inference_mode()
def dense_descriptors(net: DenseDescriptorNet, color: np.ndarray, batch: int = 8) -> torch.Tensor:
    """Unit descriptors (N, H, W, D) at every pixel (bilinear from the stride-4 map)."""
    out = []
    for i in range(0, len(color), batch):
        x = torch.from_numpy(color[i : i + batch])
        f = net.forward_uint8(x)
        H, W = x.shape[1:3]
        f = F.interpolate(f, size=(H, W), mode="bilinear", align_corners=True)
        out.append(F.normalize(f, dim=1).permute(0, 2, 3, 1))
    return torch.cat(out)


def part_means(desc: torch.Tensor, labels: np.ndarray, n_labels: int) -> torch.Tensor:
    """Mean unit descriptor (L, D) of every label (zero for labels never seen)."""
    lab = torch.from_numpy(labels.astype(np.int64)).reshape(-1)
    flat = desc.reshape(-1, desc.shape[-1])
    sums = torch.zeros(n_labels, flat.shape[1]).index_add_(0, lab, flat)
    counts = torch.bincount(lab, minlength=n_labels).clamp_min(1)[:, None]
    return sums / counts


def assignment_metrics(
    desc: torch.Tensor, labels: np.ndarray, references: torch.Tensor, part_names: list[str]
) -> dict[str, Any]:
    """Nearest-reference assignment of every pixel: per-part pixel accuracy (recall) and
    IoU, mIoU over the parts present, and overall pixel accuracy."""
    pred = torch.argmax(desc.reshape(-1, desc.shape[-1]) @ F.normalize(references, dim=1).T, 1)
    pred = pred.numpy()
    true = labels.reshape(-1).astype(np.int64)
    per_part = {}
    for k, name in enumerate(part_names):
        t, p = true == k, pred == k
        if not t.any():
            continue
        per_part[name] = {
            "pixels": int(t.sum()),
            "accuracy": float((p & t).sum() / t.sum()),
            "iou": float((p & t).sum() / (p | t).sum()),
        }
    ious = [r["iou"] for r in per_part.values()]
    return {
        "pixel_accuracy": float((pred == true).mean()),
        "mean_part_accuracy": float(np.mean([r["accuracy"] for r in per_part.values()])),
        "miou": float(np.mean(ious)) if ious else float("nan"),
        "per_part": per_part,
    }


# ------------------------------------------------------------------ training
def _default_crop(hw: tuple[int, int]) -> tuple[int, int]:
    return tuple(max(16, int(0.8 * s) // 16 * 16) for s in hw)


def train_descriptor_net(
    frames: LabelledFrames,
    out: str | Path,
    settings: TrainSettings = TrainSettings(),
    eval_frames: LabelledFrames | None = None,
    teacher=None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train, save the backbone to ``out`` and return the ``training.json`` dict.

    ``teacher``: a :class:`~gendp_server.fields.backbones.Backbone` (DINOv2) to distil.
    """
    from gendp_server.fields.backbones import LearnedBackbone
    from gendp_server.fields.references import ReferenceDescriptors
    from gendp_server.training.plots import plot_loss_curve

    if frames.labels is None and teacher is None:
        raise ValueError("train-backbone: the frames have no labels and there is no teacher")
    t0 = time.monotonic()
    out = Path(out)
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    g = torch.Generator().manual_seed(settings.seed)
    N, H, W = frames.color.shape[:3]
    crop = tuple(settings.crop_hw) if settings.crop_hw else _default_crop((H, W))
    if frames.part_names:
        n_labels = len(frames.part_names)
    else:
        n_labels = 1 if frames.labels is None else int(frames.labels.max()) + 1
    spec = DescriptorNetSpec(settings.descriptor_dim, tuple(settings.widths))
    net = DenseDescriptorNet(spec)
    prototypes = torch.nn.Parameter(torch.randn(n_labels, spec.descriptor_dim))
    params = [*net.parameters(), prototypes]
    teacher_maps = head = None
    if teacher is not None:
        with torch.inference_mode():
            teacher_maps = torch.cat(
                [
                    teacher.extract(torch.from_numpy(frames.color[i : i + 8])).float().cpu()
                    for i in range(0, N, 8)
                ]
            )
        head = torch.nn.Conv2d(spec.descriptor_dim, teacher_maps.shape[1], 1)
        params += list(head.parameters())
    labels = frames.labels if frames.labels is not None else np.zeros((N, H, W), np.uint8)
    frames_l = LabelledFrames(frames.color, labels, frames.part_names, frames.sha256)
    opt = torch.optim.Adam(params, lr=settings.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, settings.lr, total_steps=settings.steps, pct_start=0.1
    )
    use_labels = frames.labels is not None
    history: dict[str, list[float]] = {"loss": [], "label": [], "distill": []}
    bar = tqdm(range(settings.steps), desc="train-backbone", unit="step", disable=not progress)
    net.train()
    for _ in bar:
        idx = rng.integers(0, N, size=settings.batch_size)
        x, crop_uv, orig_uv, lab = _augment_batch(
            frames_l, idx, crop, settings.samples_per_image, rng, g
        )
        feat = net(x)
        desc = _at(feat, crop_uv, crop)
        flat, flat_lab = desc.reshape(-1, desc.shape[-1]), lab.reshape(-1)
        label_loss = torch.zeros(())
        if use_labels:
            if settings.objective in ("prototype", "both"):
                label_loss = label_loss + prototype_loss(
                    flat, flat_lab, prototypes, settings.temperature
                )
            if settings.objective in ("contrastive", "both"):
                sub = torch.randperm(len(flat), generator=g)[:1024]
                label_loss = label_loss + contrastive_loss(
                    flat[sub], flat_lab[sub], settings.margin
                )
        dl = torch.zeros(())
        if teacher_maps is not None:
            s = _at(head(feat), crop_uv, crop).reshape(-1, teacher_maps.shape[1])
            t = _at(teacher_maps[idx], orig_uv, (H, W)).reshape(-1, teacher_maps.shape[1])
            dl = distill_loss(s, t)
        loss = label_loss + settings.teacher_weight * dl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        history["loss"].append(float(loss.detach()))
        history["label"].append(float(label_loss.detach()))
        history["distill"].append(float(dl.detach()))
        bar.set_postfix(loss=f"{history['loss'][-1]:.3f}")
    bar.close()
    net.eval()

    meta = DescriptorNetMeta(
        spec=spec,
        train_image_hw=(H, W),
        training_data_sha256=frames.sha256,
        part_names=list(frames.part_names),
        training={
            **{k: v for k, v in asdict(settings).items()},
            "crop_hw": list(crop),
            "task": frames.task,
            "split": frames.split,
            "n_images": int(N),
            "teacher": getattr(teacher, "name", None) or (teacher and teacher.kind),
        },
    )
    save_descriptor_net(net, meta, out)
    backbone = LearnedBackbone.from_dir(out)
    result: dict[str, Any] = {
        "descriptor_space": backbone.descriptor_space,
        "weights_sha256": backbone.weights_sha256,
        "meta": meta.to_json(),
        "first_loss_mean": float(np.mean(history["loss"][: max(1, len(history["loss"]) // 10)])),
        "last_loss_mean": float(np.mean(history["loss"][-max(1, len(history["loss"]) // 10) :])),
        "history": history,
    }
    if use_labels:
        train_desc = dense_descriptors(net, frames.color)
        refs = part_means(train_desc, frames.labels, n_labels)
        seen = np.bincount(frames.labels.reshape(-1), minlength=n_labels) > 0
        names = [n for n, s in zip(frames.part_names, seen) if s]
        ReferenceDescriptors(
            names=names,
            descriptors=refs[torch.from_numpy(seen)].numpy(),
            descriptor_space=backbone.descriptor_space,
            backbone_model=str(out),
        ).save(out / "part_references")
        result["train_metrics"] = assignment_metrics(
            train_desc, frames.labels, refs, frames.part_names
        )
        if eval_frames is not None and eval_frames.labels is not None:
            ev = dense_descriptors(net, eval_frames.color)
            result["eval_metrics"] = {
                "split": eval_frames.split,
                "n_images": len(eval_frames.color),
                "references": "mean train descriptor of each part",
                **assignment_metrics(ev, eval_frames.labels, refs, frames.part_names),
            }
    if teacher is not None:
        agree_frames = eval_frames if eval_frames is not None else frames
        result["teacher_agreement"] = teacher_agreement(net, head, teacher, agree_frames.color)
        result["teacher_agreement"]["frames"] = "eval" if eval_frames is not None else "train"
    result["seconds"] = round(time.monotonic() - t0, 1)
    plot_loss_curve(history["loss"], [], out / "loss.png")
    (out / "training.json").write_text(json.dumps(result, indent=2))
    return result


@torch.inference_mode()
def teacher_agreement(net, head, teacher, color: np.ndarray) -> dict[str, float]:
    """Mean and 10th-percentile cosine of the student's projected descriptors and the
    teacher's features, on the teacher's patch grid (teacher map resolution)."""
    cos = []
    for i in range(0, len(color), 8):
        x = torch.from_numpy(color[i : i + 8])
        t = teacher.extract(x).float().cpu()
        s = head(net.forward_uint8(x))
        s = F.interpolate(s, size=t.shape[-2:], mode="bilinear", align_corners=False)
        cos.append(F.cosine_similarity(s, t, dim=1).reshape(-1))
    c = torch.cat(cos)
    return {"mean_cosine": float(c.mean()), "p10_cosine": float(c.quantile(0.1))}
