"""Data-parallel training: ``torchrun`` with 2 CPU processes (gloo) and gradient
accumulation match single-process training with the same global batch; ``max_minutes``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from gendp_protocols.episodes import EpisodeStore
from gendp_server.fields import ReferenceDescriptors
from gendp_server.fields.backbones import RGB_DESCRIPTOR_SPACE
from gendp_server.policy import load_checkpoint
from gendp_server.policy.config import preset_config
from gendp_server.policy.diffusion import DiffusionPolicy
from gendp_server.policy.normalizer import LinearNormalizer
from gendp_server.training.cli import main
from gendp_server.training.config import load_train_config
from gendp_server.training.distributed import DiffusionLoss, draw_noise, micro_batch_rows
from gendp_server.training.from_store import load_store_data
from gendp_server.training.trainer import TrainData, train
from safetensors.torch import load_file

from tests.training.synthetic import make_episodes, write_store

WEIGHT_TOLERANCE = 1e-5
"""Max abs difference of weights, EMA weights and Adam moments after the run: gradients
are averaged in another summation order, so the runs agree to float32 rounding only."""

FIELDS = {"num_points": 32, "fps": "torch"}


def _max_diff(a_dir: Path, b_dir: Path, name: str) -> float:
    a = load_file(str(a_dir / "train_state" / f"{name}.safetensors"))
    b = load_file(str(b_dir / "train_state" / f"{name}.safetensors"))
    assert a.keys() == b.keys(), name
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def test_micro_batch_rows_rule() -> None:
    assert micro_batch_rows(8, 2, 1, 2) == [slice(4, 6), slice(6, 8)]
    assert micro_batch_rows(8, 1, 0, 1) == [slice(0, 8)]
    with pytest.raises(ValueError, match=r"batch_size: 10 .* 2 x 2"):
        micro_batch_rows(10, 2, 0, 2)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
def test_split_loss_is_compute_loss(prediction_type: str) -> None:
    """`DiffusionLoss` + `draw_noise` reproduce `DiffusionPolicy.compute_loss` exactly."""
    eps = make_episodes(1, length=20)
    cfg = preset_config(
        "tiny",
        action_dim=14,
        num_points=32,
        num_fields=2,
        action_space="joint_pos",
        noise={"prediction_type": prediction_type},
    )
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg, LinearNormalizer.fit(eps[0].actions))
    pts = torch.from_numpy(np.stack([eps[0].points[i : i + 2] for i in range(6)]))
    act = torch.from_numpy(np.stack([eps[0].actions[i : i + 16] for i in range(4)] * 2)[:6])
    expected = policy.compute_loss(pts, act, generator=torch.Generator().manual_seed(5))
    noise, t = draw_noise(policy, 6, torch.Generator().manual_seed(5), torch.device("cpu"))
    assert torch.equal(DiffusionLoss(policy)(pts, act, noise, t), expected)


def test_grad_accumulation_matches_one_batch(tmp_path: Path) -> None:
    data = TrainData(make_episodes(3), "joint_pos", ["front"], (48, 64), dataset_hash="s")
    base = dict(num_steps=6, batch_size=8, val_fraction=0.34, val_every=3, checkpoint_every=100)
    one = train(load_train_config("tiny", **base), data, tmp_path / "one", progress=False)
    acc = train(
        load_train_config("tiny", **base, grad_accum_steps=4),
        data,
        tmp_path / "acc",
        progress=False,
    )
    np.testing.assert_allclose(acc.train_losses, one.train_losses, atol=1e-5)
    np.testing.assert_allclose(
        [v for _, v in acc.val_losses], [v for _, v in one.val_losses], atol=1e-5
    )
    for name in ("model", "ema", "optimizer"):
        assert _max_diff(tmp_path / "one", tmp_path / "acc", name) < WEIGHT_TOLERANCE, name
    with pytest.raises(ValueError, match="batch_size: 8 must be divisible"):
        train(
            load_train_config("tiny", **base, grad_accum_steps=3),
            data,
            tmp_path / "bad",
            progress=False,
        )


def test_max_minutes_stops_after_one_step_and_resumes(tmp_path: Path) -> None:
    data = TrainData(make_episodes(2), "joint_pos", ["front"], (48, 64), dataset_hash="s")
    base = dict(num_steps=4, batch_size=4, val_fraction=0.0, checkpoint_every=100)
    res = train(load_train_config("tiny", **base, max_minutes=1e-4), data, tmp_path / "run")
    assert res.stopped_by_time and res.step == 1
    pol = load_checkpoint(res.checkpoint, num_inference_steps=2)
    assert pol.config.training["step"] == 1
    assert (tmp_path / "run" / "checkpoints" / "step_0000001").is_dir()
    # max_minutes may change on resume; the run then finishes like an uninterrupted one
    done = train(load_train_config("tiny", **base), data, tmp_path / "run", resume=True)
    whole = train(load_train_config("tiny", **base), data, tmp_path / "whole", progress=False)
    assert not done.stopped_by_time and done.step == 4
    assert done.train_losses == whole.train_losses


def test_torchrun_two_processes_match_single_process(tmp_path: Path) -> None:
    """A single-process run is interrupted at step 3; ``torchrun`` with 2 gloo processes and
    2 accumulation micro-batches each resumes it with ``gendp-train --resume`` (computing
    its own field cache on rank 0) and ends where an uninterrupted single-process run ends."""
    store_path = write_store(tmp_path / "store.zarr")
    refs = ReferenceDescriptors(
        names=["red", "green"], descriptors=np.eye(3)[:2], descriptor_space=RGB_DESCRIPTOR_SPACE
    ).save(tmp_path / "refs")
    settings = {
        "base": "tiny",
        "num_steps": 6,
        "batch_size": 8,
        "val_fraction": 0.34,
        "val_every": 3,
        "checkpoint_every": 100,
        "fields": FIELDS,
        "references": str(refs),
        "device": "cpu",
    }
    config = tmp_path / "run.yaml"
    config.write_text(yaml.safe_dump(settings))
    args = ["--dataset", str(store_path), "--config", str(config), "--no-progress"]

    whole = tmp_path / "whole"
    assert main([*args, "--out", str(whole), "--cache-dir", str(tmp_path / "cache_a")]) == 0
    cfg = load_train_config(config)
    data, _ = load_store_data(
        EpisodeStore(store_path, mode="r"), cfg, tmp_path / "cache_a", progress=False
    )
    dist_run = tmp_path / "dist"
    assert train(cfg, data, dist_run, stop_after=3, progress=False).step == 3

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "gendp_server.training.cli",
        *args,
        "--out",
        str(dist_run),
        "--resume",
        "--grad-accum-steps",
        "2",
        "--cache-dir",
        str(tmp_path / "cache_b"),
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # rank 0 alone filled the new cache and reported; the other rank read it
    assert proc.stdout.count("(0 cached, 3 computed); 2 processes") == 1, proc.stdout
    assert proc.stdout.count("checkpoint: ") == 1, proc.stdout

    for name in ("model", "ema", "optimizer"):
        diff = _max_diff(whole, dist_run, name)
        assert diff < WEIGHT_TOLERANCE, (name, diff)
    a = json.loads((whole / "metrics.json").read_text())
    b = json.loads((dist_run / "metrics.json").read_text())
    assert b["step"] == 6 and len(b["train"]) == 6 and len(b["val"]) == 2
    np.testing.assert_allclose(b["train"], a["train"], atol=1e-5)
    np.testing.assert_allclose(np.array(b["val"]), np.array(a["val"]), atol=1e-5)
    pol = load_checkpoint(dist_run / "checkpoint", num_inference_steps=2)
    assert pol.config.training["step"] == 6
    assert pol.predict(torch.rand(1, 2, 32, 5)).shape == (1, 16, 14)

    # the --max-minutes flag: one step, then a loadable checkpoint and a resumable state
    short = tmp_path / "short"
    flags = ["--out", str(short), "--cache-dir", str(tmp_path / "cache_a"), "--max-minutes"]
    assert main([*args, *flags, "0.0001"]) == 0
    assert load_checkpoint(short / "checkpoint").config.training["step"] == 1
    state = json.loads((short / "train_state" / "state.json").read_text())
    assert state["step"] == 1
