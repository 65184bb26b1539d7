"""The learned backbone on ONNX Runtime: the export gives torch's descriptors at every
size, keeps the descriptor space, refuses other weights or a broken file by path, and the
server's load-time choice (``fields_backend``) checks it against torch before serving it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_server.fields import BackboneConfig, FieldsConfig, FieldsPipeline, RgbBackbone
from gendp_server.fields.backbones import BackboneUnavailable, LearnedBackbone
from gendp_server.fields.descriptor_net import DenseDescriptorNet
from gendp_server.fields.learned_onnx import (
    LearnedOnnxBackbone,
    choose_learned_runtime,
    export_learned_onnx,
    export_path_in,
)
from gendp_server.fields.references import ReferenceDescriptors

from tests.fields.test_learned_backbone import save_random_net


@pytest.fixture(scope="module")
def student(tmp_path_factory) -> LearnedBackbone:
    return LearnedBackbone.from_dir(save_random_net(tmp_path_factory.mktemp("student"), seed=3))


@pytest.fixture(scope="module")
def exported(student: LearnedBackbone, tmp_path_factory) -> Path:
    return export_learned_onnx(student, tmp_path_factory.mktemp("onnx") / "descriptor.onnx")


@pytest.mark.parametrize("shape", [(4, 240, 320), (4, 480, 640), (3, 250, 330), (1, 17, 23)])
def test_onnx_runtime_gives_torchs_descriptors(student, exported, shape) -> None:
    rng = np.random.default_rng(shape[1])
    images = torch.from_numpy(rng.integers(0, 256, (*shape, 3), dtype=np.uint8))
    ref = student.extract(images)
    got = LearnedOnnxBackbone(exported, student.weights_sha256, threads=1).extract(images)
    assert got.shape == ref.shape == (shape[0], 8, -(-shape[1] // 4), -(-shape[2] // 4))
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-4)


def test_same_descriptor_space_so_references_serve_on_either(student, exported, small_obs):
    ort_bb = LearnedOnnxBackbone(exported, student.weights_sha256)
    assert (ort_bb.kind, ort_bb.descriptor_space, ort_bb.feature_dim, ort_bb.weights_sha256) == (
        student.kind, student.descriptor_space, student.feature_dim, student.weights_sha256
    )  # fmt: skip
    # two of the scene's own descriptors as references, so the channels vary over the cloud
    first = torch.from_numpy(small_obs.cameras[0].color[None])
    d = student.extract(first)[0]
    picks = np.stack([d[:, 10, 10].numpy(), d[:, d.shape[1] // 2, d.shape[2] // 2].numpy()])
    refs = ReferenceDescriptors(["a", "b"], picks, student.descriptor_space)
    cfg = FieldsConfig(
        num_points=128, backbone=BackboneConfig(kind="learned", model=str(student.path))
    )
    outs = [
        FieldsPipeline(cfg, refs, backbone=bb, geometry_threads=1).compute([small_obs])[0]
        for bb in (student, ort_bb)
    ]
    np.testing.assert_allclose(outs[1].points, outs[0].points, atol=1e-6)
    np.testing.assert_allclose(outs[1].semantic, outs[0].semantic, atol=1e-5)
    assert outs[0].semantic.std(0).min() > 0


def test_missing_corrupt_or_other_weights_are_refused_by_path(student, exported, tmp_path):
    missing = tmp_path / "nope.onnx"
    with pytest.raises(BackboneUnavailable, match="nope.onnx does not exist"):
        LearnedOnnxBackbone(missing)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(exported.read_bytes()[:1000])
    with pytest.raises(BackboneUnavailable, match="corrupt.onnx.*corrupt"):
        LearnedOnnxBackbone(corrupt)
    with pytest.raises(BackboneUnavailable, match="exported from weights"):
        LearnedOnnxBackbone(exported, "f" * 64)


def test_auto_serves_the_checked_export_and_reuses_it(student, tmp_path) -> None:
    bb, choice = choose_learned_runtime(student, "auto", tmp_path)
    assert isinstance(bb, LearnedOnnxBackbone) and choice.backend == "onnx"
    assert choice.code == "matched" and choice.export_reused is False
    assert choice.min_cosine > 0.9999 and choice.max_abs_relative < 1e-5
    assert Path(choice.export_path) == export_path_in(tmp_path, student)
    again, choice2 = choose_learned_runtime(student, "auto", tmp_path)
    assert isinstance(again, LearnedOnnxBackbone) and choice2.export_reused is True
    kept, choice3 = choose_learned_runtime(student, "torch", tmp_path)
    assert kept is student and (choice3.backend, choice3.code) == ("torch", "requested")
    rgb = RgbBackbone()
    assert choose_learned_runtime(rgb, "auto", tmp_path)[0] is rgb
    assert choose_learned_runtime(student, "auto", None)[1].code == "export_failed"
    with pytest.raises(ValueError, match="fields_backend"):
        choose_learned_runtime(student, "tensorrt", tmp_path)


def test_auto_keeps_torch_when_the_export_does_not_match(student, tmp_path) -> None:
    """A cached export whose metadata matches but whose graph computes something else (a
    stale or tampered file): auto measures the difference and keeps torch; onnx, forced,
    serves it unchecked (that is what forcing means)."""
    torch.manual_seed(99)
    other = DenseDescriptorNet(student.meta.spec)
    liar = LearnedBackbone(other, student.meta, student.weights_sha256, student.path)
    export_learned_onnx(liar, export_path_in(tmp_path, student))
    bb, choice = choose_learned_runtime(student, "auto", tmp_path)
    assert bb is student and (choice.backend, choice.code) == ("torch", "mismatch")
    assert choice.export_reused is True and choice.min_cosine < 0.9999
    assert "differ from torch" in choice.reason
    forced, choice = choose_learned_runtime(student, "onnx", tmp_path)
    assert isinstance(forced, LearnedOnnxBackbone) and choice.backend == "onnx"


def test_a_broken_cached_export_is_made_again(student, tmp_path) -> None:
    path = export_path_in(tmp_path, student)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not an onnx file")
    bb, choice = choose_learned_runtime(student, "auto", tmp_path)
    assert isinstance(bb, LearnedOnnxBackbone) and choice.code == "matched"
    assert choice.export_reused is False


def test_the_server_pipeline_serves_the_learned_backbone_on_onnx_runtime(
    student, small_obs, tmp_path
) -> None:
    from gendp_server.policy.testing import create_random_checkpoint
    from gendp_server.service.checkpoint_pipeline import CheckpointPipeline

    refs = ReferenceDescriptors(["a", "b"], np.eye(2, 8), student.descriptor_space)
    fields = FieldsConfig(
        num_points=128, backbone=BackboneConfig(kind="learned", model=str(student.path))
    )
    ckpt = create_random_checkpoint(
        tmp_path / "ckpt", cameras=[c.name for c in small_obs.cameras], image_size=(120, 160),
        num_points=128, fields=fields, references=refs,
    )  # fmt: skip
    pipes = {
        b: CheckpointPipeline.load(ckpt, "cpu", fields_backend=b, cache_dir=tmp_path / "cache")
        for b in ("torch", "auto")
    }
    assert isinstance(pipes["auto"].fields.backbone, LearnedOnnxBackbone)
    assert pipes["auto"].fields_backend.code == "matched"
    assert isinstance(pipes["torch"].fields.backbone, LearnedBackbone)
    frames = {b: p.compute_frames([small_obs])[0] for b, p in pipes.items()}
    np.testing.assert_allclose(frames["auto"].policy_input, frames["torch"].policy_input, atol=1e-5)


def test_a_server_serves_its_learned_backbone_on_onnx_runtime_by_default(
    student, tmp_path, caplog: pytest.LogCaptureFixture
) -> None:
    """A real server (zenoh on a loopback port), settings at their defaults: one
    ``fields_backend`` event says ONNX Runtime matched torch, and an ``infer`` answers the
    chunk the torch pipeline computes for the frame."""
    import logging

    from gendp_server.fields import FieldsConfig as FC
    from gendp_server.service.server import build_service

    from tests.conftest import free_port
    from tests.e2e.server_fixture import FrameSource, make_checkpoint
    from tests.service.test_frame_path import _settings
    from tests.service.test_policy_backend import _infer, _want

    refs = ReferenceDescriptors(["a", "b"], np.eye(2, 8), student.descriptor_space)
    fields = FC(num_points=64, backbone=BackboneConfig(kind="learned", model=str(student.path)))
    checkpoint = make_checkpoint(tmp_path / "ck", fields=fields, references=refs)
    port = free_port()
    settings = _settings(checkpoint, port).model_copy(update={"cache_dir": tmp_path / "cache"})
    assert settings.fields_backend == "auto"  # the default
    caplog.set_level(logging.INFO, logger="gendp_server.service")
    server = build_service(settings)
    server.start()
    try:
        assert isinstance(server.pipeline.fields.backbone, LearnedOnnxBackbone)
        events = [r for r in caplog.records if r.getMessage() == "fields_backend"]
        assert len(events) == 1 and events[0].levelno == logging.INFO
        assert (events[0].backend, events[0].code) == ("onnx", "matched")
        obs = FrameSource("robot-a").next()
        want = _want(checkpoint, obs, fields_backend="torch", backend="onnx",
                     cache_dir=tmp_path / "cache")  # fmt: skip
        np.testing.assert_allclose(_infer(port, obs).actions, want, atol=1e-4)
    finally:
        server.stop()


def test_a_session_that_fails_the_check_leaves_torch_serving(student, tmp_path, monkeypatch):
    def broken(self, images):
        raise RuntimeError("onnxruntime: kernel failed")

    monkeypatch.setattr(LearnedOnnxBackbone, "extract", broken)
    bb, choice = choose_learned_runtime(student, "auto", tmp_path)
    assert bb is student and (choice.backend, choice.code) == ("torch", "export_failed")
    assert "kernel failed" in choice.reason
