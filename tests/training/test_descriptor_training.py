"""The learned backbone trained briefly on a few real train-split renders separates the
parts on unseen instances better than chance (scripts/separation.py's own measurement)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sapien")

ROOT = Path(__file__).resolve().parents[2]
W, H = "80", "60"


def load_separation():
    spec = importlib.util.spec_from_file_location("separation", ROOT / "scripts/separation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_trained_briefly_it_separates_unseen_parts(tmp_path: Path) -> None:
    from gendp_server.fields.cli import main as fields_main
    from gendp_sim.cli import main as sim_main

    common = ["--task", "insert_pencil", "--width", W, "--height", H]
    assert sim_main(["labelled-frames", *common, "--episodes", "2", "--out",
                     str(tmp_path / "train.npz")]) == 0  # fmt: skip
    assert sim_main(["labelled-frames", *common, "--split", "unseen", "--episodes", "1",
                     "--steps", "0", "--out", str(tmp_path / "unseen.npz")]) == 0  # fmt: skip
    with np.load(tmp_path / "train.npz") as d:
        assert d["labels"].shape == d["color"].shape[:3] and str(d["split"]) == "train"
    student = tmp_path / "student"
    assert fields_main(["train-backbone", "--frames", str(tmp_path / "train.npz"),
                        "--eval-frames", str(tmp_path / "unseen.npz"), "--out", str(student),
                        "--steps", "250", "--threads", "1"]) == 0  # fmt: skip
    res = json.loads((student / "training.json").read_text())
    ev = res["eval_metrics"]
    assert ev["split"] == "test" and 0 <= ev["miou"] <= 1 and "pencil_body" in ev["per_part"]
    assert res["last_loss_mean"] < res["first_loss_mean"]
    assert (student / "loss.png").is_file() and (student / "part_references").is_dir()

    sep = load_separation()
    out = tmp_path / "sep"
    assert sep.main(["--task", "insert_pencil", "--split", "unseen", "--episodes", "2",
                     "--steps", "0", "60", "--width", W, "--height", H,
                     "--backbone", "learned", "--model", str(student), "--out", str(out)]) == 0  # fmt: skip
    result = json.loads((out / "separation.json").read_text())
    assert result["descriptor_space"] == res["descriptor_space"]
    aucs = {k: r["auc"] for k, r in result["channels"].items()}
    print("unseen AUC", aucs, "eval", {k: ev[k] for k in ("miou", "mean_part_accuracy")})
    # better than chance on every channel (pooled over 2 episodes at 80x60 after 250
    # steps: 0.70 pencil / 0.97 sharpener with margin 0.8, 0.82 / 0.88 with 1.2)
    assert all(a > 0.55 for a in aucs.values()) and np.mean(list(aucs.values())) > 0.7, aucs


def test_trains_on_a_store_collected_with_labels(tmp_path: Path) -> None:
    """`gendp-sim collect --labels` then `train-backbone --episodes STORE`: the demo's path."""
    from gendp_protocols.episodes import EpisodeStore
    from gendp_server.fields.cli import main as fields_main
    from gendp_server.training.descriptors import LabelledFrames
    from gendp_sim.cli import main as sim_main

    store = tmp_path / "demos.zarr"
    assert sim_main(["collect", "--task", "insert_pencil", "--width", W, "--height", H,
                     "--episodes", "1", "--record-every", "8", "--labels",
                     "--out", str(store)]) == 0  # fmt: skip
    st = EpisodeStore(store, mode="r")
    (info,) = st.episodes()
    assert st.has_labels(info.index)
    frames = LabelledFrames.from_store(store, every=5, max_images=16)
    assert len(frames.color) <= 16 and frames.labels.shape == frames.color.shape[:3]
    assert frames.part_names == info.meta["part_labels"] and frames.split == "train"
    assert frames.labels.max() < len(frames.part_names)
    # the same frames give the same hash; other frames another
    assert LabelledFrames.from_store(store, every=5, max_images=16).sha256 == frames.sha256
    assert LabelledFrames.from_store(store, every=3, max_images=16).sha256 != frames.sha256
    student = tmp_path / "student"
    assert fields_main(["train-backbone", "--episodes", str(store), "--frame-every", "5",
                        "--out", str(student), "--steps", "20", "--threads", "1"]) == 0  # fmt: skip
    meta = json.loads((student / "descriptor.json").read_text())
    used = LabelledFrames.from_store(store, every=5)  # the CLI's default --max-images
    assert meta["training_data_sha256"] == used.sha256
    assert meta["training"]["n_images"] == len(used.color)
    with pytest.raises(SystemExit, match="one of --frames"):
        fields_main(["train-backbone", "--out", str(tmp_path / "x")])

    # calibrate-references on the same store: the constants come from its labels, the
    # fields apply them (monotone: the calibrated channel is the raw one rescaled)
    from gendp_server.fields.config import BackboneConfig, FieldsConfig
    from gendp_server.fields.pipeline import FieldsPipeline
    from gendp_server.fields.references import ReferenceDescriptors

    parts = ReferenceDescriptors.load(student / "part_references")
    pick = {"pencil": "pencil_tip", "sharpener": "sharpener_body"}
    ReferenceDescriptors(
        list(pick),
        np.stack([parts.descriptors[parts.names.index(p)] for p in pick.values()]),
        parts.descriptor_space,
    ).save(tmp_path / "refs")
    (tmp_path / "channels.json").write_text(
        json.dumps({"pencil": "pencil", "sharpener": "sharpener"})
    )
    objects = {"pencil": ["pencil_body", "pencil_tip", "pencil_eraser"],
               "sharpener": ["sharpener_body", "sharpener_hole"]}  # fmt: skip
    (tmp_path / "parts.json").write_text(json.dumps({"objects": objects}))
    assert fields_main(["calibrate-references", "--backbone", "learned", "--model", str(student),
                        "--references", str(tmp_path / "refs"), "--episodes", str(store),
                        "--channels", str(tmp_path / "channels.json"),
                        "--parts", str(tmp_path / "parts.json"), "--frame-every", "5",
                        "--out", str(tmp_path / "cal")]) == 0  # fmt: skip
    calibrated = ReferenceDescriptors.load(tmp_path / "cal")
    assert (tmp_path / "cal" / "calibration.png").is_file()
    c = calibrated.calibration["channels"]
    assert c["pencil"]["stats"]["own"] == objects["pencil"]
    assert set(c["pencil"]["stats"]["against"]) <= set(objects["sharpener"])
    assert calibrated.calibration["source"]["frames_sha256"]
    lo, hi = calibrated.calibration_range()
    cfg = FieldsConfig(backbone=BackboneConfig(kind="learned", model=str(student)), num_points=128)
    obs = st.read_observation(info.index, 0)
    raw = FieldsPipeline(cfg, ReferenceDescriptors.load(tmp_path / "refs")).compute([obs])[0]
    out = FieldsPipeline(cfg, calibrated).compute([obs])[0]
    assert np.allclose(out.points, raw.points)
    want = np.clip((raw.semantic - lo) / (hi - lo), 0, 1)
    assert np.allclose(out.semantic, want, atol=1e-5)
    with pytest.raises(SystemExit, match="calibrated already"):
        fields_main(["calibrate-references", "--backbone", "learned", "--model", str(student),
                     "--references", str(tmp_path / "cal"), "--episodes", str(store)])  # fmt: skip
    with pytest.raises(SystemExit, match="names no part"):
        fields_main(["calibrate-references", "--backbone", "learned", "--model", str(student),
                     "--references", str(tmp_path / "refs"), "--episodes", str(store),
                     "--out", str(tmp_path / "cal2")])  # fmt: skip
