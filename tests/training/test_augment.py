"""Translation augmentation: a rigid shift of each training window's scene and action
positions, so a policy learns where to go relative to the objects."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_server.policy import load_checkpoint
from gendp_server.training.config import load_train_config
from gendp_server.training.dataset import (
    EpisodeArrays,
    position_dims,
    translate_windows,
    translation_shifts,
)
from gendp_server.training.trainer import TrainData, train
from gendp_server.training.windows import padded_indices

ARM = 10  # ee_pose numbers per arm: xyz, 6-D rotation, gripper


def test_position_dims_are_each_arms_xyz() -> None:
    assert position_dims("ee_pose", 2 * ARM).tolist() == [[0, 1, 2], [10, 11, 12]]
    assert position_dims("ee_pose", ARM).tolist() == [[0, 1, 2]]
    with pytest.raises(ValueError, match="ee_pose.*joint_pos"):
        position_dims("joint_pos", 14)


def test_translate_windows_moves_xyz_and_positions_only() -> None:
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(2, 2, 5, 3 + 4, generator=g)
    act = torch.randn(2, 6, 2 * ARM, generator=g)
    shift = torch.tensor([[0.01, -0.02, 0.03], [0.0, 0.0, -0.04]])
    before = (pts.clone(), act.clone())
    p2, a2 = translate_windows(pts, act, shift, position_dims("ee_pose", 2 * ARM))
    assert torch.equal(pts, before[0]) and torch.equal(act, before[1])  # inputs untouched
    torch.testing.assert_close(p2[..., :3] - pts[..., :3], shift[:, None, None].expand(2, 2, 5, 3))
    assert torch.equal(p2[..., 3:], pts[..., 3:])  # the fields' channels stay
    for arm in (0, 1):
        xyz = slice(arm * ARM, arm * ARM + 3)
        rest = slice(arm * ARM + 3, (arm + 1) * ARM)
        torch.testing.assert_close(a2[..., xyz] - act[..., xyz], shift[:, None].expand(2, 6, 3))
        assert torch.equal(a2[..., rest], act[..., rest])  # rotation and gripper stay


def test_translation_shifts_are_seeded_and_bounded() -> None:
    a = translation_shifts(4096, (0.01, 0.0, 0.04), seed=7)
    assert torch.equal(a, translation_shifts(4096, (0.01, 0.0, 0.04), seed=7))
    assert not torch.equal(a, translation_shifts(4096, (0.01, 0.0, 0.04), seed=8))
    assert a.shape == (4096, 3) and a.dtype == torch.float32
    assert (a[:, 1] == 0).all()
    for axis, r in ((0, 0.01), (2, 0.04)):
        assert a[:, axis].abs().max() <= r and a[:, axis].abs().max() > 0.9 * r
        assert abs(float(a[:, axis].mean())) < 0.05 * r  # centred, both directions


def _reach_episodes(heights: list[float], length: int = 16) -> list[EpisodeArrays]:
    """One arm reaching down onto an object at ``height``: the action's z is always the
    object's top plus a descending offset, so the right action is relative to the object.
    The other arm holds still. Points: the object's cluster (and a clock channel)."""
    rng = np.random.default_rng(0)
    blob = rng.normal(0, 0.01, (32, 3)).astype(np.float32)
    out = []
    for h in heights:
        t = np.arange(length, dtype=np.float32)
        offset = 0.10 * (1 - t / (length - 1))  # 10 cm above the object down to it
        act = np.zeros((length, 2 * ARM), np.float32)
        act[:, 2] = h + offset
        act[:, 3], act[:, 7] = 1.0, 1.0  # identity rotation's first two columns
        act[:, ARM + 2] = 0.3
        act[:, ARM + 3], act[:, ARM + 7] = 1.0, 1.0
        frames = []
        for i in range(length):
            xyz = blob + np.array([0.0, 0.0, h], np.float32)
            clock = np.full((len(blob), 1), i / length, np.float32)
            frames.append(np.concatenate([xyz, clock], axis=1))
        out.append(EpisodeArrays(np.stack(frames), act))
    return out


def _z_error(ckpt: Path, episodes: list[EpisodeArrays]) -> float:
    pol = load_checkpoint(ckpt, num_inference_steps=8)
    errs = []
    for ep in episodes:
        for start in (0, 5):
            idx = padded_indices(start, pol.horizon, ep.length)
            chunk = pol.predict(torch.from_numpy(ep.points[idx[: pol.obs_horizon]])[None])[0]
            errs.append(np.abs(chunk[:, 2] - ep.actions[idx, 2]).mean())
    return float(np.mean(errs))


def test_translation_augmentation_reaches_objects_outside_the_training_range(
    tmp_path: Path,
) -> None:
    """Trained on objects at 0-2 cm, evaluated on ones at -5 and +7 cm: with the
    augmentation (+-6 cm) the policy reaches down onto them; without it, it stays near
    the heights it saw (2-3 cm off; the normalizer's range and the sampler's clip keep it
    there). Same training for
    both (1000 steps; at 400 the augmented one has not yet learned the relation)."""
    train_eps = _reach_episodes([0.0, 0.01, 0.02])
    test_eps = _reach_episodes([-0.05, 0.07])
    base = dict(
        num_steps=1000,
        val_fraction=0.0,
        checkpoint_every=10_000,
        keep_step_checkpoints=False,
        policy={"noise": {"prediction_type": "sample"}},
        optim={"lr": 3e-3},
    )
    data = TrainData(train_eps, "ee_pose", ["front"], (48, 64), dataset_hash="reach")
    aug = train(
        load_train_config("tiny", augment={"translate_m": [0.0, 0.0, 0.06]}, **base),
        data,
        tmp_path / "aug",
        progress=False,
    )
    plain = train(load_train_config("tiny", **base), data, tmp_path / "plain", progress=False)

    # the served policy's action range covers the shifted targets
    norm = load_checkpoint(aug.checkpoint).config.normalizer
    assert norm["input_max"][2] == pytest.approx(0.02 + 0.10 + 0.06, abs=1e-6)
    assert norm["input_min"][2] == pytest.approx(0.0 - 0.06, abs=1e-6)
    assert norm["input_max"][ARM + 2] == pytest.approx(0.3 + 0.06, abs=1e-6)
    assert norm["input_max"][3] == pytest.approx(1.0)  # rotation's limits unchanged

    aug_err, plain_err = _z_error(aug.checkpoint, test_eps), _z_error(plain.checkpoint, test_eps)
    print(f"z error on unseen heights: augmented {aug_err:.4f} m, plain {plain_err:.4f} m")
    assert aug_err < 0.012, (aug_err, plain_err)  # measured 0.0087
    assert plain_err > 0.018, (aug_err, plain_err)  # measured 0.0221
    # and the augmentation costs nothing on the heights it trained on
    assert _z_error(aug.checkpoint, train_eps) < 0.012


def test_translation_augmentation_needs_ee_pose(tmp_path: Path) -> None:
    from tests.training.synthetic import make_episodes

    data = TrainData(make_episodes(2), "joint_pos", ["front"], (48, 64), dataset_hash="s")
    cfg = load_train_config("tiny", num_steps=2, val_fraction=0.0,
                            augment={"translate_m": [0.0, 0.0, 0.02]})  # fmt: skip
    with pytest.raises(ValueError, match="augment.translate_m.*ee_pose"):
        train(cfg, data, tmp_path / "run", progress=False)
