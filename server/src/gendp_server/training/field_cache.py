"""Per-frame semantic fields of an episode store, computed once and cached on disk.

The cache directory is named by a key that hashes everything the cached numbers
depend on: the resolved `FieldsConfig` with the backbone weights hash, the reference
descriptors and the fields code version (all via `FieldsPipeline.cache_key()`), plus
this module's policy-input layout version. Each episode is one safetensors shard
``points`` (T, K, 3+M) float32 whose name carries a fingerprint of the episode (length,
capture times, metadata), so a re-recorded episode is recomputed too. A changed setting
therefore never reuses a stale cache: it simply looks in another directory.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file
from tqdm.auto import tqdm

POLICY_INPUT_VERSION = "1"
"""Bump when the layout of the cached policy input ``[xyz, sim_1..sim_M]`` changes."""


class EpisodeSource(Protocol):
    """What the cache needs from `gendp_protocols.episodes.EpisodeStore`."""

    def episodes(self) -> list[Any]: ...
    def read_observation(self, index: int, t: int) -> Any: ...
    def capture_times(self, index: int) -> np.ndarray: ...


def field_cache_key(fields_key: str) -> str:
    """The cache key from ``FieldsPipeline.cache_key()`` and the policy-input version."""
    blob = json.dumps({"fields": fields_key, "policy_input": POLICY_INPUT_VERSION})
    return hashlib.sha256(blob.encode()).hexdigest()


def episode_fingerprint(length: int, capture_times: np.ndarray, meta: dict[str, Any]) -> str:
    h = hashlib.sha256()
    h.update(str(int(length)).encode())
    h.update(np.ascontiguousarray(capture_times, dtype=np.int64).tobytes())
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


class FieldCache:
    """``root/<key[:24]>/episode_<index>_<fingerprint>.safetensors`` + ``manifest.json``."""

    def __init__(self, root: str | os.PathLike[str], key: str, describe: dict[str, Any]) -> None:
        self.key = key
        self.dir = Path(root) / key[:24]
        self.dir.mkdir(parents=True, exist_ok=True)
        manifest = self.dir / "manifest.json"
        if not manifest.exists():
            manifest.write_text(json.dumps({"key": key, **describe}, indent=2, default=str))

    def shard(self, index: int, fingerprint: str) -> Path:
        return self.dir / f"episode_{index:05d}_{fingerprint}.safetensors"

    def load(self, index: int, fingerprint: str) -> np.ndarray | None:
        """Cached ``(T, K, 3+M)`` or None (absent or unreadable: it is recomputed)."""
        p = self.shard(index, fingerprint)
        if not p.is_file():
            return None
        try:
            return load_file(str(p))["points"]
        except (SafetensorError, OSError, KeyError):
            return None

    def save(self, index: int, fingerprint: str, points: np.ndarray) -> None:
        p = self.shard(index, fingerprint)
        tmp = p.with_name(p.name + ".tmp")
        save_file({"points": np.ascontiguousarray(points, dtype=np.float32)}, str(tmp))
        os.replace(tmp, p)


def compute_episode_fields(
    store: EpisodeSource, index: int, length: int, pipeline: Any, batch_size: int
) -> np.ndarray:
    """``(T, K, 3+M)`` policy inputs of every frame of one episode."""
    frames = []
    for t0 in range(0, length, batch_size):
        obs = [store.read_observation(index, t) for t in range(t0, min(length, t0 + batch_size))]
        frames += [pipeline.policy_input(o) for o in pipeline.compute(obs)]
    return np.stack(frames).astype(np.float32)


def cached_episode_fields(
    store: EpisodeSource,
    pipeline: Any,
    cache_root: str | os.PathLike[str],
    episodes: list[Any] | None = None,
    batch_size: int = 8,
    progress: bool = True,
) -> tuple[list[np.ndarray], FieldCache, dict[str, int]]:
    """Policy inputs per episode, from the cache or computed (and cached) now.

    Returns (arrays in episode order, the cache, {"hits": n, "computed": n}).
    """
    key = field_cache_key(pipeline.cache_key())
    cache = FieldCache(
        cache_root,
        key,
        {
            "fields_config": pipeline.config.model_dump(mode="json"),
            "references": list(getattr(pipeline, "channels", [])),
            "policy_input_version": POLICY_INPUT_VERSION,
        },
    )
    infos = store.episodes() if episodes is None else episodes
    out: list[np.ndarray] = []
    stats = {"hits": 0, "computed": 0}
    total = sum(int(i.length) for i in infos)
    bar = tqdm(total=total, desc="fields", unit="frame", disable=not progress)
    for info in infos:
        fp = episode_fingerprint(info.length, store.capture_times(info.index), dict(info.meta))
        arr = cache.load(info.index, fp)
        if arr is None or arr.shape[0] != info.length:
            with torch.inference_mode():
                arr = compute_episode_fields(store, info.index, info.length, pipeline, batch_size)
            cache.save(info.index, fp, arr)
            stats["computed"] += 1
        else:
            stats["hits"] += 1
        out.append(arr)
        bar.update(int(info.length))
    bar.close()
    return out, cache, stats
