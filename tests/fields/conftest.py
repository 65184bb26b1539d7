"""Fixtures: the synthetic scene (rendered once) and a tiny random-weight DINOv2 on disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gendp_protocols.synthetic import SyntheticScene


@pytest.fixture(scope="session")
def scene() -> SyntheticScene:
    return SyntheticScene()


@pytest.fixture(scope="session")
def scene_obs(scene: SyntheticScene):
    """4 x 640x480 views, depth uint16 mm."""
    return scene.observation()


@pytest.fixture(scope="session")
def small_obs(scene: SyntheticScene):
    """4 x 160x120 views, float32 metres (cheap, for backbone tests)."""
    return scene.observation(height=120, width=160, depth_unit="m")


@pytest.fixture(scope="session")
def tiny_dinov2_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight DINOv2 (same architecture, tiny sizes) saved like a hub snapshot."""
    import torch
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=56,
    )
    d = tmp_path_factory.mktemp("dinov2_tiny")
    Dinov2Model(cfg).eval().save_pretrained(d)
    return d


def surface_interior(
    scene: SyntheticScene, obs, points: np.ndarray, sid: np.ndarray, margin: int = 2
):
    """(K,) True where, in every camera that sees the point unoccluded, the pixels within
    ``margin`` of its projection all show the point's own surface (away from silhouettes)."""
    ok = np.ones(len(points), dtype=bool)
    for cam in obs.cameras:
        H, W = cam.image_size
        _, _, sid_img = scene.render(cam.K, cam.T_world_camera, H, W)
        T_cw = np.linalg.inv(cam.T_world_camera)
        pc = points @ T_cw[:3, :3].T + T_cw[:3, 3]
        u = cam.K[0, 0] * pc[:, 0] / pc[:, 2] + cam.K[0, 2]
        v = cam.K[1, 1] * pc[:, 1] / pc[:, 2] + cam.K[1, 2]
        ui, vi = np.round(u).astype(int), np.round(v).astype(int)
        inside = (ui >= margin) & (ui < W - margin) & (vi >= margin) & (vi < H - margin)
        for i in np.flatnonzero(inside):
            patch = sid_img[
                vi[i] - margin : vi[i] + margin + 1, ui[i] - margin : ui[i] + margin + 1
            ]
            centre = sid_img[vi[i], ui[i]]
            if centre == sid[i] and not (patch == sid[i]).all():
                ok[i] = False
    return ok
