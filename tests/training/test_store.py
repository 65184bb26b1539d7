"""Training from a real episode store: the field cache and the gendp-train command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from gendp_protocols.episodes import EpisodeStore
from gendp_server.fields import FieldsConfig, FieldsPipeline, ReferenceDescriptors
from gendp_server.fields.backbones import RGB_DESCRIPTOR_SPACE
from gendp_server.policy import load_checkpoint
from gendp_server.training.cli import main
from gendp_server.training.config import load_train_config
from gendp_server.training.field_cache import field_cache_key
from gendp_server.training.from_store import load_store_data

from tests.training.synthetic import write_store

FIELDS = {"num_points": 32, "fps": "torch"}
EPISODES, FRAMES = 3, 10


@pytest.fixture(scope="module")
def store_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_store(tmp_path_factory.mktemp("data") / "store.zarr", EPISODES, FRAMES)


@pytest.fixture(scope="module")
def references(tmp_path_factory: pytest.TempPathFactory) -> Path:
    refs = ReferenceDescriptors(
        names=["red", "green"], descriptors=np.eye(3)[:2], descriptor_space=RGB_DESCRIPTOR_SPACE
    )
    return refs.save(tmp_path_factory.mktemp("refs") / "refs")


def _pipeline(refs: Path, **fields: object) -> FieldsPipeline:
    return FieldsPipeline(FieldsConfig(**{**FIELDS, **fields}), ReferenceDescriptors.load(refs))


def test_field_cache_reused_and_invalidated(
    store_path: Path, references: Path, tmp_path: Path
) -> None:
    store = EpisodeStore(store_path, mode="r")
    cfg = load_train_config("tiny", fields=FIELDS)
    cache = tmp_path / "cache"
    first, stats = load_store_data(store, cfg, cache, _pipeline(references), progress=False)
    assert stats == {"hits": 0, "computed": EPISODES}
    assert first.episodes[0].points.shape == (FRAMES, 32, 5)
    assert first.action_space == "joint_pos" and first.cameras == ["camera_0", "camera_1"]
    assert first.image_size == (48, 64) and abs(first.obs_interval_s - 0.1) < 1e-9

    again, stats = load_store_data(store, cfg, cache, _pipeline(references), progress=False)
    assert stats == {"hits": EPISODES, "computed": 0}
    np.testing.assert_array_equal(again.episodes[1].points, first.episodes[1].points)

    # one changed field setting -> another key, recomputed, the old cache is untouched
    changed, stats = load_store_data(
        store, cfg, cache, _pipeline(references, mu_m=0.03), progress=False
    )
    assert stats == {"hits": 0, "computed": EPISODES}
    assert changed.dataset_hash != first.dataset_hash
    assert len(list(cache.iterdir())) == 2

    # other reference descriptors -> recomputed too
    other = ReferenceDescriptors(
        names=["red", "blue"], descriptors=np.eye(3)[[0, 2]], descriptor_space=RGB_DESCRIPTOR_SPACE
    )
    pipe = FieldsPipeline(FieldsConfig(**FIELDS), other)
    _, stats = load_store_data(store, cfg, cache, pipe, progress=False)
    assert stats["computed"] == EPISODES and len(list(cache.iterdir())) == 3

    # a damaged shard is recomputed, not trusted
    pipe = _pipeline(references)
    shards = sorted((cache / field_cache_key(pipe.cache_key())[:24]).glob("episode_*.safetensors"))
    assert len(shards) == EPISODES
    shards[1].write_bytes(b"garbage")
    repaired, stats = load_store_data(store, cfg, cache, pipe, progress=False)
    assert stats == {"hits": EPISODES - 1, "computed": 1}
    np.testing.assert_array_equal(repaired.episodes[1].points, first.episodes[1].points)


def test_gendp_train_command_from_store(
    store_path: Path, references: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "run.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "base": "tiny",
                "num_steps": 6,
                "batch_size": 4,
                "val_every": 3,
                "checkpoint_every": 3,
                "fields": FIELDS,
                "references": str(references),
                "device": "cpu",
            }
        )
    )
    out = tmp_path / "run"
    args = ["--dataset", str(store_path), "--config", str(config), "--out", str(out)]
    assert main([*args, "--cache-dir", str(tmp_path / "cache"), "--no-progress"]) == 0
    assert (out / "checkpoints" / "step_0000003").is_dir()
    assert (out / "loss_curve.png").is_file()
    pol = load_checkpoint(out / "checkpoint", num_inference_steps=2)
    assert pol.reference_names == ["red", "green"]
    assert pol.fields_config().model_dump() == {
        **FieldsConfig(**FIELDS).model_dump(),
        "backbone": pol.fields_config().backbone.model_dump(),
    }
    assert pol.config.cameras == ["camera_0", "camera_1"] and pol.num_points == 32
    assert pol.config.training["step"] == 6 and pol.config.dataset_hash
    assert pol.predict(torch.rand(1, 2, 32, 5)).shape == (1, 16, 14)
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["train"]) == 6 and len(metrics["val"]) == 2

    capsys.readouterr()
    assert main(["inspect", str(out / "checkpoint")]) == 0
    text = capsys.readouterr().out
    assert "joint_pos (D=14" in text and "['red', 'green']" in text and "loads OK" in text
    (out / "checkpoint" / "model.safetensors").write_bytes(b"\0" * 64)
    assert main(["inspect", str(out / "checkpoint")]) == 2
    assert "sha256" in capsys.readouterr().err


def test_episode_dt_prefers_the_stores_own_step_over_camera_intervals() -> None:
    """A robot-recorded store names ``record_hz`` (25 Hz), its cameras run at 30 fps:
    the step is the recorder's 40 ms, not the 33 ms between camera frames."""
    from gendp_server.training.from_store import _episode_dt

    assert _episode_dt({"dt": 0.08, "record_hz": 25.0}, 0.0333) == 0.08
    assert _episode_dt({"record_hz": 25.0}, 0.0333) == pytest.approx(0.04)
    assert _episode_dt({}, 0.0333) == 0.0333
    assert _episode_dt({}, None) is None
