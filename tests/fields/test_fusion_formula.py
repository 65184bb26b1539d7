"""The D3Fields/GenDP fusion formula on hand-made views, edge cases included."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from gendp_server.fields.fusion import (
    fuse_descriptors,
    fused_depth_difference,
    normalized_grid,
    project_and_weigh,
    sample_features,
)
from gendp_server.fields.semantic import semantic_fields

MU = 0.02
H, W = 8, 10
K = torch.tensor([[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]])


def views(depths: list[float | np.ndarray], poses: list[np.ndarray] | None = None):
    """(1, V, ...) intrinsics, T_camera_frame and depth maps (constant or given)."""
    V = len(depths)
    d = torch.stack([torch.as_tensor(x, dtype=torch.float32).expand(H, W).clone() for x in depths])[
        None
    ]
    T = torch.eye(4).expand(1, V, 4, 4).clone()
    if poses is not None:
        T = torch.as_tensor(np.stack(poses), dtype=torch.float32)[None]
    return K.expand(1, V, 3, 3), T, d


def point_at_pixel(u: float, v: float, z: float) -> list[float]:
    return [(u - 4.5) * z / 10.0, (v - 3.5) * z / 10.0, z]


def test_weight_and_validity_follow_the_formula() -> None:
    # one view seeing a wall at 1 m; points at several depth differences dr = 1 - z
    drs = [0.0, 0.01, MU, 2 * MU, 5 * MU, -0.5 * MU, -0.999 * MU, -1.001 * MU, -3 * MU]
    pts = torch.tensor([[point_at_pixel(4, 3, 1.0 - dr) for dr in drs]])
    intr, T, d = views([1.0])
    proj = project_and_weigh(pts, intr, T, d, MU)
    for k, dr in enumerate(drs):
        expect_valid = dr > -MU
        assert bool(proj.valid[0, 0, k]) == expect_valid, dr
        w = math.exp(min(MU - abs(dr), 0.0) / MU) if expect_valid else 0.0
        assert float(proj.weight[0, 0, k]) == pytest.approx(w, rel=1e-4, abs=1e-6), dr
    assert torch.allclose(proj.depth_difference[0, 0], torch.tensor(drs), atol=1e-5)


def test_no_valid_view_gives_zero_and_invalid_edges() -> None:
    # views: depth zero everywhere, NaN everywhere, a wall at 1 m
    intr, T, d = views([0.0, float("nan"), 1.0])
    pts = torch.tensor(
        [
            [
                point_at_pixel(4, 3, 1.0),  # seen by view 2 only
                [0.0, 0.0, -1.0],  # behind every camera
                point_at_pixel(40, 3, 1.0),  # outside the image (u = 40)
                point_at_pixel(4, -5, 1.0),  # outside the image (v < 0)
                point_at_pixel(4, 3, 1.5),  # behind the wall: occluded in view 2
                [0.0, 0.0, 0.0],  # at the camera centre
            ]
        ]
    )
    proj = project_and_weigh(pts, intr, T, d, MU)
    assert not proj.valid[0, 0].any(), "depth zero must never be valid"
    assert not proj.valid[0, 1].any(), "NaN depth must never be valid"
    assert proj.valid[0, 2].tolist() == [True, False, False, False, False, False]
    feats = torch.full((1, 3, 5, 2, 2), 7.0)  # every view's feature is 7 everywhere
    per_view = sample_features(feats, proj.uv, (H, W), 1.0, "gendp")
    fused = fuse_descriptors(proj, per_view)
    assert torch.allclose(fused[0, 0], torch.full((5,), 7.0))
    assert torch.equal(fused[0, 1:], torch.zeros(5, 5)), "no valid view must give zero"
    assert torch.isfinite(fused).all()
    # zero descriptor -> similarity 0, not NaN
    sim = semantic_fields(fused, torch.ones(1, 5))
    assert float(sim[0, 0, 0]) == pytest.approx(1.0)
    assert torch.equal(sim[0, 1:, 0], torch.zeros(5))
    # fused depth difference: mu when nothing is valid
    dist = fused_depth_difference(proj, MU)
    assert float(dist[0, 0]) == pytest.approx(0.0, abs=1e-6)
    assert torch.allclose(dist[0, 1:], torch.full((5,), MU))


def test_count_versus_weight_sum_normalization() -> None:
    # two walls: view 0 at the point (dr = 0, w = 1), view 1 far behind (dr = 3 mu, w = e^-2)
    intr, T, d = views([1.0, 1.0 + 3 * MU])
    pts = torch.tensor([[point_at_pixel(4, 3, 1.0)]])
    proj = project_and_weigh(pts, intr, T, d, MU)
    w1 = math.exp(-2.0)
    assert proj.valid[0, :, 0].tolist() == [True, True]
    assert float(proj.weight[0, 1, 0]) == pytest.approx(w1, rel=1e-4)
    f = torch.tensor([[[[1.0, 0.0]], [[0.0, 1.0]]]])  # (B=1, V=2, K=1, C=2)
    count = fuse_descriptors(proj, f, "count")[0, 0]
    wsum = fuse_descriptors(proj, f, "weight_sum")[0, 0]
    assert count.tolist() == pytest.approx([1.0 / 2, w1 / 2], rel=1e-4)
    assert wsum.tolist() == pytest.approx([1 / (1 + w1), w1 / (1 + w1)], rel=1e-4)
    with pytest.raises(ValueError, match="normalization"):
        fuse_descriptors(proj, f, "mean")  # type: ignore[arg-type]


def test_gendp_sampling_normalizes_by_image_size_with_align_corners() -> None:
    # a 640x480 image's pixel (0, 0) -> grid (-1, -1); pixel (639, 479) with prescale 1 -> (1, 1)
    uv = torch.tensor([[0.0, 0.0], [639.0, 479.0], [319.5, 239.5]])
    g, align = normalized_grid(uv, (480, 640), 1.0, "gendp")
    assert align is True
    assert torch.allclose(g, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]), atol=1e-6)
    # GenDP resizes by 0.5 first (320x240): pixel 638 -> 319 / 319 = 1
    g, _ = normalized_grid(torch.tensor([[638.0, 478.0]]), (480, 640), 0.5, "gendp")
    assert torch.allclose(g, torch.tensor([[1.0, 1.0]]))
    # geometric: pixel centres tile the feature map: pixel 0's centre is 0.5 px in
    g, align = normalized_grid(
        torch.tensor([[-0.5, -0.5], [639.5, 479.5]]), (480, 640), 1.0, "geometric"
    )
    assert align is False
    assert torch.allclose(g, torch.tensor([[-1.0, -1.0], [1.0, 1.0]]), atol=1e-6)


def test_bilinear_feature_sampling_on_a_ramp() -> None:
    # feature map value = column index of a 4-wide map; GenDP maps pixel u of a W=10 image
    # to column u / 9 * 3
    fmap = torch.arange(4.0).expand(2, 4)[None, None, None]  # (1, 1, 1, 2, 4)
    uv = torch.tensor([[[[0.0, 0.0], [4.5, 1.0], [9.0, 7.0], [-20.0, 3.0]]]])
    out = sample_features(fmap, uv, (H, W), 1.0, "gendp")[0, 0, :, 0]
    assert out.tolist() == pytest.approx([0.0, 1.5, 3.0, 0.0], abs=1e-5)


def test_point_hidden_by_an_occluder_takes_nothing_from_that_view() -> None:
    # view 0 sees the point's surface; view 1 sees an occluder 10 cm in front of it
    occ = np.full((H, W), 0.9, dtype=np.float32)
    intr, T, d = views([1.0, occ])
    pts = torch.tensor([[point_at_pixel(4, 3, 1.0)]])
    proj = project_and_weigh(pts, intr, T, d, MU)
    assert proj.valid[0, :, 0].tolist() == [True, False]
    f = torch.tensor([[[[1.0, 0.0]], [[0.0, 1.0]]]])
    assert fuse_descriptors(proj, f)[0, 0].tolist() == [1.0, 0.0]
