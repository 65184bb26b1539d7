"""Training data from an episode store: fields per frame (cached) + actions + provenance."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from gendp_server.training.config import TrainConfig
from gendp_server.training.dataset import EpisodeArrays
from gendp_server.training.field_cache import (
    EpisodeSource,
    cached_episode_fields,
    episode_fingerprint,
)
from gendp_server.training.trainer import TrainData, resolve_device


def default_cache_dir(dataset: str | os.PathLike[str]) -> Path:
    """``<dataset>.field_cache`` next to the store (never inside it)."""
    p = Path(dataset).resolve()
    return p.with_name(p.name + ".field_cache")


def _median_interval_s(times_ns: np.ndarray) -> float | None:
    if len(times_ns) < 2:
        return None
    d = np.diff(np.asarray(times_ns, dtype=np.int64))
    d = d[d > 0]
    return float(np.median(d)) * 1e-9 if len(d) else None


def _episode_dt(meta: dict, interval_s: float | None) -> float | None:
    """Seconds between recorded steps: the store's ``dt`` (``gendp-sim collect``), else
    ``1 / record_hz`` (``gendp-robot record``), else the median interval between capture
    times. The last is the camera period when cameras run slower (or, under jitter,
    faster) than the recorder, so it is only the fallback."""
    if meta.get("dt"):
        return float(meta["dt"])
    if meta.get("record_hz"):
        return 1.0 / float(meta["record_hz"])
    return interval_s


def fields_config_for(cfg: TrainConfig) -> Any:
    """`FieldsConfig` of the run: ``cfg.fields`` with K defaulting to the policy preset's."""
    from gendp_server.fields.config import FieldsConfig
    from gendp_server.policy.config import preset_config

    d = dict(cfg.fields)
    d.setdefault(
        "num_points", int(cfg.policy.get("num_points", preset_config(cfg.preset).num_points))
    )
    return FieldsConfig.model_validate(d)


def load_store_data(
    store: EpisodeSource,
    cfg: TrainConfig,
    cache_dir: str | os.PathLike[str],
    pipeline: Any = None,
    progress: bool = True,
) -> tuple[TrainData, dict[str, int]]:
    """Everything `train` needs from ``store``; fields come from (or go into) the cache.

    ``pipeline`` defaults to ``FieldsPipeline(fields_config_for(cfg), references)``.
    Returns (data, cache statistics {"hits", "computed"}).
    """
    infos = list(store.episodes())
    if not infos:
        raise ValueError("dataset: the store has no finished episodes")
    if pipeline is None:
        from gendp_server.fields import FieldsPipeline, ReferenceDescriptors

        refs = ReferenceDescriptors.load(cfg.references) if cfg.references else None
        device = resolve_device(cfg.device)
        pipeline = FieldsPipeline(fields_config_for(cfg), refs, device=device)
    points, cache, stats = cached_episode_fields(
        store, pipeline, cache_dir, infos, batch_size=cfg.fields_batch_size, progress=progress
    )
    episodes = []
    fingerprints = []
    for info, pts in zip(infos, points):
        actions = np.asarray(store.actions(info.index), dtype=np.float32)  # type: ignore[attr-defined]
        if actions.shape[0] != pts.shape[0]:
            raise ValueError(
                f"dataset: episode {info.index} has {pts.shape[0]} frames but "
                f"{actions.shape[0]} actions"
            )
        episodes.append(EpisodeArrays(pts, actions))
        fingerprints.append(
            episode_fingerprint(info.length, store.capture_times(info.index), dict(info.meta))
        )
    first = store.read_observation(infos[0].index, 0)
    space = (
        cfg.policy.get("action_space")
        or dict(infos[0].meta).get("action_space")
        or first.demo_action_space
    )
    if space is None:
        raise ValueError(
            "action_space: not in the episode metadata nor in the observations; "
            "set policy.action_space in the config"
        )
    interval = _median_interval_s(store.capture_times(infos[0].index))
    step_s = _episode_dt(dict(infos[0].meta), interval)
    dataset_hash = hashlib.sha256(
        json.dumps({"episodes": fingerprints, "fields": cache.key}).encode()
    ).hexdigest()[:16]
    data = TrainData(
        episodes=episodes,
        action_space=str(space),
        cameras=[c.name for c in first.cameras],
        image_size=first.cameras[0].image_size,
        fields=pipeline.config.model_dump(mode="json"),
        references=pipeline.references,
        dataset_hash=dataset_hash,
        dt=step_s,
        # the history frames are consecutive stored steps: one step apart
        obs_interval_s=step_s,
    )
    return data, stats
