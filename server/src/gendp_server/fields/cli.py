"""``gendp-fields``: make reference descriptors, draw fields, export DINOv2 to ONNX.

    gendp-fields make-references --backbone dinov2 --model facebook/dinov2-small \\
        --images a.png b.png --points picks.json --out refs/
    gendp-fields make-references ... --point "mug handle:0:312,240" --point "mug handle:1:300,251"
    gendp-fields make-references ... --click "mug handle" --click "knife handle"   (needs a display)
    gendp-fields pictures --obs obs.msgpack --references refs/ --out pics/
    gendp-fields pictures --episodes store/ --episode 0 --t 10 --config fields.yaml --out pics/
    gendp-fields pictures --synthetic --out pics/
    gendp-fields export-onnx --model facebook/dinov2-small --out dinov2s.onnx
    gendp-fields train-backbone --frames train.npz --eval-frames unseen.npz --out student/
    gendp-fields train-backbone --episodes demos.zarr --eval-frames unseen.npz --out student/
    gendp-fields train-backbone ... --teacher dinov2 --model facebook/dinov2-small
    gendp-fields make-references --backbone learned --model student/ ...
    gendp-fields calibrate-references --backbone learned --model student/ \\
        --references refs/ --episodes demos.zarr --channels channels.json --parts parts.json

``train.npz`` comes from ``gendp-sim labelled-frames`` (colour, depth, part labels);
``--episodes`` takes a store collected with ``gendp-sim collect --labels``.

``picks.json``: ``{"NAME": {"IMAGE": [[x, y], ...], ...}, ...}`` where IMAGE is an index
into ``--images``, the path given there, or its file name.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

from gendp_server.fields.backbones import (
    Dinov2Backbone,
    RgbBackbone,
    export_dinov2_onnx,
    load_backbone,
)
from gendp_server.fields.config import BackboneConfig, FieldsConfig, resolve_backbone_beside
from gendp_server.fields.reference_maker import (
    Picks,
    image_features,
    make_references,
    write_previews,
)
from gendp_server.fields.references import ReferenceDescriptors


def load_config(path: str | None) -> FieldsConfig:
    """A FieldsConfig from a JSON or YAML file (defaults without a path): either a fields
    mapping or a training config's ``fields`` section. A relative ``backbone.model`` that
    names a path beside the file is read from there, as ``gendp-train`` reads it."""
    if not path:
        return FieldsConfig()
    text = Path(path).read_text()
    if path.endswith((".yaml", ".yml")):
        import yaml

        data = yaml.safe_load(text) or {}
    else:
        data = json.loads(text)
    fields = data.get("fields", data)
    resolve_backbone_beside(fields, Path(path).parent)
    return FieldsConfig.model_validate(fields)


def _backbone_config(args: argparse.Namespace, base: BackboneConfig) -> BackboneConfig:
    update = {}
    if getattr(args, "backbone", None):
        update["kind"] = args.backbone
    if getattr(args, "model", None):
        update["model"] = args.model
    if getattr(args, "input_hw", None):
        update["input_hw"] = tuple(args.input_hw)
    if getattr(args, "prescale", None) is not None:
        update["prescale"] = args.prescale
    return BackboneConfig.model_validate({**base.model_dump(), **update})


def read_image(path: str) -> np.ndarray:
    import imageio.v3 as iio

    im = iio.imread(path)
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, axis=2)
    return np.ascontiguousarray(im[..., :3].astype(np.uint8))


def parse_picks(images: list[str], points_json: str | None, point_args: list[str] | None) -> Picks:
    """Picks from a JSON file and/or ``NAME:IMAGE:X,Y`` arguments."""

    def image_index(key: str) -> int:
        if key.isdigit():
            return int(key)
        for i, p in enumerate(images):
            if key in (p, Path(p).name):
                return i
        raise ValueError(f"picks: image {key!r} is not one of --images {images}")

    picks: Picks = {}
    if points_json:
        data = json.loads(Path(points_json).read_text())
        for name, per_image in data.items():
            for key, pixels in per_image.items():
                picks.setdefault(name, {}).setdefault(image_index(str(key)), []).extend(
                    (float(x), float(y)) for x, y in pixels
                )
    for arg in point_args or []:
        try:
            name, key, xy = arg.rsplit(":", 2)
            x, y = (float(v) for v in xy.split(","))
        except ValueError:
            raise ValueError(f"--point: {arg!r} is not NAME:IMAGE:X,Y") from None
        picks.setdefault(name, {}).setdefault(image_index(key), []).append((x, y))
    return picks


def click_picks(images: list[np.ndarray], names: list[str], image_names: list[str]) -> Picks:
    """Collect picks by clicking in an OpenCV window (left click adds, Enter/Space next, Esc quits)."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise RuntimeError("--click: no display (DISPLAY is not set); use --points or --point")
    import cv2

    picks: Picks = {}
    for name in names:
        for i, im in enumerate(images):
            clicked: list[tuple[float, float]] = []
            title = f"{name}: click points on {Path(image_names[i]).name}, Enter = next"

            def on_mouse(event: int, x: int, y: int, _flags: int, _param: object) -> None:
                if event == cv2.EVENT_LBUTTONDOWN:
                    clicked.append((float(x), float(y)))  # noqa: B023

            cv2.namedWindow(title)
            cv2.setMouseCallback(title, on_mouse)
            while True:
                show = cv2.cvtColor(im, cv2.COLOR_RGB2BGR)
                for x, y in clicked:
                    cv2.drawMarker(show, (int(x), int(y)), (255, 255, 0), cv2.MARKER_CROSS, 14, 2)
                cv2.imshow(title, show)
                key = cv2.waitKey(30) & 0xFF
                if key in (13, 10, 32):
                    break
                if key == 27:
                    cv2.destroyAllWindows()
                    raise KeyboardInterrupt("picking cancelled")
            cv2.destroyWindow(title)
            if clicked:
                picks.setdefault(name, {})[i] = clicked
    return picks


def cmd_make_references(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    bb_cfg = _backbone_config(args, cfg.backbone)
    backbone = load_backbone(bb_cfg, args.device)
    images = [read_image(p) for p in args.images]
    if args.click:
        picks = click_picks(images, args.click, args.images)
    else:
        picks = parse_picks(args.images, args.points, args.point)
    if not picks:
        raise SystemExit(
            "make-references: give --points FILE, --point NAME:IMAGE:X,Y or --click NAME"
        )
    feats = image_features(backbone, images)
    refs = make_references(
        backbone,
        images,
        picks,
        image_names=list(args.images),
        feature_sampling=cfg.feature_sampling,
        backbone_model=bb_cfg.model or bb_cfg.kind,
        features=feats,
    )
    out = refs.save(args.out)
    previews = write_previews(
        out,
        refs,
        images,
        feats,
        backbone.sampling_prescale,
        list(args.images),
        cfg.feature_sampling,
    )
    print(
        f"wrote {len(refs)} references ({refs.descriptor_space}, dim {refs.feature_dim}) to {out}"
    )
    for p in previews:
        print(f"  preview {p}")
    return 0


def _observation(args: argparse.Namespace):
    from gendp_protocols.codec import decode
    from gendp_protocols.messages import Observation

    if args.obs:
        return decode(Path(args.obs).read_bytes(), expect=Observation), Path(args.obs).stem
    if args.episodes:
        from gendp_protocols.episodes import EpisodeStore

        store = EpisodeStore(args.episodes)
        return store.read_observation(args.episode, args.t), f"ep{args.episode}_t{args.t}"
    if args.synthetic:
        from gendp_protocols.synthetic import SyntheticScene

        return SyntheticScene().observation(), "synthetic"
    raise SystemExit(
        "pictures: give --obs FILE, --episodes DIR (with --episode/--t) or --synthetic"
    )


@torch.inference_mode()
def channel_maps(pipe, images: np.ndarray) -> np.ndarray:
    """(V, H, W, M) per-pixel semantic channels of (V, H, W, 3) uint8 images: the
    backbone's features upsampled to the image, cosine to each reference, clamped."""
    from gendp_server.fields.semantic import semantic_fields

    V, H, W = images.shape[:3]
    feats = pipe.backbone.extract(torch.from_numpy(images)).float().cpu()
    feats = torch.nn.functional.interpolate(feats, size=(H, W), mode="bilinear")
    flat = feats.permute(0, 2, 3, 1).reshape(V, H * W, -1)
    refs = torch.from_numpy(pipe.references.descriptors.copy())
    rng = pipe.references.calibration_range()
    cal = None if rng is None else tuple(torch.from_numpy(a) for a in rng)
    return semantic_fields(flat, refs, cal).reshape(V, H, W, -1).numpy()


def cmd_pictures(args: argparse.Namespace) -> int:
    from gendp_server.fields.pictures import export_ply, render_overlay, render_png
    from gendp_server.fields.pipeline import FieldsPipeline

    cfg = load_config(args.config)
    cfg = cfg.model_copy(update={"backbone": _backbone_config(args, cfg.backbone)})
    if args.num_points:
        cfg = cfg.model_copy(update={"num_points": args.num_points})
    refs = ReferenceDescriptors.load(args.references) if args.references else None
    if refs is None and args.synthetic and cfg.backbone.kind == "rgb":
        from gendp_protocols.synthetic import SyntheticScene

        scene = SyntheticScene()
        colors = np.array([o.color for o in scene.objects], dtype=np.float32)
        refs = ReferenceDescriptors(
            names=[o.name for o in scene.objects],
            descriptors=colors / 255.0 - RgbBackbone.centre,
            descriptor_space=RgbBackbone.descriptor_space,
            backbone_model="rgb",
        )
    obs, stem = _observation(args)
    pipe = FieldsPipeline(cfg, refs, device=args.device)
    out = pipe.compute([obs], with_colors=True)[0]
    out_dir = Path(args.out)
    png = render_png(out, out_dir / f"{stem}_fields.png", title=f"{stem}  K={len(out.points)}")
    plys = export_ply(out, out_dir, stem)
    print(f"wrote {png}")
    if refs is not None:
        images = np.stack([c.color for c in obs.cameras])
        overlay = render_overlay(
            images,
            channel_maps(pipe, images),
            list(refs.names),
            out_dir / f"{stem}_overlay.png",
            [c.name for c in obs.cameras],
            f"{stem}: each channel per pixel ({cfg.backbone.kind} backbone)",
        )
        print(f"wrote {overlay}")
    for p in plys:
        print(f"wrote {p}")
    print("timings ms: " + ", ".join(f"{k}={v:.1f}" for k, v in out.timings.items()))
    return 0


def check_onnx_agreement(
    backbone: Dinov2Backbone, onnx_path: str | Path, images: torch.Tensor
) -> tuple[float, float]:
    """(max abs difference, min per-location cosine similarity) of ONNX vs torch features."""
    from gendp_server.fields.backbones import OnnxBackbone

    ref = backbone.extract(images).float().cpu()
    got = OnnxBackbone(onnx_path).extract(images).float().cpu()
    cos = torch.nn.functional.cosine_similarity(ref, got, dim=1)
    return float((ref - got).abs().max()), float(cos.min())


def cmd_export_onnx(args: argparse.Namespace) -> int:
    bb_cfg = BackboneConfig(
        kind="dinov2",
        model=args.model,
        input_hw=tuple(args.input_hw),
        prescale=args.prescale,
        dtype="float32",
    )
    backbone = Dinov2Backbone.load(bb_cfg, "cpu")
    path = export_dinov2_onnx(backbone, args.out)
    rng = np.random.default_rng(0)
    H, W = round(bb_cfg.input_hw[0] / bb_cfg.prescale), round(bb_cfg.input_hw[1] / bb_cfg.prescale)
    images = torch.from_numpy(rng.integers(0, 256, (2, H, W, 3), dtype=np.uint8))
    max_abs, min_cos = check_onnx_agreement(backbone, path, images)
    ok = min_cos >= args.min_cosine
    print(
        f"wrote {path}; agreement on 2 random {W}x{H} images: max |diff| {max_abs:.2e}, "
        f"min cosine {min_cos:.6f} ({'ok' if ok else 'DISAGREES'})"
    )
    return 0 if ok else 1


def cmd_train_backbone(args: argparse.Namespace) -> int:
    from gendp_server.training.descriptors import (
        LabelledFrames,
        TrainSettings,
        train_descriptor_net,
    )

    if args.threads:
        torch.set_num_threads(args.threads)
    if bool(args.frames) == bool(args.episodes):
        raise SystemExit("train-backbone: give one of --frames (npz) or --episodes (store)")
    if args.frames:
        frames = LabelledFrames.load(args.frames)
    else:
        frames = LabelledFrames.from_store(args.episodes, args.frame_every, args.max_images)
        print(f"train-backbone: {len(frames.color)} labelled images from {args.episodes}")
    eval_frames = LabelledFrames.load(args.eval_frames) if args.eval_frames else None
    teacher = None
    if args.teacher == "dinov2":
        if not args.model:
            raise SystemExit("train-backbone: --teacher dinov2 needs --model (hub id or dir)")
        H, W = frames.color.shape[1:3]
        hw = tuple(args.teacher_input_hw or (max(14, H // 14 * 14), max(14, W // 14 * 14)))
        teacher = Dinov2Backbone.load(
            BackboneConfig(kind="dinov2", model=args.model, input_hw=hw, prescale=1.0),
            "cpu",
        )
    settings = TrainSettings(
        steps=args.steps,
        batch_size=args.batch_size,
        crop_hw=tuple(args.crop_hw) if args.crop_hw else None,
        lr=args.lr,
        objective=args.objective,
        descriptor_dim=args.dim,
        **{k: v for k in ("margin", "temperature") if (v := getattr(args, k)) is not None},
        widths=tuple(args.widths),
        seed=args.seed,
    )
    res = train_descriptor_net(frames, args.out, settings, eval_frames, teacher)
    print(
        f"wrote {args.out} ({res['descriptor_space']}, D={settings.descriptor_dim}); loss "
        f"{res['first_loss_mean']:.3f} -> {res['last_loss_mean']:.3f} in {res['seconds']} s"
    )
    for key in ("train_metrics", "eval_metrics"):
        if key in res:
            m = res[key]
            print(
                f"  {key}: mIoU {m['miou']:.3f}, mean part accuracy "
                f"{m['mean_part_accuracy']:.3f}, pixel accuracy {m['pixel_accuracy']:.3f}"
            )
    if "teacher_agreement" in res:
        print(f"  student/teacher cosine: {res['teacher_agreement']['mean_cosine']:.3f}")
    return 0


def cmd_calibrate_references(args: argparse.Namespace) -> int:
    from gendp_protocols.episodes import EpisodeStore

    from gendp_server.fields import calibration as cal
    from gendp_server.fields.pipeline import FieldsPipeline

    cfg = load_config(args.config)
    cfg = cfg.model_copy(update={"backbone": _backbone_config(args, cfg.backbone)})
    refs = ReferenceDescriptors.load(args.references)
    if refs.calibration:
        raise SystemExit(
            f"calibrate-references: {args.references} is calibrated already; calibrate the "
            "references make-references wrote"
        )
    pipe = FieldsPipeline(cfg, refs, device=args.device)  # refuses another descriptor space
    channels = json.loads(Path(args.channels).read_text()) if args.channels else {}
    channels = {n: channels.get(n, n) for n in refs.names}
    parts = json.loads(Path(args.parts).read_text()) if args.parts else {}
    store = EpisodeStore(args.episodes, mode="r")
    splits = {str(i.meta.get("split", "")) for i in store.episodes()} - {""}
    if splits - {"train"}:
        raise SystemExit(
            f"calibrate-references: {args.episodes} holds the {sorted(splits)} split(s); "
            "calibrate on train-split episodes only (the unseen split is for measuring)"
        )
    try:
        values, labels, names, sha = cal.field_values(
            pipe, store, args.frame_every, args.max_frames, args.label_tol_m
        )
        part_names = list(parts.get("names") or names)
        if not part_names:
            raise ValueError(f"{args.episodes} names no part labels; give --parts")
        fitted = cal.fit(values, labels, part_names, channels, parts.get("objects"), args.quantile)
    except ValueError as e:
        raise SystemExit(f"calibrate-references: {e}") from None
    print(f"calibrate-references: {len(values)} labelled field points from {args.episodes}")
    refs.calibration = cal.to_json(
        fitted, {"episodes": str(args.episodes), "frames_sha256": sha,
                 "points": int(len(values)), "channels": channels,
                 "fields_cache_key": pipe.cache_key()},
    )  # fmt: skip
    out = refs.save(args.out or args.references)
    cal.plot(out / "calibration.png", values, labels, part_names, fitted)
    for name, c in fitted.items():
        against = ", ".join(f"{p} {s['median']:.3f}" for p, s in c.stats.get("against", {}).items())
        note = f" ({c.stats['identity']})" if "identity" in c.stats else ""
        print(
            f"  {name}: lo {c.lo:.3f} -> 0, hi {c.hi:.3f} -> 1{note}; medians: own "
            f"{c.stats['own_median']:.3f}, {against}"
        )
    print(f"wrote calibrated references to {out} (picture {out / 'calibration.png'})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gendp-fields", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    def backbone_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--config", help="FieldsConfig JSON/YAML (a 'fields' key or the config)")
        sp.add_argument("--backbone", choices=["rgb", "dinov2", "onnx", "learned"])
        sp.add_argument(
            "--model", help="hub id, local directory, .onnx path or learned backbone directory"
        )
        sp.add_argument("--input-hw", type=int, nargs=2, metavar=("H", "W"))
        sp.add_argument("--prescale", type=float)
        sp.add_argument("--device", default="cpu")

    mr = sub.add_parser("make-references", help="reference descriptors from picked pixels")
    backbone_args(mr)
    mr.add_argument("--images", nargs="+", required=True)
    mr.add_argument("--points", help="picks JSON: {NAME: {IMAGE: [[x, y], ...]}}")
    mr.add_argument("--point", action="append", help="NAME:IMAGE:X,Y (repeatable)")
    mr.add_argument("--click", action="append", metavar="NAME", help="pick NAME by clicking")
    mr.add_argument("--out", required=True, help="output directory")
    mr.set_defaults(func=cmd_make_references)

    cr = sub.add_parser(
        "calibrate-references",
        help="map each channel onto [0, 1] where it separates its part (train-split labels)",
    )
    backbone_args(cr)
    cr.add_argument("--references", required=True, help="reference directory to calibrate")
    cr.add_argument("--episodes", required=True,
                    help="train-split store collected with `gendp-sim collect --labels`")  # fmt: skip
    cr.add_argument("--channels", help="JSON {channel: part or object} (default: the names)")
    cr.add_argument("--parts", help="JSON {names: [...], objects: {object: [parts]}}")
    cr.add_argument("--frame-every", type=int, default=10)
    cr.add_argument("--max-frames", type=int, default=200)
    cr.add_argument("--label-tol-m", type=float, default=0.01,
                    help="a point takes the label of the view whose depth agrees within this")  # fmt: skip
    cr.add_argument("--quantile", type=float, default=0.5,
                    help="lo: this quantile of the channel on the strongest other part")  # fmt: skip
    cr.add_argument("--out", help="output directory (default: in place)")
    cr.set_defaults(func=cmd_calibrate_references)

    pc = sub.add_parser("pictures", help="PNG + PLY of the semantic fields of one observation")
    backbone_args(pc)
    pc.add_argument("--obs", help="msgpack-encoded Observation file")
    pc.add_argument("--episodes", help="episode store directory")
    pc.add_argument("--episode", type=int, default=0)
    pc.add_argument("--t", type=int, default=0)
    pc.add_argument("--synthetic", action="store_true", help="the built-in synthetic scene")
    pc.add_argument("--references", help="reference descriptor directory")
    pc.add_argument("--num-points", type=int)
    pc.add_argument("--out", required=True)
    pc.set_defaults(func=cmd_pictures)

    ex = sub.add_parser("export-onnx", help="export a DINOv2 to ONNX and check agreement")
    ex.add_argument("--model", required=True, help="hub id or local directory")
    ex.add_argument("--out", required=True)
    ex.add_argument("--input-hw", type=int, nargs=2, default=(336, 448), metavar=("H", "W"))
    ex.add_argument("--prescale", type=float, default=0.5)
    ex.add_argument("--min-cosine", type=float, default=0.999)
    ex.set_defaults(func=cmd_export_onnx)

    tb = sub.add_parser("train-backbone", help="train the learned dense descriptor backbone")
    tb.add_argument("--frames", help="npz of gendp-sim labelled-frames (train)")
    tb.add_argument("--episodes", help="episode store recorded with `gendp-sim collect --labels`")
    tb.add_argument("--frame-every", type=int, default=10, help="--episodes: every k-th frame")
    tb.add_argument("--max-images", type=int, default=480, help="--episodes: at most this many")
    tb.add_argument("--eval-frames", help="npz of held-out (unseen-split) labelled frames")
    tb.add_argument("--out", required=True, help="output directory (the backbone)")
    tb.add_argument("--steps", type=int, default=1500)
    tb.add_argument("--batch-size", type=int, default=8)
    tb.add_argument("--crop-hw", type=int, nargs=2, metavar=("H", "W"))
    tb.add_argument("--lr", type=float, default=3e-3)
    tb.add_argument("--objective", default="both", choices=["prototype", "contrastive", "both"])
    tb.add_argument("--dim", type=int, default=16, help="descriptor dimension D")
    tb.add_argument("--margin", type=float, default=None,
                    help="contrastive non-match margin, a unit-descriptor distance "
                    "(default: TrainSettings')")  # fmt: skip
    tb.add_argument("--temperature", type=float, default=None,
                    help="prototype head temperature (default: TrainSettings')")  # fmt: skip
    tb.add_argument("--widths", type=int, nargs=4, default=(8, 16, 32, 32))
    tb.add_argument("--teacher", choices=["dinov2"], help="distil this teacher's features")
    tb.add_argument("--model", help="the teacher's hub id or local directory")
    tb.add_argument("--teacher-input-hw", type=int, nargs=2, metavar=("H", "W"))
    tb.add_argument("--seed", type=int, default=0)
    tb.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    tb.set_defaults(func=cmd_train_backbone)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from gendp_server.memory import keep_freed_memory

    keep_freed_memory()  # fields and backbone training allocate the same buffers per frame
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
