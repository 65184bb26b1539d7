"""The pipeline on an analytically rendered tabletop whose geometry and colours are known."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gendp_server.fields import (
    EmptyPointCloud,
    FieldsConfig,
    FieldsPipeline,
    ReferenceDescriptors,
    WorkspaceBox,
)
from gendp_server.fields.backbones import RGB_CENTRE, RGB_DESCRIPTOR_SPACE
from gendp_server.fields.fusion import project_and_weigh

from tests.fields.conftest import surface_interior


def colour_references(scene) -> ReferenceDescriptors:
    return ReferenceDescriptors(
        names=[o.name for o in scene.objects],
        descriptors=np.array([o.color for o in scene.objects], dtype=np.float32) / 255.0
        - RGB_CENTRE,
        descriptor_space=RGB_DESCRIPTOR_SPACE,
    )


@pytest.fixture(scope="module")
def rgb_out(scene, scene_obs):
    pipe = FieldsPipeline(FieldsConfig(num_points=2000), colour_references(scene))
    return pipe, pipe.compute([scene_obs], with_colors=True, with_descriptors=True)[0]


def test_world_cloud_is_on_the_true_surface(scene, rgb_out) -> None:
    _, out = rgb_out
    assert out.points.shape == (2000, 3) and out.points.dtype == np.float32
    dist, sid = scene.surface_distance(out.points.astype(np.float64))
    assert dist.max() < 0.003, f"max distance to the true surface {dist.max() * 1e3:.2f} mm"
    # every object is in the cloud, the table (z = 0) is cropped away by z >= 0.01
    assert set(np.unique(sid)) == set(range(1, len(scene.objects) + 1))
    lo, hi = np.array(FieldsConfig().workspace.bounds())
    assert (out.points >= lo - 1e-6).all() and (out.points <= hi + 1e-6).all()


def test_rgb_backbone_fuses_the_true_surface_colour(scene, scene_obs, rgb_out) -> None:
    _, out = rgb_out
    _, sid = scene.surface_distance(out.points.astype(np.float64))
    interior = surface_interior(scene, scene_obs, out.points.astype(np.float64), sid)
    assert interior.sum() > 500
    true = scene.colors[sid].astype(np.float32) / 255.0 - RGB_CENTRE  # the centred colour
    err = np.abs(out.descriptors - true).max(axis=1)
    assert np.percentile(err[interior], 99) < 2.5 / 255, err[interior].max()
    # the fused uint8 colour of interior points is the object's colour
    assert (np.abs(out.colors[interior].astype(int) - scene.colors[sid[interior]]) <= 2).all()


def test_occluded_view_contributes_nothing(scene, scene_obs) -> None:
    """Points on the red box hidden from a camera by the yellow post: that view is invalid,
    and the fused colour is still red."""
    cfg = FieldsConfig(num_points=2000)
    pipe = FieldsPipeline(cfg)
    red = scene.objects[0]
    # points on the red box's face toward the yellow post (y = -0.04)
    xs, zs = np.meshgrid(np.linspace(0.07, 0.13, 13), np.linspace(0.01, 0.09, 17))
    pts = np.stack([xs.ravel(), np.full(xs.size, red.center[1] - red.half_size[1]), zs.ravel()], 1)
    occluded = np.zeros((len(scene_obs.cameras), len(pts)), dtype=bool)
    for v, cam in enumerate(scene_obs.cameras):
        c = cam.T_world_camera[:3, 3]
        dirs = pts - c
        t, sid = scene.raycast(np.broadcast_to(c, dirs.shape), dirs)
        occluded[v] = (sid != 1) & (t < 1.0 - 0.05)  # something well in front of the point
    assert occluded.any(), "scene must contain an occluded (point, view) pair"
    views = pipe._views(scene_obs, np.eye(4))
    proj = project_and_weigh(
        torch.from_numpy(pts.astype(np.float32))[None],
        views.intrinsics[None],
        views.T_camera_frame[None],
        views.depth[None],
        cfg.mu_m,
    )
    valid = proj.valid[0].numpy()
    assert not (valid & occluded).any(), "an occluded view was counted as valid"
    seen = valid.any(axis=0)
    rgb = torch.from_numpy(np.stack([c.color for c in scene_obs.cameras])).permute(0, 3, 1, 2)
    from gendp_server.fields.fusion import fuse_descriptors, sample_features

    feats = sample_features(rgb[None].float() / 255, proj.uv, (480, 640), 1.0, "gendp")
    fused = fuse_descriptors(proj, feats)[0].numpy()
    hidden_somewhere = occluded.any(axis=0) & seen
    assert hidden_somewhere.sum() >= 5
    # interior of the face: the fused colour is red despite the yellow occluder
    inner = (
        hidden_somewhere
        & (pts[:, 0] > 0.075)
        & (pts[:, 0] < 0.125)
        & (pts[:, 2] > 0.015)
        & (pts[:, 2] < 0.085)
    )
    assert np.abs(fused[inner] - np.array(red.color) / 255).max() < 0.02


def test_colour_reference_separates_its_object(scene, rgb_out) -> None:
    _, out = rgb_out
    _, sid = scene.surface_distance(out.points.astype(np.float64))
    for m, _obj in enumerate(scene.objects):
        truth = sid == m + 1
        pred = out.semantic[:, m] > 0.95
        tp = (pred & truth).sum()
        precision, recall = tp / max(pred.sum(), 1), tp / truth.sum()
        assert precision >= 0.95 and recall >= 0.95, (out.channels[m], precision, recall)
    assert out.semantic.min() >= 0 and out.semantic.max() <= 1


def test_policy_input_and_batching(scene, scene_obs, rgb_out) -> None:
    pipe, single = rgb_out
    x = pipe.policy_input(single)
    assert x.shape == (2000, 3 + len(scene.objects)) and x.dtype == np.float32
    assert np.array_equal(x[:, :3], single.points) and np.array_equal(x[:, 3:], single.semantic)
    # float-metre depth of the same scene, batched with the mm one: one backbone/fusion call
    obs_m = scene.observation(depth_unit="m", seq=1)
    both = pipe.compute([scene_obs, obs_m])
    assert len(both) == 2 and both[0].timings["batch_size"] == 2
    np.testing.assert_allclose(both[0].semantic, single.semantic, atol=1e-5)
    np.testing.assert_array_equal(both[0].points, single.points)
    d, _ = scene.surface_distance(both[1].points.astype(np.float64))
    assert d.max() < 0.003
    for k in ("geometry", "fps", "backbone", "fusion", "semantic", "total"):
        assert both[0].timings[k] >= 0


def test_base_frame_moves_the_cloud(scene) -> None:
    from gendp_protocols.messages import Proprio

    T_wb = np.eye(4)
    T_wb[:3, 3] = [0.0, -0.4, 0.0]
    obs = scene.observation(
        height=240,
        width=320,
        proprio=Proprio(joint_pos=np.zeros(14), T_world_base=np.stack([T_wb, T_wb])),
    )
    ws = WorkspaceBox(
        x=(-0.35, 0.35), y=(0.1, 0.9), z=(0.01, 0.5)
    )  # the same box, in the base frame
    base = FieldsPipeline(FieldsConfig(num_points=500, frame="base", workspace=ws)).compute([obs])[
        0
    ]
    d, _ = scene.surface_distance(base.points.astype(np.float64) + [0.0, -0.4, 0.0])
    assert d.max() < 0.003


def test_empty_workspace_is_a_clear_error(scene_obs) -> None:
    ws = WorkspaceBox(x=(2.0, 3.0))
    with pytest.raises(EmptyPointCloud, match="workspace"):
        FieldsPipeline(FieldsConfig(num_points=100, workspace=ws)).compute([scene_obs])


def test_cache_key_covers_every_setting(scene) -> None:
    base = FieldsConfig()
    keys = {base.cache_key()}
    variants = [
        {"num_points": 4000},
        {"voxel_size_m": 0.003},
        {"mu_m": 0.03},
        {"surface_threshold_m": 0.004},
        {"surface_threshold_m": None},
        {"normalization": "weight_sum"},
        {"feature_sampling": "geometric"},
        {"workspace": WorkspaceBox(z=(0.0, 0.5))},
        {"pixel_stride": 2},
        {"remove_robot_radius_m": 0.02},
        {"gripper_points_per_arm": 100},
        {"frame": "base"},
    ]
    for v in variants:
        keys.add(base.model_copy(update=v).cache_key())
    keys.add(base.cache_key(colour_references(scene)))
    assert len(keys) == len(variants) + 2
    with pytest.raises(ValueError, match="weights_sha256"):
        FieldsConfig.model_validate({"backbone": {"kind": "dinov2", "model": "x"}}).cache_key()
    a = FieldsConfig.model_validate(
        {"backbone": {"kind": "dinov2", "model": "x", "weights_sha256": "a" * 64}}
    )
    b = FieldsConfig.model_validate(
        {"backbone": {"kind": "dinov2", "model": "x", "weights_sha256": "b" * 64}}
    )
    assert a.cache_key() != b.cache_key()


def test_rgb_channels_are_not_constant(scene, rgb_out) -> None:
    """Issue 24: with the uncentred colour every channel was ~1 on every point. Centred, a
    colour channel is high on its object and low on objects of other colours."""
    _, out = rgb_out
    _, sid = scene.surface_distance(out.points.astype(np.float64))
    for m, _obj in enumerate(scene.objects):
        own, other = out.semantic[sid == m + 1, m], out.semantic[(sid > 0) & (sid != m + 1), m]
        assert np.median(own) > 0.95 and np.median(other) < 0.5, (out.channels[m], own, other)
        assert out.semantic[:, m].std() > 0.2, out.channels[m]
