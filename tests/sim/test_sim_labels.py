"""Part labels from real SAPIEN renders: every named part is seen, on the right object."""

from __future__ import annotations

import numpy as np
import pytest
from gendp_sim.env import SimEnv
from gendp_sim.labels import COMMON_PARTS, part_table
from gendp_sim.objects import FUNNEL_M
from gendp_sim.tasks import TASKS
from gendp_sim.tasks.base import entity_pose

from tests.sim.test_sim_cameras import back_project

W, H = 320, 240
MM = 0.001


def local_points(frames, labels, part_id: int, T_world_obj: np.ndarray) -> np.ndarray:
    """World points (N, 3) of every camera's pixels labelled ``part_id``, in the object frame."""
    pts = []
    for f, lab in zip(frames, labels):
        world = back_project(f.depth_m(), f.K, f.T_world_camera)
        pts.append(world[(lab == part_id) & (f.depth > 0)])
    p = np.concatenate(pts)
    T = np.linalg.inv(T_world_obj)
    return p @ T[:3, :3].T + T[:3, 3]


@pytest.fixture(scope="module", params=sorted(TASKS))
def labelled(request):
    env = SimEnv(request.param, W, H)
    seed = 3
    if request.param == "insert_pencil":  # a pencil with an eraser (half of them have one)
        while not env.task.instance_for_episode("test", seed)[1].pencil.eraser:
            seed += 1
    env.reset(seed=seed, split="unseen")
    obs, labels = env.observe_labelled()
    return env, obs, labels


def test_the_table_is_one_list_per_task_and_travels_in_the_episode_meta() -> None:
    for name, cls in TASKS.items():
        table = part_table(name)
        assert table.names[: len(COMMON_PARTS)] == COMMON_PARTS
        assert table.names[len(COMMON_PARTS) :] == tuple(p for g in cls.parts.values() for p in g)
        for obj, parts in cls.parts.items():
            assert table.ids_of(obj) == tuple(table.id(p) for p in parts)
    env = SimEnv("insert_pencil", render=False)
    env.reset(seed=0)
    assert env.meta()["part_labels"] == list(part_table("insert_pencil").names)


def test_labels_are_opt_in_and_leave_the_observation_alone(labelled) -> None:
    env, obs, labels = labelled
    assert len(labels) == len(obs.cameras)
    for f, lab in zip(obs.cameras, labels):
        assert lab.dtype == np.uint8 and lab.shape == f.depth.shape
    plain = env.observe()  # same scene state, no labels asked for
    for a, b in zip(obs.cameras, plain.cameras):
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
    assert "label" not in " ".join(type(obs).model_fields)


def test_every_named_part_is_seen_in_some_camera(labelled) -> None:
    env, _, labels = labelled
    table = env.part_table()
    counts = np.bincount(np.concatenate([lab.ravel() for lab in labels]), minlength=256)
    for part in table.names[1:]:  # background may be hidden by the table everywhere
        assert counts[table.id(part)] >= 5, f"{part}: {counts[table.id(part)]} pixels"
    assert counts[len(table.names) :].sum() == 0


def test_labels_sit_on_the_right_object(labelled) -> None:
    env, obs, labels = labelled
    table, task, frames = env.part_table(), env.task, obs.cameras
    q = 99  # percentile: depth is quantized to 1 mm and edges mix neighbours

    def part(name: str, entity) -> np.ndarray:
        return local_points(frames, labels, table.id(name), entity_pose(entity))

    table_pts = part("table", task.manipulated())  # any frame: only z matters (z up)
    assert np.percentile(np.abs(table_pts[:, 2] - table_pts[:, 2].mean()), q) < 3 * MM
    if env.task.name == "insert_pencil":
        spec = task.instance.pencil
        half = spec.length / 2
        tip, body, eraser = (
            part(n, task.pencil) for n in ("pencil_tip", "pencil_body", "pencil_eraser")
        )
        for p in (tip, body, eraser):  # on the pencil's cylinder (x along the pencil)
            assert np.percentile(np.linalg.norm(p[:, 1:], axis=1), q) < spec.radius + 2 * MM
        assert tip[:, 0].min() > half - spec.tip_length - 2 * MM and tip[:, 0].max() < half + 2 * MM
        assert eraser[:, 0].max() < -half + 0.012 + 2 * MM
        assert np.percentile(body[:, 0], 1) > -half - 2 * MM
        assert np.percentile(body[:, 0], q) < half - spec.tip_length + 2 * MM
        # the tip's end, projected into a camera that sees the tip, lands on tip pixels
        tip_end = entity_pose(task.pencil) @ np.array([half - 0.002, 0, 0, 1.0])
        best = np.inf
        for f, lab in zip(frames, labels):
            pc = np.linalg.inv(f.T_world_camera) @ tip_end
            uv = (f.K @ (pc[:3] / pc[2]))[:2]
            vs, us = np.nonzero(lab == table.id("pencil_tip"))
            if len(us):
                best = min(best, float(np.hypot(us + 0.5 - uv[0], vs + 0.5 - uv[1]).min()))
        assert best < 3.0, f"nearest tip pixel {best:.1f} px from the projected tip"
        s = task.instance.sharpener
        hole, sbody = part("sharpener_hole", task.sharpener), part("sharpener_body", task.sharpener)
        assert np.abs(hole[:, :2]).max() < s.hole_half + FUNNEL_M + 2 * MM
        assert np.percentile(np.abs(sbody[:, :2]).max(axis=1), 1) > s.hole_half - 2 * MM
        assert np.percentile(sbody[:, 2], q) < s.height + 2 * MM
    else:
        m, tree = task.instance.mug, task.instance.tree
        handle, mbody = part("mug_handle", task.mug), part("mug_body", task.mug)
        assert np.percentile(handle[:, 0], 1) > m.radius - 3 * MM  # the handle is on +x
        assert np.percentile(np.abs(handle[:, 1]), q) < m.handle_thickness / 2 + 2 * MM
        assert np.percentile(np.linalg.norm(mbody[:, :2], axis=1), q) < m.radius + 2 * MM
        branch = part("tree_branch", task.tree)
        a, b = tree.branch_segment()
        s = np.clip((branch - a) @ (b - a) / np.dot(b - a, b - a), 0, 1)
        dist = np.linalg.norm(branch - (a + s[:, None] * (b - a)), axis=1)
        assert np.percentile(dist, q) < tree.branch_radius + 3 * MM
        pole = part("tree_pole", task.tree)
        assert np.percentile(np.linalg.norm(pole[:, :2], axis=1), q) < tree.pole_radius + 2 * MM
        assert np.percentile(part("tree_base", task.tree)[:, 2], q) < 0.012 + 2 * MM


def test_reference_pixels_lie_deep_inside_their_part(labelled) -> None:
    """The earlier rule (one pick per camera): in every camera that sees a channel's part,
    a pixel on that part with depth, away from its border (right by construction)."""
    from gendp_sim.labels import reference_pixels

    env, obs, labels = labelled
    table = env.part_table()
    channels = env.task.reference_channels
    assert channels and all(table.ids_of(p) for p in channels.values())
    picks = reference_pixels(table, labels, [c.depth for c in obs.cameras], channels)
    assert set(picks) == set(channels)
    for name, cams in picks.items():
        ids = table.ids_of(channels[name])
        for i, uvs in cams.items():
            assert len(uvs) == 1
            (u, v), lab, depth = uvs[0], labels[i], obs.cameras[i].depth
            assert lab[int(v), int(u)] in ids and depth[int(v), int(u)] > 0
        # in the camera that sees the part best, away from its border (a thin handle can
        # be 2 px wide in another view)
        best = max(cams, key=lambda i: np.isin(labels[i], ids).sum())
        u, v = (int(x) for x in cams[best][0])
        patch = labels[best][max(0, v - 1) : v + 2, max(0, u - 1) : u + 2]
        assert np.isin(patch, ids).all(), (name, best, patch)
    with pytest.raises(ValueError, match="seen in no camera"):
        blank = [np.zeros_like(lab) for lab in labels]
        reference_pixels(table, blank, [c.depth for c in obs.cameras], channels)


def test_reference_pixels_spread_over_the_part(labelled) -> None:
    """The demo's rule: up to ``per_camera`` distinct pixels per camera, every one on the
    channel's part with depth, the deepest first, and spread over the part (not one
    spot): they span most of the part's extent in the camera that sees it best."""
    import cv2
    from gendp_sim.labels import reference_pixels

    env, obs, labels = labelled
    table = env.part_table()
    channels = env.task.reference_channels
    depths = [c.depth for c in obs.cameras]
    one = reference_pixels(table, labels, depths, channels)
    many = reference_pixels(table, labels, depths, channels, per_camera=32)
    assert set(many) == set(channels)
    for name, cams in many.items():
        ids = table.ids_of(channels[name])
        assert set(cams) == set(one[name])
        for i, uvs in cams.items():
            assert uvs[0] == one[name][i][0]
            assert 1 <= len(uvs) <= 32 and len(set(uvs)) == len(uvs)
            for u, v in uvs:
                assert labels[i][int(v), int(u)] in ids and depths[i][int(v), int(u)] > 0
        best = max(cams, key=lambda i: np.isin(labels[i], ids).sum())
        mask = np.isin(labels[best], ids).astype(np.uint8)
        core = cv2.erode(mask, np.ones((3, 3), np.uint8))  # the pixels off the border
        if core.sum() < 64:
            continue  # a part 2-3 px wide here (the mug handle): few pixels off its border
        ys, xs = np.nonzero(mask)
        got = np.array(cams[best])
        assert len(got) == 32
        assert np.ptp(got[:, 0]) + np.ptp(got[:, 1]) > 0.5 * (np.ptp(xs) + np.ptp(ys))
        assert core[got[:, 1].astype(int), got[:, 0].astype(int)].all()


def test_oracle_images_make_the_rgb_channels_the_true_part_labels(labelled) -> None:
    """The ablation's privileged row: an oracle SimEnv sends coded part labels as colour;
    through the rgb backbone and references taken on them, each channel is 1 on its
    part's pixels and 0 everywhere else (checked against the simulator's own labels)."""
    import torch
    from gendp_server.fields.backbones import RgbBackbone
    from gendp_server.fields.semantic import semantic_fields
    from gendp_sim.labels import ORACLE_BACKGROUND, ORACLE_COLORS, oracle_image, oracle_lut

    env = labelled[0]
    table = env.part_table()
    channels = env.task.reference_channels
    lut = oracle_lut(table, channels)
    oracle = SimEnv(env.task.name, W, H, oracle_images=True)
    oracle.reset(seed=env.seed, split=env.split)
    obs = oracle.observe()
    _, labels = oracle.observe_labelled()  # the simulator's labels of the same scene
    assert all(np.array_equal(c.color, lut[lab]) for c, lab in zip(obs.cameras, labels))
    feats = RgbBackbone().extract(torch.from_numpy(np.stack([c.color for c in obs.cameras])))
    refs = torch.tensor(ORACLE_COLORS[: len(channels)], dtype=torch.float32) / 255.0
    refs = refs - RgbBackbone.centre
    sim = semantic_fields(feats.permute(0, 2, 3, 1).reshape(1, -1, 3), refs)[0]  # (N, M)
    lab = np.stack(labels).reshape(-1)
    parts = [i for p in channels.values() for i in table.ids_of(p)]
    for k, part in enumerate(channels.values()):
        on = np.isin(lab, table.ids_of(part))
        assert on.any()
        np.testing.assert_allclose(sim[on, k].numpy(), 1.0, atol=1e-5)
        assert float(sim[~on, k].max()) <= 1e-6
    colors = np.stack([c.color for c in obs.cameras]).reshape(-1, 3)
    assert (colors[~np.isin(lab, parts)] == ORACLE_BACKGROUND).all()
    assert oracle_image(labels[0], lut).shape == (H, W, 3)
