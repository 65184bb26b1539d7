"""Training: overfitting a small dataset, exact resume, run-directory safety."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_server.fields.cli import load_config as load_fields_config
from gendp_server.policy import load_checkpoint
from gendp_server.training.config import load_train_config
from gendp_server.training.trainer import TrainData, train
from gendp_server.training.windows import padded_indices
from safetensors.torch import load_file

from tests.training.synthetic import make_episodes

OVERFIT_TOLERANCE = 0.1
"""Mean absolute error allowed between sampled and demonstrated actions (values span ~2)."""


def _data(n: int = 3) -> TrainData:
    return TrainData(make_episodes(n), "joint_pos", ["front"], (48, 64), dataset_hash="synthetic")


def test_overfit_small_dataset(tmp_path: Path) -> None:
    cfg = load_train_config(
        "tiny",
        num_steps=300,
        val_fraction=0.0,
        checkpoint_every=10_000,
        keep_step_checkpoints=False,
        policy={"noise": {"prediction_type": "sample"}},
        optim={"lr": 3e-3},
    )
    data = _data(2)
    res = train(cfg, data, tmp_path / "run", progress=False)
    first, last = np.mean(res.train_losses[:10]), np.mean(res.train_losses[-20:])
    assert first / last >= 10, (first, last)
    assert (tmp_path / "run" / "loss_curve.png").stat().st_size > 1000

    pol = load_checkpoint(res.checkpoint, num_inference_steps=8)
    assert pol.config.dataset_hash == "synthetic"
    assert pol.config.training["step"] == 300
    errors = []
    for ep in data.episodes:
        for start in (-1, 4, 9):
            idx = padded_indices(start, pol.horizon, ep.length)
            chunk = pol.predict(torch.from_numpy(ep.points[idx[: pol.obs_horizon]])[None])[0]
            errors.append(np.abs(chunk - ep.actions[idx]).mean())
    assert np.mean(errors) < OVERFIT_TOLERANCE, np.round(errors, 3)


TINY_POINTNET2 = {
    "encoder": {
        "kind": "pointnet2",
        "set_abstractions": [
            {"num_centres": 8, "radius": 0.05, "num_samples": 8, "mlp": [16, 16, 32]},
            {"mlp": [32, 64]},
        ],
        "fc_dims": [32, 32],
        "dropout": 0.4,
    }
}


@pytest.mark.parametrize("policy", [{}, TINY_POINTNET2], ids=["dp3", "pointnet2"])
def test_resume_equals_uninterrupted(tmp_path: Path, policy: dict) -> None:
    cfg = load_train_config(
        "tiny",
        num_steps=12,
        batch_size=8,
        val_every=4,
        checkpoint_every=100,
        val_fraction=0.34,
        policy=policy,
    )
    data = _data(3)
    whole = train(cfg, data, tmp_path / "whole", progress=False)
    part = train(cfg, data, tmp_path / "part", stop_after=5, progress=False)
    assert part.step == 5
    resumed = train(cfg, data, tmp_path / "part", resume=True, progress=False)
    assert resumed.step == 12
    assert resumed.train_losses == whole.train_losses
    assert resumed.val_losses == whole.val_losses
    for name in ("model", "ema", "optimizer"):
        a = load_file(str(tmp_path / "whole" / "train_state" / f"{name}.safetensors"))
        b = load_file(str(tmp_path / "part" / "train_state" / f"{name}.safetensors"))
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), f"{name}:{k}"
    a = load_file(str(whole.checkpoint / "model.safetensors"))
    b = load_file(str(resumed.checkpoint / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_run_directory_guards(tmp_path: Path) -> None:
    cfg = load_train_config("tiny", num_steps=3, batch_size=4, val_fraction=0.0)
    data = _data(2)
    train(cfg, data, tmp_path / "run", progress=False)
    with pytest.raises(FileExistsError, match="--resume"):
        train(cfg, data, tmp_path / "run", progress=False)
    other = load_train_config("tiny", num_steps=3, batch_size=4, val_fraction=0.0, seed=1)
    with pytest.raises(ValueError, match=r"differs .*seed"):
        train(other, data, tmp_path / "run", resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(cfg, data, tmp_path / "empty", resume=True, progress=False)


def test_config_presets_and_files(tmp_path: Path) -> None:
    for name in ("tiny", "small", "gendp"):
        assert load_train_config(name).preset == name
    f = tmp_path / "run.yaml"
    f.write_text("base: small\nnum_steps: 7\noptim:\n  lr: 0.5\n")
    cfg = load_train_config(f)
    assert (cfg.preset, cfg.num_steps, cfg.optim.lr, cfg.batch_size) == ("small", 7, 0.5, 32)
    f.write_text("num_stepz: 7\n")
    with pytest.raises(ValueError, match="num_stepz"):
        load_train_config(f)


def test_config_file_paths_relative_to_the_file(tmp_path: Path, monkeypatch) -> None:
    """A report's train_config names its references and backbone beside itself: they are
    found from any working directory; a hub id and a missing path stay as written."""
    report = tmp_path / "report"
    (report / "references").mkdir(parents=True)
    (report / "backbone").mkdir()
    f = report / "train_config.yaml"
    f.write_text("references: references\nfields:\n  backbone: {kind: learned, model: backbone}\n")
    monkeypatch.chdir(tmp_path)
    cfg = load_train_config(f)
    assert cfg.references == str((report / "references").resolve())
    assert cfg.fields["backbone"]["model"] == str((report / "backbone").resolve())
    # the fields CLI reads the same file's fields section the same way
    assert load_fields_config(str(f)).backbone.model == str((report / "backbone").resolve())
    f.write_text("fields:\n  backbone: {kind: dinov2, model: facebook/dinov2-small}\n")
    assert load_train_config(f).fields["backbone"]["model"] == "facebook/dinov2-small"
    assert load_fields_config(str(f)).backbone.model == "facebook/dinov2-small"
    f.write_text("references: elsewhere\n")
    assert load_train_config(f).references == "elsewhere"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_mixed_precision_training_and_inference(tmp_path: Path) -> None:
    cfg = load_train_config(
        "tiny", num_steps=5, batch_size=8, val_fraction=0.34, device="cuda", val_every=5
    )
    res = train(cfg, _data(3), tmp_path / "run", progress=False)
    assert all(np.isfinite(res.train_losses)) and res.val_losses
    pol = load_checkpoint(res.checkpoint, device="cuda", num_inference_steps=4)
    out = pol.predict(torch.from_numpy(_data(1).episodes[0].points[:2])[None])
    assert out.shape == (1, 16, 14) and np.isfinite(out).all()
