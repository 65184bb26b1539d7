"""Demonstration collection: scripted experts -> the episode store, in parallel processes.

Each worker process owns a :class:`SimEnv` and writes its takes straight into the
shared store (``EpisodeStore`` claims episode numbers atomically and never reuses
them). The parent hands out seeds ``seed_start, seed_start + 1, ...`` one take at a
time until the store holds ``episodes`` kept demonstrations (successful ones, or every
finished one with ``keep_failures``), so a failed take costs one more seed, never the
run:

- the expert fails the task: the take is discarded (its tombstone keeps the seed);
- a take raises: it is discarded with the error, logged with its seed, and the worker
  goes on;
- a worker process dies (segfault, OOM kill): its take stays ``recording`` in the
  store, the seed is logged, and a new worker replaces it.

``resume`` continues a collection into an existing store: seeds that already have a
finished or discarded take are skipped, kept episodes count toward ``episodes``.
Frame t pairs the observation at control step t with the expert's action from it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_lib
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from gendp_protocols.episodes import EpisodeStore
from tqdm import tqdm

from gendp_sim.cameras import camera_specs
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
    labels: bool = False
    """Also store each camera's part-label image (``cameras/<name>/labels``)."""
    cameras: int | None = None
    """The first N cameras of the default rig (None: all)."""
    faults: dict[int, str] = field(default_factory=dict)
    """Fault injection for tests: seed -> ``"raise"`` (the take raises) or ``"exit"``
    (the worker process dies mid-take)."""


@dataclass(frozen=True)
class EpisodeResult:
    """One take. ``status``: ``kept`` (finished in the store), ``failed`` (the expert
    did not do the task; discarded), ``error`` (the take raised; discarded),
    ``crashed`` (its worker died; left ``recording``)."""

    seed: int
    success: bool
    length: int
    store_index: int | None
    status: str = "kept"
    error: str = ""


def run_expert_episode(
    env: SimEnv,
    seed: int,
    split: str,
    writer: Any | None = None,
    action_space: str = "ee_pose",
    record_every: int = 1,
    labels: bool = False,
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
            if labels:
                obs, images = env.observe_labelled(recorded, action_space)
                writer.append(obs, recorded.astype(np.float32), images)
            else:
                obs = env.observe(demo_action=recorded, demo_action_space=action_space)
                writer.append(obs, recorded.astype(np.float32))
            frames += 1
        env.step(action, "ee_pose")
    return env.task.judge_end_state(), frames


class CollectionShort(RuntimeError):
    """Collection stopped before the store held the requested number of episodes."""


def _take(env: SimEnv, store: EpisodeStore, cfg: CollectConfig, seed: int) -> EpisodeResult:
    begin = {
        "source": "sim", "action_space": cfg.action_space, "task": cfg.task,
        "split": cfg.split, "seed": seed,
    }  # fmt: skip
    writer = store.begin_episode(begin)
    frames = 0
    try:
        fault = cfg.faults.get(seed)
        if fault == "exit":
            env.reset(seed, cfg.split)
            os._exit(17)  # a worker dying mid-take, as a segfault or an OOM kill would
        if fault == "raise":
            raise RuntimeError(f"injected fault at seed {seed}")
        ok, frames = run_expert_episode(
            env, seed, cfg.split, writer, cfg.action_space, cfg.record_every, cfg.labels
        )
    except Exception as e:
        reason = f"{type(e).__name__}: {e}"
        writer.discard(reason + "\n" + traceback.format_exc(limit=8))
        return EpisodeResult(seed, False, frames, None, "error", reason)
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
        return EpisodeResult(seed, ok, frames, index, "kept")
    writer.discard("the expert did not do the task (strict end-state check)")
    return EpisodeResult(seed, False, frames, None, "failed")


def _worker(cfg: CollectConfig, wid: int, seeds: Any, results: Any) -> None:
    """Take seeds from ``seeds`` until a ``None``; report ``("start", wid, seed)`` before
    each take and ``("done", wid, EpisodeResult)`` after it."""
    env = SimEnv(cfg.task, cfg.width, cfg.height, render=True, cameras=camera_specs(cfg.cameras))
    store = EpisodeStore(cfg.out, color_codec=cfg.color_codec)
    while (seed := seeds.get()) is not None:
        results.put(("start", wid, seed))
        results.put(("done", wid, _take(env, store, cfg, seed)))


def _already_tried(store: EpisodeStore, cfg: CollectConfig) -> tuple[set[int], int]:
    """Seeds of this task and split with a finished or discarded take, and how many
    kept episodes the store holds for them."""
    tried, kept = set(), 0
    for r in store.records():
        if r.meta.get("task") != cfg.task or r.meta.get("split", cfg.split) != cfg.split:
            continue
        if "seed" not in r.meta or r.status not in ("finished", "discarded"):
            continue
        tried.add(int(r.meta["seed"]))
        if r.status == "finished":
            info = store.info(r.index)
            kept += bool(info.success) or cfg.keep_failures
    return tried, kept


def _log(bar: Any, message: str) -> None:
    bar.write(f"[collect] {message}", file=sys.stderr)


def collect(
    cfg: CollectConfig,
    episodes: int,
    workers: int = 1,
    seed_start: int = 0,
    resume: bool = False,
    max_attempts: int | None = None,
) -> list[EpisodeResult]:
    """Collect until the store holds ``episodes`` kept demonstrations of ``cfg.task``.

    Seeds run from ``seed_start`` upward; at most ``max_attempts`` takes (default
    ``2 * episodes + 10``) are tried in this call. Returns this call's takes, by seed.
    Raises :class:`CollectionShort` when the attempts run out first, and
    ``FileExistsError`` when the store already holds episodes and ``resume`` is off.
    """
    Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
    store = EpisodeStore(cfg.out, color_codec=cfg.color_codec)  # created before the workers
    tried, kept = _already_tried(store, cfg)
    claimed = len(store.records())
    if claimed and not resume:
        raise FileExistsError(
            f"{cfg.out} already holds {claimed} takes ({kept} kept for "
            f"{cfg.task}); pass resume (--resume) to continue it to {episodes}, or a new --out"
        )
    max_attempts = 2 * episodes + 10 if max_attempts is None else max_attempts
    seeds = (s for s in range(seed_start, seed_start + 1_000_000) if s not in tried)
    ctx = mp.get_context("spawn")
    seed_q, result_q = ctx.Queue(), ctx.Queue()
    procs: dict[int, Any] = {}
    running: dict[int, int | None] = {}  # worker id -> seed of its take in progress
    next_wid = 0

    def spawn() -> None:
        nonlocal next_wid
        if next_wid >= 2 * workers + max_attempts:
            raise RuntimeError(
                f"collect {cfg.task}: {next_wid} worker processes started and the workers "
                "keep dying (see their output above)"
            )
        p = ctx.Process(target=_worker, args=(cfg, next_wid, seed_q, result_q), daemon=True)
        p.start()
        procs[next_wid], running[next_wid] = p, None
        next_wid += 1

    results: list[EpisodeResult] = []
    attempts = in_flight = 0
    workers = max(1, min(workers, max(episodes - kept, 1)))
    for _ in range(workers if kept < episodes else 0):
        spawn()
    bar = tqdm(total=episodes, initial=min(kept, episodes), desc=f"collect {cfg.task}", unit="ep")
    try:
        while True:
            while kept + in_flight < episodes and attempts < max_attempts:
                seed_q.put(next(seeds))
                attempts += 1
                in_flight += 1
            if in_flight == 0:
                break
            try:
                kind, wid, payload = result_q.get(timeout=1.0)
            except queue_lib.Empty:
                for wid, p in list(procs.items()):
                    if p.is_alive():
                        continue
                    seed = running.pop(wid, None)
                    del procs[wid]
                    if seed is not None:
                        in_flight -= 1
                        r = EpisodeResult(seed, False, 0, None, "crashed", f"exit {p.exitcode}")
                        results.append(r)
                        _log(bar, f"worker {wid} died (exit {p.exitcode}) at seed {seed}; "
                             "its take stays 'recording'; starting a new worker")  # fmt: skip
                    spawn()
                continue
            if kind == "start":
                running[wid] = payload
                continue
            running[wid] = None
            in_flight -= 1
            r: EpisodeResult = payload
            results.append(r)
            if r.status == "kept":
                kept += 1
                bar.update(1)
            else:
                why = r.error or "the expert failed the task"
                _log(bar, f"seed {r.seed}: {r.status} ({why}); discarded, going on")
            lost = sum(x.status != "kept" for x in results)
            bar.set_postfix(takes=len(results), lost=lost)
    finally:
        bar.close()
        for _ in procs:
            seed_q.put(None)
        for p in procs.values():
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
        for q in (seed_q, result_q):
            q.close()
            q.join_thread()
    if kept < episodes:
        raise CollectionShort(
            f"{cfg.out}: {kept} of {episodes} {cfg.task} episodes after {attempts} takes "
            f"(max_attempts {max_attempts}); failed seeds: "
            f"{[r.seed for r in results if r.status != 'kept']}"
        )
    return sorted(results, key=lambda r: r.seed)
