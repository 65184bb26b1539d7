"""Backbones: a tiny random-weight DINOv2 loaded by the real code, ONNX export and agreement."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gendp_server.fields import (
    BackboneConfig,
    BackboneUnavailable,
    FieldsConfig,
    FieldsPipeline,
    ReferenceDescriptors,
    ReferenceMismatch,
    load_backbone,
)
from gendp_server.fields.backbones import Dinov2Backbone, OnnxBackbone, export_dinov2_onnx
from gendp_server.fields.cli import check_onnx_agreement, main


def tiny_cfg(model_dir, **kw) -> BackboneConfig:
    return BackboneConfig(
        kind="dinov2", model=str(model_dir), input_hw=(42, 56), prescale=0.5, **kw
    )


def test_dinov2_loads_from_a_local_directory_and_gives_a_patch_map(tiny_dinov2_dir) -> None:
    bb = load_backbone(tiny_cfg(tiny_dinov2_dir))
    assert isinstance(bb, Dinov2Backbone)
    assert bb.feature_dim == 32 and bb.dtype == torch.float32
    assert bb.weights_sha256 and bb.descriptor_space == f"dinov2@{bb.weights_sha256[:16]}"
    imgs = torch.from_numpy(
        np.random.default_rng(0).integers(0, 256, (3, 120, 160, 3), dtype=np.uint8)
    )
    f = bb.extract(imgs)
    assert f.shape == (3, 32, 3, 4) and f.dtype == torch.float32 and torch.isfinite(f).all()
    # a different image gives different features (the model is really run)
    assert not torch.allclose(f[0], f[1])
    # the patch tokens are the layer-normed last hidden state without CLS
    from gendp_server.fields.backbones import vit_pixel_values
    from transformers import Dinov2Model

    m = Dinov2Model.from_pretrained(str(tiny_dinov2_dir)).eval()
    x = vit_pixel_values(imgs, (42, 56), 0.5, torch.device("cpu"), torch.float32)
    ref = m(pixel_values=x).last_hidden_state[:, 1:].reshape(3, 3, 4, 32).permute(0, 3, 1, 2)
    torch.testing.assert_close(f, ref)


def test_missing_weights_say_how_to_get_them(tmp_path) -> None:
    with pytest.raises(BackboneUnavailable, match="hf download"):
        load_backbone(BackboneConfig(kind="dinov2", model=str(tmp_path / "nope")))
    with pytest.raises(BackboneUnavailable, match="hf download"):
        load_backbone(BackboneConfig(kind="dinov2", model=str(tmp_path)))  # empty directory
    with pytest.raises(BackboneUnavailable, match="export-onnx"):
        load_backbone(BackboneConfig(kind="onnx", model=str(tmp_path / "x.onnx")))
    with pytest.raises(ValueError, match="backbone.model"):
        BackboneConfig(kind="dinov2")


def test_wrong_weights_hash_is_refused(tiny_dinov2_dir) -> None:
    with pytest.raises(BackboneUnavailable, match="weights_sha256"):
        load_backbone(tiny_cfg(tiny_dinov2_dir, weights_sha256="0" * 64))


def test_input_size_must_be_a_patch_multiple(tiny_dinov2_dir) -> None:
    with pytest.raises(ValueError, match="input_hw"):
        load_backbone(BackboneConfig(kind="dinov2", model=str(tiny_dinov2_dir), input_hw=(40, 56)))


def test_onnx_export_agrees_with_torch(tiny_dinov2_dir, tmp_path, small_obs) -> None:
    bb = load_backbone(tiny_cfg(tiny_dinov2_dir))
    path = export_dinov2_onnx(bb, tmp_path / "tiny.onnx")
    imgs = torch.from_numpy(np.stack([c.color for c in small_obs.cameras]))
    max_abs, min_cos = check_onnx_agreement(bb, path, imgs)
    assert max_abs < 1e-3 and min_cos > 0.9999
    onnx_bb = load_backbone(
        BackboneConfig(kind="onnx", model=str(path), input_hw=(42, 56), prescale=0.5)
    )
    assert isinstance(onnx_bb, OnnxBackbone)
    assert onnx_bb.descriptor_space == bb.descriptor_space and onnx_bb.feature_dim == 32
    # same fields through either backbone, with references made by the torch one
    refs = ReferenceDescriptors(
        ["a", "b"], np.random.default_rng(1).normal(size=(2, 32)), bb.descriptor_space
    )
    cfg_t = FieldsConfig(backbone=tiny_cfg(tiny_dinov2_dir), num_points=300)
    cfg_o = FieldsConfig(
        backbone=BackboneConfig(kind="onnx", model=str(path), input_hw=(42, 56), prescale=0.5),
        num_points=300,
    )
    out_t = FieldsPipeline(cfg_t, refs).compute([small_obs])[0]
    out_o = FieldsPipeline(cfg_o, refs).compute([small_obs])[0]
    np.testing.assert_array_equal(out_t.points, out_o.points)
    np.testing.assert_allclose(out_t.semantic, out_o.semantic, atol=1e-4)
    assert out_t.semantic.shape == (300, 2) and out_t.semantic.max() > 0
    # an onnx file with a different input size than the config is refused
    with pytest.raises(ValueError, match="input_hw"):
        load_backbone(BackboneConfig(kind="onnx", model=str(path), input_hw=(56, 56), prescale=0.5))


def test_export_onnx_command(tiny_dinov2_dir, tmp_path, capsys) -> None:
    out = tmp_path / "cli.onnx"
    rc = main(
        [
            "export-onnx",
            "--model",
            str(tiny_dinov2_dir),
            "--out",
            str(out),
            "--input-hw",
            "42",
            "56",
        ]
    )
    assert rc == 0 and out.is_file()
    assert "ok" in capsys.readouterr().out


def test_pipeline_resolves_weights_and_refuses_foreign_references(
    tiny_dinov2_dir, small_obs
) -> None:
    cfg = FieldsConfig(backbone=tiny_cfg(tiny_dinov2_dir), num_points=200)
    pipe = FieldsPipeline(cfg)
    assert pipe.config.backbone.weights_sha256 == pipe.backbone.weights_sha256
    assert pipe.cache_key() == pipe.config.cache_key()
    with pytest.raises(ReferenceMismatch, match="descriptor_space"):
        FieldsPipeline(cfg, ReferenceDescriptors(["red"], np.ones((1, 3)), "rgb"))
    with pytest.raises(ReferenceMismatch, match="feature_dim"):
        FieldsPipeline(
            cfg, ReferenceDescriptors(["x"], np.ones((1, 16)), pipe.backbone.descriptor_space)
        )
    out = pipe.compute([small_obs])[0]
    assert out.semantic.shape == (200, 0) and pipe.policy_input(out).shape == (200, 3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_dinov2_fp16_on_cuda(tiny_dinov2_dir, small_obs) -> None:
    cfg = FieldsConfig(backbone=tiny_cfg(tiny_dinov2_dir), num_points=200)
    refs = ReferenceDescriptors(
        ["a"], np.ones((1, 32)), FieldsPipeline(cfg).backbone.descriptor_space
    )
    cpu = FieldsPipeline(cfg, refs).compute([small_obs])[0]
    gpu_pipe = FieldsPipeline(cfg, refs, device="cuda")
    assert gpu_pipe.backbone.dtype == torch.float16
    gpu = gpu_pipe.compute([small_obs])[0]
    assert gpu.points.shape == cpu.points.shape
    from gendp_protocols.synthetic import SyntheticScene

    d, _ = SyntheticScene().surface_distance(gpu.points.astype(np.float64))
    assert d.max() < 0.003
