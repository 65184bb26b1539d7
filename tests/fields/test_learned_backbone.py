"""The ``learned`` backbone: loading, its descriptor space, serving through the fields
pipeline and the policy service, and DINOv2 distillation into it (random weights)."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from gendp_protocols.synthetic import default_cameras
from gendp_server.fields import BackboneConfig, FieldsConfig, FieldsPipeline, load_backbone
from gendp_server.fields.backbones import BackboneUnavailable, LearnedBackbone
from gendp_server.fields.cli import main
from gendp_server.fields.descriptor_net import (
    META_FILE,
    WEIGHTS_FILE,
    DenseDescriptorNet,
    DescriptorNetMeta,
    DescriptorNetSpec,
    save_descriptor_net,
)
from gendp_server.fields.references import ReferenceDescriptors, ReferenceMismatch


def save_random_net(d: Path, seed: int = 0, dim: int = 8) -> Path:
    torch.manual_seed(seed)
    spec = DescriptorNetSpec(dim, (8, 8, 16, 16))
    meta = DescriptorNetMeta(spec, (120, 160), "0" * 64, ["background", "a", "b"])
    return save_descriptor_net(DenseDescriptorNet(spec), meta, d)


@pytest.fixture(scope="module")
def net_dir(tmp_path_factory) -> Path:
    return save_random_net(tmp_path_factory.mktemp("learned"))


def test_output_stride_4_at_both_sizes(net_dir: Path) -> None:
    bb = load_backbone(BackboneConfig(kind="learned", model=str(net_dir)))
    for H, W in ((240, 320), (480, 640), (60, 80)):
        f = bb.extract(torch.zeros(2, H, W, 3, dtype=torch.uint8))
        assert f.shape == (2, 8, -(-H // 4), -(-W // 4)) and f.dtype == torch.float32


def test_large_views_run_a_bounded_number_of_pixels_per_pass(net_dir: Path) -> None:
    """At 640x480 the views go through one by one (LEARNED_PIXELS_PER_PASS), with the same
    descriptors as one pass over all of them; at 320x240 in one pass."""
    from gendp_server.fields.backbones import LEARNED_PIXELS_PER_PASS

    bb = LearnedBackbone.from_dir(net_dir)
    calls: list[int] = []
    hook = bb.net.register_forward_hook(lambda m, i, o: calls.append(int(i[0].shape[0])))
    try:
        for H, W, passes in ((240, 320, [4]), (480, 640, [1, 1, 1, 1])):
            assert LEARNED_PIXELS_PER_PASS // (H * W) == passes[0]
            images = torch.from_numpy(
                np.random.default_rng(H).integers(0, 256, (4, H, W, 3), dtype=np.uint8)
            )
            calls.clear()
            f = bb.extract(images)
            assert calls == passes
            with torch.inference_mode():
                whole = bb.net.forward_uint8(images).float()
            torch.testing.assert_close(f, whole, rtol=1e-5, atol=1e-5)
    finally:
        hook.remove()


def test_descriptor_space_is_the_weights_sha(net_dir: Path, tmp_path: Path) -> None:
    bb = LearnedBackbone.from_dir(net_dir / WEIGHTS_FILE)  # the file works as well as the dir
    assert bb.descriptor_space == "learned@" + bb.weights_sha256[:16]
    other = LearnedBackbone.from_dir(save_random_net(tmp_path / "other", seed=1))
    assert other.descriptor_space != bb.descriptor_space
    refs = ReferenceDescriptors(["x"], np.ones((1, 8)), other.descriptor_space)
    cfg = FieldsConfig(num_points=64, backbone=BackboneConfig(kind="learned", model=str(net_dir)))
    with pytest.raises(ReferenceMismatch, match="make the references again"):
        FieldsPipeline(cfg, refs)
    rgb = ReferenceDescriptors(["x"], np.ones((1, 3)), "rgb-centred")
    with pytest.raises(ReferenceMismatch, match="rgb-centred"):
        FieldsPipeline(cfg, rgb)
    wrong = cfg.model_copy(
        update={"backbone": cfg.backbone.model_copy(update={"weights_sha256": "f" * 64})}
    )
    with pytest.raises(BackboneUnavailable, match="weights_sha256"):
        FieldsPipeline(wrong, None)


def test_missing_or_corrupt_files_name_the_path(net_dir: Path, tmp_path: Path) -> None:
    missing = tmp_path / "nothing"
    with pytest.raises(BackboneUnavailable, match=str(missing / WEIGHTS_FILE)):
        load_backbone(BackboneConfig(kind="learned", model=str(missing)))
    bad = save_random_net(tmp_path / "bad")
    (bad / WEIGHTS_FILE).write_bytes((bad / WEIGHTS_FILE).read_bytes()[:100])
    with pytest.raises(BackboneUnavailable, match=str(bad)):
        LearnedBackbone.from_dir(bad)
    bad_json = save_random_net(tmp_path / "bad_json")
    (bad_json / META_FILE).write_text("{not json")
    with pytest.raises(BackboneUnavailable, match=str(bad_json)):
        LearnedBackbone.from_dir(bad_json)
    other_arch = save_random_net(tmp_path / "arch")
    meta = json.loads((other_arch / META_FILE).read_text())
    meta["architecture"]["widths"] = [4, 4, 4, 4]
    (other_arch / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(BackboneUnavailable, match="corrupt"):
        LearnedBackbone.from_dir(other_arch)


def test_make_references_and_fields_in_its_space(net_dir: Path, scene, small_obs, tmp_path):
    paths = []
    for name, K, T in default_cameras(120, 160)[:2]:
        color, _, _ = scene.render(K, T, 120, 160)
        paths.append(str(tmp_path / f"{name}.png"))
        iio.imwrite(paths[-1], color)
    rc = main(
        ["make-references", "--backbone", "learned", "--model", str(net_dir), "--images", *paths,
         "--point", "a:0:80,60", "--point", "b:1:40,30", "--out", str(tmp_path / "refs")]
    )  # fmt: skip
    assert rc == 0
    bb = LearnedBackbone.from_dir(net_dir)
    refs = ReferenceDescriptors.load(tmp_path / "refs", bb.descriptor_space, bb.feature_dim)
    assert refs.names == ["a", "b"] and list((tmp_path / "refs").glob("preview_*.png"))
    cfg = FieldsConfig(num_points=128, backbone=BackboneConfig(kind="learned", model=str(net_dir)))
    pipe = FieldsPipeline(cfg, refs)
    assert pipe.config.backbone.weights_sha256 == bb.weights_sha256  # in the cache key
    out = pipe.compute([small_obs])[0]
    assert out.semantic.shape == (128, 2) and np.isfinite(out.semantic).all()
    assert out.semantic.std(0).min() > 0


def test_served_by_the_policy_service(net_dir: Path, small_obs, tmp_path: Path) -> None:
    """A checkpoint whose fields use the learned backbone, served one frame in process."""
    from gendp_server.policy.testing import create_random_checkpoint
    from gendp_server.service.checkpoint_pipeline import CheckpointPipeline

    bb = LearnedBackbone.from_dir(net_dir)
    refs = ReferenceDescriptors(["a", "b"], np.eye(2, 8), bb.descriptor_space)
    fields = FieldsConfig(
        num_points=128, backbone=BackboneConfig(kind="learned", model=str(net_dir))
    )
    ckpt = create_random_checkpoint(
        tmp_path / "ckpt",
        cameras=[c.name for c in small_obs.cameras],
        image_size=(120, 160),
        num_points=128,
        fields=fields,
        references=refs,
    )
    # the checkpoint carries its backbone, named relative to itself: one movable directory
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["fields"]["backbone"]["model"] == "backbone"
    assert (ckpt / "backbone" / "descriptor.safetensors").read_bytes() == (
        net_dir / "descriptor.safetensors"
    ).read_bytes()
    moved = tmp_path / "elsewhere" / "ckpt"
    moved.parent.mkdir()
    ckpt.rename(moved)
    pipe = CheckpointPipeline.load(moved, device="cpu")
    assert pipe.fields.backbone.descriptor_space == bb.descriptor_space
    frames = pipe.compute_frames([small_obs, small_obs])
    assert frames[0].policy_input.shape == (128, 3 + 2)
    actions = pipe.predict([frames])
    assert np.isfinite(actions).all()
    # a backbone named relative to the working directory is bundled too
    import os

    cwd = os.getcwd()
    os.chdir(net_dir.parent)
    try:
        rel = FieldsConfig(
            num_points=128, backbone=BackboneConfig(kind="learned", model=net_dir.name)
        )
        ckpt2 = create_random_checkpoint(
            tmp_path / "ckpt2", cameras=[c.name for c in small_obs.cameras],
            image_size=(120, 160), num_points=128, fields=rel, references=refs,
        )  # fmt: skip
    finally:
        os.chdir(cwd)
    assert json.loads((ckpt2 / "config.json").read_text())["fields"]["backbone"]["model"] == (
        "backbone"
    )
    assert CheckpointPipeline.load(ckpt2, device="cpu").fields.backbone.descriptor_space == (
        bb.descriptor_space
    )
    # a checkpoint whose bundled backbone is gone says which file is missing
    (moved / "backbone" / "descriptor.safetensors").unlink()
    with pytest.raises(BackboneUnavailable, match="backbone/descriptor.safetensors"):
        CheckpointPipeline.load(moved, device="cpu")


def test_distillation_from_a_random_dinov2(tiny_dinov2_dir: Path, scene, tmp_path: Path) -> None:
    """train-backbone --teacher dinov2 on a random-weight DINOv2 of the real architecture:
    the distillation loss falls and the student/teacher agreement is reported."""
    colors = [scene.render(K, T, 56, 84)[0] for _, K, T in default_cameras(56, 84)]
    np.savez(tmp_path / "frames.npz", color=np.stack(colors), part_names=np.asarray([]))
    out = tmp_path / "student"
    rc = main(
        ["train-backbone", "--frames", str(tmp_path / "frames.npz"), "--out", str(out),
         "--teacher", "dinov2", "--model", str(tiny_dinov2_dir), "--steps", "60",
         "--batch-size", "4", "--dim", "8", "--widths", "8", "8", "16", "16"]
    )  # fmt: skip
    assert rc == 0
    res = json.loads((out / "training.json").read_text())
    d = res["history"]["distill"]
    assert np.mean(d[-10:]) < 0.8 * np.mean(d[:10])
    agree = res["teacher_agreement"]
    assert agree["frames"] == "train" and agree["mean_cosine"] > 0.3
    assert (out / "loss.png").is_file()
    assert LearnedBackbone.from_dir(out).feature_dim == 8
