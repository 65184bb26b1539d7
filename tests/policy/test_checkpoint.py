"""Checkpoint format: random checkpoints load and predict; damaged ones are refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_server.fields.backbones import RGB_DESCRIPTOR_SPACE
from gendp_server.policy import CheckpointError, load_checkpoint
from gendp_server.policy.summary import describe_checkpoint
from gendp_server.policy.testing import create_random_checkpoint

CAMERAS = ["front", "left", "right", "top"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return create_random_checkpoint(
        tmp_path_factory.mktemp("ck") / "tiny",
        cameras=CAMERAS,
        image_size=(96, 128),
        num_points=48,
        references={"mug handle": np.ones(16), "mug body": -np.ones(16)},
    )


def _copy(ckpt: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(ckpt, dst)
    return dst


def test_random_checkpoint_loads_and_predicts(ckpt: Path) -> None:
    pol = load_checkpoint(ckpt, num_inference_steps=4)
    assert pol.config.cameras == CAMERAS
    assert pol.config.image_size == (96, 128)
    assert pol.action_space == "joint_pos" and pol.action_dim == 14
    assert pol.num_points == 48 and pol.num_inference_steps == 4
    assert pol.reference_names == ["mug handle", "mug body"]
    assert pol.references.shape == (2, 16)
    x = torch.rand(3, pol.obs_horizon, 48, 3 + 2)
    chunk = pol.predict(x)
    assert chunk.shape == (3, 16, 14) and chunk.dtype == np.float32
    assert np.isfinite(chunk).all()
    # clipped normalized samples stay within the normalizer's limits
    lo = np.array(pol.config.normalizer["input_min"])
    hi = np.array(pol.config.normalizer["input_max"])
    assert (chunk >= lo - 1e-5).all() and (chunk <= hi + 1e-5).all()
    assert pol.executed(chunk).shape == (3, 8, 14)


def test_predict_is_reproducible_per_load_and_varies_with_noise(ckpt: Path) -> None:
    x = torch.rand(2, 2, 48, 5)
    a = load_checkpoint(ckpt, num_inference_steps=3).predict(x)
    b = load_checkpoint(ckpt, num_inference_steps=3).predict(x)
    np.testing.assert_array_equal(a, b)
    pol = load_checkpoint(ckpt, num_inference_steps=3)
    first, second = pol.predict(x), pol.predict(x)
    assert not np.allclose(first, second)


def test_wrong_input_shape_is_named(ckpt: Path) -> None:
    pol = load_checkpoint(ckpt)
    with pytest.raises(ValueError, match="point_inputs"):
        pol.predict(torch.rand(1, 2, 48, 7))


def test_truncated_weights_refused(ckpt: Path, tmp_path: Path) -> None:
    d = _copy(ckpt, tmp_path)
    data = (d / "model.safetensors").read_bytes()
    (d / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="model.safetensors.*sha256"):
        load_checkpoint(d)


def test_flipped_byte_refused(ckpt: Path, tmp_path: Path) -> None:
    d = _copy(ckpt, tmp_path)
    data = bytearray((d / "model.safetensors").read_bytes())
    data[-100] ^= 0xFF
    (d / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(d)


def test_corrupt_references_refused(ckpt: Path, tmp_path: Path) -> None:
    d = _copy(ckpt, tmp_path)
    (d / "references.safetensors").write_bytes(b"\0" * 10)
    with pytest.raises(CheckpointError, match="references.safetensors"):
        load_checkpoint(d)


def test_truncated_config_refused(ckpt: Path, tmp_path: Path) -> None:
    d = _copy(ckpt, tmp_path)
    text = (d / "config.json").read_text()
    (d / "config.json").write_text(text[: len(text) // 2])
    with pytest.raises(CheckpointError, match="config.json: not valid JSON"):
        load_checkpoint(d)


def test_missing_files_refused(ckpt: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        load_checkpoint(tmp_path / "nope")
    d = _copy(ckpt, tmp_path)
    (d / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(d)


def test_architecture_mismatch_names_the_weights(ckpt: Path, tmp_path: Path) -> None:
    d = _copy(ckpt, tmp_path)
    cfg = json.loads((d / "config.json").read_text())
    cfg["policy"]["denoiser"]["down_dims"] = [32, 64, 128]  # sha256 still matches the weights
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="do not match the architecture.*shape mismatch"):
        load_checkpoint(d)


def test_invalid_config_value_names_the_field(ckpt: Path, tmp_path: Path) -> None:
    d = _copy(ckpt, tmp_path)
    cfg = json.loads((d / "config.json").read_text())
    cfg["policy"]["action_dim"] = 15
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="action_dim=15 is not a multiple of 7"):
        load_checkpoint(d)
    cfg["policy"]["action_dim"] = 14
    cfg["format_version"] = 99
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="format_version"):
        load_checkpoint(d)


def test_no_pickle_anywhere(ckpt: Path) -> None:
    names = {p.name for p in ckpt.iterdir()}
    assert names == {"model.safetensors", "references.safetensors", "config.json"}


def test_describe(ckpt: Path) -> None:
    text = describe_checkpoint(ckpt)
    assert "joint_pos (D=14, 2 arm(s))" in text
    assert "OK" in text and "loads OK" in text
    assert "mug handle" in text


def test_ee_pose_checkpoint(tmp_path: Path) -> None:
    d = create_random_checkpoint(
        tmp_path / "ee", action_space="ee_pose", action_dim=20, num_points=32, num_fields=1
    )
    pol = load_checkpoint(d, num_inference_steps=2)
    assert pol.predict(torch.rand(1, 2, 32, 4)).shape == (1, 16, 20)
    with pytest.raises(ValueError, match="action_dim=14 is not a multiple of 10"):
        create_random_checkpoint(tmp_path / "bad", action_space="ee_pose", action_dim=14)


def test_default_random_checkpoint_carries_fields_and_references(tmp_path: Path) -> None:
    from gendp_server.fields.config import FieldsConfig
    from gendp_server.fields.references import ReferenceDescriptors

    d = create_random_checkpoint(tmp_path / "dflt", num_points=40)
    pol = load_checkpoint(d)
    fc = pol.fields_config()
    assert isinstance(fc, FieldsConfig) and fc.num_points == 40 and fc.backbone.kind == "rgb"
    refs = pol.reference_descriptors()
    assert isinstance(refs, ReferenceDescriptors)
    assert refs.descriptor_space == RGB_DESCRIPTOR_SPACE and refs.descriptors.shape == (2, 3)
    # a ReferenceDescriptors given in comes back with its metadata
    given = ReferenceDescriptors(
        names=["a"],
        descriptors=np.ones((1, 3)),
        descriptor_space=RGB_DESCRIPTOR_SPACE,
        backbone_model="x",
    )
    d2 = create_random_checkpoint(tmp_path / "given", num_points=40, references=given)
    back = load_checkpoint(d2).reference_descriptors()
    assert back.names == ["a"] and back.backbone_model == "x"
    assert back.content_sha256() == given.content_sha256()
    with pytest.raises(ValueError, match="fields.num_points=1000 != policy.num_points=40"):
        create_random_checkpoint(tmp_path / "bad", num_points=40, fields=FieldsConfig())
