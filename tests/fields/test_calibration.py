"""Per-channel calibration of the semantic fields: the constants come from labelled
pixels, the fields apply them, the references carry them (and their hash says so)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gendp_server.fields import calibration as cal
from gendp_server.fields.references import ReferenceDescriptors
from gendp_server.fields.semantic import semantic_fields

PARTS = ["background", "table", "robot", "mug_body", "mug_handle", "tree_pole", "tree_branch"]
OBJECTS = {"mug": ["mug_body", "mug_handle"], "mug_tree": ["tree_pole", "tree_branch"]}


def _pixels(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A handle channel like the measured one: 0.975 on the handle, 0.928 on the body,
    0.90 on the branch, 0.71 on the pole, and a bright table that must not count."""
    means = {3: 0.928, 4: 0.975, 5: 0.712, 6: 0.900, 1: 0.99, 0: 0.0, 2: 0.5}
    labels = rng.integers(0, len(PARTS), 20000).astype(np.uint8)
    values = np.array([means[int(i)] for i in labels]) + rng.normal(0, 0.01, labels.size)
    return values.clip(0, 1)[:, None].astype(np.float32), labels


def test_fit_maps_the_strongest_other_part_to_0_and_the_part_to_1() -> None:
    values, labels = _pixels(np.random.default_rng(0))
    (c,) = cal.fit(values, labels, PARTS, {"mug_handle": "mug_handle"}, OBJECTS).values()
    body = values[labels == 3, 0]
    assert c.lo == pytest.approx(np.median(body))  # the body, not the table (0.99)
    assert c.hi == pytest.approx(np.median(values[labels == 4, 0]))
    assert set(c.stats["against"]) == {"mug_body", "tree_pole", "tree_branch"}
    # descriptors along one axis scaled so that their cosine with the reference is the value
    raw = torch.from_numpy(values)[None]
    desc = torch.cat([raw, (1 - raw**2).clamp(min=0).sqrt()], dim=-1)
    ref = torch.tensor([[1.0, 0.0]])
    assert torch.allclose(semantic_fields(desc, ref), raw, atol=1e-5)
    out = semantic_fields(desc, ref, (torch.tensor([c.lo]), torch.tensor([c.hi])))
    # a monotone map: same order, larger swing between the handle and its own mug
    assert (out[0, labels == 4, 0].mean() - out[0, labels == 3, 0].mean()) > 0.8
    assert (raw[0, labels == 4, 0].mean() - raw[0, labels == 3, 0].mean()) < 0.06
    # an object channel counts every part of the object as its own
    (obj,) = cal.fit(values, labels, PARTS, {"mug": "mug"}, OBJECTS).values()
    assert obj.stats["own"] == ["mug_body", "mug_handle"]
    assert set(obj.stats["against"]) == {"tree_pole", "tree_branch"}


def test_a_channel_that_does_not_separate_stays_as_it_is() -> None:
    rng = np.random.default_rng(1)
    labels = rng.integers(3, 7, 5000).astype(np.uint8)
    values = rng.uniform(0.9, 1.0, (5000, 1)).astype(np.float32)
    (c,) = cal.fit(values, labels, PARTS, {"h": "mug_handle"}, OBJECTS).values()
    assert (c.lo, c.hi) == (0.0, 1.0) and "identity" in c.stats


def test_unknown_parts_name_what_is_wrong() -> None:
    values, labels = _pixels(np.random.default_rng(2))
    with pytest.raises(ValueError, match="'pencil_tip' names no part"):
        cal.fit(values, labels, PARTS, {"tip": "pencil_tip"}, OBJECTS)
    with pytest.raises(ValueError, match="no point of"):
        cal.fit(values, np.full_like(labels, 3), PARTS, {"h": "mug_handle"}, OBJECTS)


def test_references_carry_the_constants_and_their_hash_changes(tmp_path) -> None:
    refs = ReferenceDescriptors(["a", "b"], np.eye(2, 4), "learned-x")
    plain = refs.content_sha256()
    assert refs.calibration_range() is None
    chans = {"a": cal.ChannelCalibration(0.5, 0.9, {}), "b": cal.ChannelCalibration(0.2, 0.8, {})}
    refs.calibration = cal.to_json(chans, {"episodes": "x"})
    refs.save(tmp_path / "r")
    back = ReferenceDescriptors.load(tmp_path / "r")
    lo, hi = back.calibration_range()
    assert lo.tolist() == pytest.approx([0.5, 0.2]) and hi.tolist() == pytest.approx([0.9, 0.8])
    assert back.content_sha256() != plain
    assert ReferenceDescriptors.from_dict(back.to_dict()).content_sha256() == back.content_sha256()
    # uncalibrated references keep the hash checkpoints were trained with
    assert ReferenceDescriptors(["a", "b"], np.eye(2, 4), "learned-x").content_sha256() == plain
    partial = {"channels": {"a": {"lo": 0.5, "hi": 0.9}}}
    with pytest.raises(ValueError, match=r"no constants for channels \['b'\]"):
        ReferenceDescriptors(["a", "b"], np.eye(2, 4), "learned-x", calibration=partial)
    bad = {"channels": {"a": {"lo": 0.9, "hi": 0.5}, "b": {"lo": 0, "hi": 1}}}
    with pytest.raises(ValueError, match="calibration.a: lo 0.9, hi 0.5 is not a range"):
        ReferenceDescriptors(["a", "b"], np.eye(2, 4), "learned-x", calibration=bad)


def test_a_checkpoint_serves_the_calibration_it_was_trained_with(tmp_path) -> None:
    from gendp_server.policy.loaded import load_checkpoint
    from gendp_server.policy.testing import create_random_checkpoint

    chans = {"a": cal.ChannelCalibration(0.5, 0.9, {}), "b": cal.ChannelCalibration(0.2, 0.8, {})}
    vecs = np.eye(2, 384, dtype=np.float32)
    refs = ReferenceDescriptors(["a", "b"], vecs, "random", calibration=cal.to_json(chans, {}))
    create_random_checkpoint(tmp_path / "ckpt", references=refs, preset="tiny")
    served = load_checkpoint(tmp_path / "ckpt").reference_descriptors()
    assert served.calibration_range()[0].tolist() == pytest.approx([0.5, 0.2])
    assert served.content_sha256() == refs.content_sha256()
