"""The gather-sum fusion (the default) equals the reference (sample every view, then sum)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gendp_server.fields import FieldsConfig, FieldsPipeline, ReferenceDescriptors, RgbBackbone
from gendp_server.fields.backbones import RGB_CENTRE, RGB_DESCRIPTOR_SPACE
from gendp_server.fields.fusion import (
    bilinear_taps,
    fuse_colors,
    fuse_descriptors,
    fuse_features,
    project_and_weigh,
    sample_features,
)

MU = 0.02
TOL = 1e-5


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) T_camera_frame of an OpenCV camera at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T_fc = np.eye(4)
    T_fc[:3, :3] = np.stack([x, y, z], axis=1)
    T_fc[:3, 3] = eye
    return np.linalg.inv(T_fc)


def random_views(seed: int, B: int = 2, V: int = 3, H: int = 48, W: int = 64):
    """Random cameras around the origin, depth maps with holes (0) and NaN, and points:
    on the observed surfaces, in free space, behind the cameras, next to a camera plane."""
    rng = np.random.default_rng(seed)
    intr = np.zeros((B, V, 3, 3), np.float32)
    T = np.zeros((B, V, 4, 4), np.float32)
    for b in range(B):
        for v in range(V):
            f = rng.uniform(40, 70)
            intr[b, v] = [[f, 0, W / 2 - 0.5 + rng.normal()], [0, f, H / 2 - 0.5], [0, 0, 1]]
            ang = rng.uniform(0, 2 * np.pi)
            eye = np.array([np.cos(ang), np.sin(ang), rng.uniform(0.3, 0.8)])
            T[b, v] = look_at(eye, rng.normal(0, 0.05, 3))
    depth = rng.uniform(0.6, 1.4, (B, V, H, W)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    depth[rng.random(depth.shape) < 0.1] = np.nan
    K = 500
    pts = rng.normal(0, 0.4, (B, K, 3)).astype(np.float32)
    # points exactly on the surface seen by view 0 (valid there), some near its camera plane
    for b in range(B):
        n = 200
        u = rng.uniform(-1, W, n)
        vv = rng.uniform(-1, H, n)
        z = rng.uniform(0.6, 1.4, n)
        cam = np.stack([(u - intr[b, 0, 0, 2]) / intr[b, 0, 0, 0] * z, (vv - intr[b, 0, 1, 2]) / intr[b, 0, 1, 1] * z, z], 1)  # fmt: skip
        cam[:20, 2] = rng.uniform(-1e-7, 1e-7, 20)  # on the camera plane: huge uv
        T_fc = np.linalg.inv(T[b, 0].astype(np.float64))
        pts[b, :n] = cam @ T_fc[:3, :3].T + T_fc[:3, 3]
    pts[:, -10:] = [0.0, 0.0, 100.0]  # outside every view
    return (
        torch.from_numpy(pts),
        torch.from_numpy(intr),
        torch.from_numpy(T),
        torch.from_numpy(depth),
    )


def reference(proj, feats, hw, prescale, mode, normalization):
    return fuse_descriptors(
        proj, sample_features(feats, proj.uv, hw, prescale, mode), normalization
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(("mode", "prescale"), [("gendp", 1.0), ("gendp", 0.5), ("geometric", 1.0)])
@pytest.mark.parametrize("normalization", ["count", "weight_sum"])
def test_gather_fusion_equals_the_reference_on_random_scenes(
    seed: int, mode: str, prescale: float, normalization: str
) -> None:
    pts, intr, T, depth = random_views(seed)
    B, V, H, W = depth.shape
    proj = project_and_weigh(pts, intr, T, depth, MU)
    assert proj.valid.any() and (proj.n_valid == 0).any(), "test setup: both kinds of points"
    gen = torch.Generator().manual_seed(seed)
    for C, (h, w) in ((3, (H, W)), (64, (6, 8)), (384, (3, 4))):
        # channels-last like the backbones, and a plain contiguous (B, V, C, h, w) too
        cl = torch.randn(B, V, h, w, C, generator=gen).permute(0, 1, 4, 2, 3)
        for feats in (cl, cl.contiguous()):
            ref = reference(proj, feats, (H, W), prescale, mode, normalization)
            got = fuse_features(proj, feats, (H, W), prescale, mode, normalization)
            assert got.shape == (B, pts.shape[1], C) and got.dtype == torch.float32
            torch.testing.assert_close(got, ref, atol=TOL, rtol=0)
            assert torch.equal(got[proj.n_valid == 0], torch.zeros_like(got[proj.n_valid == 0]))
    assert torch.isfinite(got).all()


def test_taps_read_what_grid_sample_reads_at_edges_and_nan() -> None:
    # pixel coordinates on the border, just outside it, far away and NaN
    uv = torch.tensor(
        [
            [0.0, 0.0],
            [9.0, 7.0],
            [-0.4, 3.0],
            [9.4, 3.0],
            [-1.2, 2.0],
            [4.5, 3.5],
            [1e9, 2.0],
            [float("nan"), 1.0],
            [float("inf"), 1.0],
        ]  # fmt: skip
    )[None, None]
    fmap = torch.randn(1, 1, 2, 4, 5)
    for mode in ("gendp", "geometric"):
        index, weight = bilinear_taps(uv, (8, 10), (4, 5), 1.0, mode)
        assert index.min() >= 0 and index.max() < 20
        table = fmap[0, 0].permute(1, 2, 0).reshape(20, 2)
        got = (table[index] * weight[..., None]).sum(-2)
        ref = sample_features(fmap, uv, (8, 10), 1.0, mode)
        torch.testing.assert_close(got, ref, atol=1e-6, rtol=0)
    assert torch.equal(weight[0, 0, 6:], torch.zeros(3, 4)), "far off and NaN read nothing"


def test_colour_fusion_equals_the_reference() -> None:
    pts, intr, T, depth = random_views(3)
    B, V, H, W = depth.shape
    images = torch.randint(0, 256, (B, V, H, W, 3), dtype=torch.uint8)
    proj = project_and_weigh(pts, intr, T, depth, MU)
    rgb = images.permute(0, 1, 4, 2, 3).float() / 255.0
    for normalization in ("count", "weight_sum"):
        ref = reference(proj, rgb, (H, W), 1.0, "gendp", normalization)
        torch.testing.assert_close(fuse_colors(proj, images, normalization), ref, atol=TOL, rtol=0)
        # the rgb backbone's centred colour: zero padding and views without a hit included
        ref = reference(proj, rgb - RGB_CENTRE, (H, W), 1.0, "gendp", normalization)
        got = fuse_colors(proj, images, normalization, centre=RGB_CENTRE)
        torch.testing.assert_close(got, ref, atol=TOL, rtol=0)


@pytest.mark.parametrize("sampling", ["gendp", "geometric"])
def test_pipeline_gather_and_reference_agree_on_the_analytic_scene(small_obs, sampling) -> None:
    """The whole pipeline with either fusion: same points, descriptors, fields, colours
    (with the rgb backbone the gather reads the uint8 images, no backbone call)."""
    cfg = FieldsConfig(num_points=600, feature_sampling=sampling)
    rng = np.random.default_rng(0)
    refs = ReferenceDescriptors(["a", "b"], rng.uniform(-0.5, 0.5, (2, 3)), RGB_DESCRIPTOR_SPACE)
    outs = {
        fusion: FieldsPipeline(cfg, refs, backbone=RgbBackbone(), fusion=fusion).compute(
            [small_obs, small_obs], with_colors=True, with_descriptors=True
        )
        for fusion in ("gather", "reference")
    }
    for fast, ref in zip(outs["gather"], outs["reference"]):
        np.testing.assert_array_equal(fast.points, ref.points)
        np.testing.assert_allclose(fast.descriptors, ref.descriptors, atol=TOL, rtol=0)
        np.testing.assert_allclose(fast.semantic, ref.semantic, atol=TOL, rtol=0)
        assert np.abs(fast.colors.astype(int) - ref.colors.astype(int)).max() <= 1
        assert fast.descriptors.any(), "the scene's points must see colour"
    assert FieldsPipeline(cfg, refs, backbone=RgbBackbone()).fusion == "auto"
    with pytest.raises(ValueError, match="fusion"):
        FieldsPipeline(cfg, refs, backbone=RgbBackbone(), fusion="loop")  # type: ignore[arg-type]


def test_analytic_scene_with_wide_features(scene_obs) -> None:
    """GenDP's scale on the rendered scene: K = 4000, 24x32 maps of 1024-D, prescale 0.5."""
    pipe = FieldsPipeline(FieldsConfig(num_points=4000))
    out = pipe.compute([scene_obs])[0]
    views = pipe._views(scene_obs, np.eye(4))
    pts = torch.from_numpy(out.points)[None]
    proj = project_and_weigh(
        pts, views.intrinsics[None], views.T_camera_frame[None], views.depth[None], MU
    )
    feats = torch.randn(4, 24, 32, 1024, generator=torch.Generator().manual_seed(0))
    feats = feats.permute(0, 3, 1, 2)[None]
    hw = tuple(views.depth.shape[-2:])
    for mode in ("gendp", "geometric"):
        ref = reference(proj, feats, hw, 0.5, mode, "count")
        torch.testing.assert_close(fuse_features(proj, feats, hw, 0.5, mode), ref, atol=TOL, rtol=0)
