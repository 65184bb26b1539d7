"""Labelled training frames for dense descriptors: colour, depth and part labels to npz.

    gendp-sim labelled-frames --task insert_pencil --split train --episodes 8 \\
        --width 320 --height 240 --out frames.npz

For each episode seed of the split the scene is rendered at the given expert steps (the
scripted expert drives it between them), every camera giving one image. The npz holds
``color`` (N, H, W, 3) uint8, ``depth`` (N, H, W) uint16 mm, ``labels`` (N, H, W) uint8
(ids: :func:`gendp_sim.labels.part_table`), per image ``seed``, ``step``, ``camera``
and ``instance`` (the instance seed), and ``part_names``, ``task``, ``split``. It is what
``gendp-fields train-backbone --frames`` reads: the server never imports the sim, and the
labels never travel to a policy server.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from gendp_sim.tasks.base import split_name


def labelled_expert_frames(env, seed: int, split: str, steps: list[int]) -> Iterator:
    """(step, observation, label images) at each of ``steps`` of the expert's episode
    (an expert that ends early gives its last state for the later steps)."""
    env.reset(seed=seed, split=split)
    expert = env.task.expert()
    step = 0
    for target in sorted(steps):
        while step < target:
            action = next(expert, None)
            if action is None:
                break
            env.step(action)
            step += 1
        obs, labels = env.observe_labelled()
        yield step, obs, labels


def render_labelled_frames(
    task: str,
    split: str,
    seeds: list[int],
    steps: list[int],
    width: int,
    height: int,
) -> dict[str, np.ndarray]:
    """The arrays of the npz (see the module docstring)."""
    from gendp_sim.env import SimEnv

    split = split_name(split)
    env = SimEnv(task, width, height)
    cols: dict[str, list] = {k: [] for k in ("color", "depth", "labels", "seed", "step")}
    cols.update(camera=[], instance=[])
    for seed in seeds:
        instance_seed = env.task.instance_for_episode(split, seed)[0]
        for step, obs, labels in labelled_expert_frames(env, seed, split, steps):
            for cam, lab in zip(obs.cameras, labels):
                cols["color"].append(cam.color)
                cols["depth"].append(np.asarray(cam.depth, dtype=np.uint16))
                cols["labels"].append(lab)
                cols["seed"].append(seed)
                cols["step"].append(step)
                cols["camera"].append(cam.name)
                cols["instance"].append(instance_seed)
    table = env.part_table()
    return {
        "color": np.stack(cols["color"]).astype(np.uint8),
        "depth": np.stack(cols["depth"]),
        "labels": np.stack(cols["labels"]).astype(np.uint8),
        "seed": np.asarray(cols["seed"], dtype=np.int64),
        "step": np.asarray(cols["step"], dtype=np.int64),
        "instance": np.asarray(cols["instance"], dtype=np.int64),
        "camera": np.asarray(cols["camera"]),
        "part_names": np.asarray(table.names),
        "task": np.asarray(task),
        "split": np.asarray(split),
    }


def write_labelled_frames(out: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    return out
