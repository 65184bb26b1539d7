"""Demonstration collection: scripted experts -> the episode store, in parallel processes.

Each worker process owns a :class:`SimEnv` and writes its episodes straight into the
shared store (``EpisodeStore`` claims episode directories atomically). Episode ``i``
uses seed ``seed_start + i``; a failed expert run is discarded and reported, so the
store holds successful demonstrations only (``keep_failures`` keeps them, marked).
Frame t pairs the observation at control step t with the expert's action from it.
"""

from __future__ import annotations

import multiprocessing as mp
import queue as queue_lib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gendp_protocols.episodes import EpisodeStore
from tqdm import tqdm

from gendp_sim.env import SimEnv
from gendp_sim.scene import CONTROL_DT


@dataclass(frozen=True)
class CollectConfig:
    task: str
    out: str
    split: str = "train"
    width: int = 640
    height: int = 480
    action_space: str = "ee_pose"
    record_every: int = 1
    keep_failures: bool = False
    color_codec: str = "jpeg"


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success: bool
    length: int
    store_index: int | None


def run_expert_episode(
    env: SimEnv,
    seed: int,
    split: str,
    writer: Any | None = None,
    action_space: str = "ee_pose",
    record_every: int = 1,
) -> tuple[bool, int]:
    """Run the task's expert on one seed, appending frames to ``writer`` if given.

    Returns (strict success of the settled end state, frames recorded). The expert's ee-pose action is executed; the
    recorded action is that ee pose or, for ``joint_pos``, the joint target it resolves
    to (6 joints + gripper per arm).
    """
    env.reset(seed, split)
    expert = env.task.expert()
    frames = 0
    for t in range(env.task.max_steps):
        try:
            action = next(expert)
        except StopIteration:
            break
        if writer is not None and t % record_every == 0:
            recorded = env.joint_action_for(action) if action_space == "joint_pos" else action
            obs = env.observe(demo_action=recorded, demo_action_space=action_space)
            writer.append(obs, recorded.astype(np.float32))
            frames += 1
        env.step(action, "ee_pose")
    return env.task.judge_end_state(), frames


_progress: Any = None
"""The worker processes' queue of finished-episode flags (set by the pool initializer)."""


def _init_worker(queue: Any) -> None:
    global _progress
    _progress = queue


def _worker(args: tuple[CollectConfig, list[int]]) -> list[EpisodeResult]:
    cfg, seeds = args
    env = SimEnv(cfg.task, cfg.width, cfg.height, render=True)
    store = EpisodeStore(cfg.out, color_codec=cfg.color_codec)
    results = []
    for seed in seeds:
        writer = store.begin_episode({"source": "sim", "action_space": cfg.action_space})
        ok, frames = run_expert_episode(
            env, seed, cfg.split, writer, cfg.action_space, cfg.record_every
        )
        index = None
        if ok or cfg.keep_failures:
            meta = {
                **env.meta(),
                "source": "sim",
                "expert": "scripted",
                "action_space": cfg.action_space,
                "dt": CONTROL_DT * cfg.record_every,
                "image_size": [cfg.height, cfg.width],
            }
            index = writer.finish(success=ok, meta=meta).index
        else:
            writer.discard()
        results.append(EpisodeResult(seed, ok, frames, index))
        _progress.put(ok)
    return results


def collect(
    cfg: CollectConfig, episodes: int, workers: int = 1, seed_start: int = 0
) -> list[EpisodeResult]:
    """Run ``episodes`` expert episodes (seeds seed_start..) over ``workers`` processes."""
    Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
    EpisodeStore(cfg.out, color_codec=cfg.color_codec)  # create it once, before the workers
    seeds = list(range(seed_start, seed_start + episodes))
    workers = max(1, min(workers, episodes))
    shards = [seeds[i::workers] for i in range(workers)]
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    results: list[EpisodeResult] = []
    with ctx.Pool(workers, initializer=_init_worker, initargs=(queue,)) as pool:
        pending = pool.map_async(_worker, [(cfg, s) for s in shards])
        ok = 0
        with tqdm(total=episodes, desc=f"collect {cfg.task}", unit="ep") as bar:
            while bar.n < episodes:
                try:
                    ok += bool(queue.get(timeout=1.0))
                except queue_lib.Empty:
                    if pending.ready():
                        pending.get()  # re-raises a worker's exception
                        break
                    continue
                bar.update(1)
                bar.set_postfix(success=f"{ok}/{bar.n}")
        for part in pending.get():
            results.extend(part)
    queue.close()
    queue.join_thread()
    return sorted(results, key=lambda r: r.seed)
