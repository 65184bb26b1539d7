"""The episode store: demonstrations from sim and from the real robot in one zarr 3 format.

Layout (``store.zarr/`` is a zarr 3 group on the local file system)::

    zarr.json                          attrs: format="gendp-episodes", format_version=1
    episode_000000/                    one group per episode, numbered in creation order
        zarr.json                      attrs: status, meta, success, length, robot_id, ...
        capture_time_ns  (T,)          int64, Observation.capture_time_ns
        seq              (T,)          int64, Observation.seq
        actions          (T, D)        float32 (absent when the episode has no actions)
        proprio/joint_pos (T, J)       float64 (ee_pose (T, A, 4, 4), gripper (T, A),
                                        T_world_base (T, A, 4, 4) when recorded)
        cameras/<name>/color  (T, H, W, 3) uint8, one chunk per frame, JPEG or zstd
        cameras/<name>/depth  (T, H, W)    uint16 mm or float32 m, one chunk per frame,
                                           lossless (blosc zstd, bit-shuffled)
        cameras/<name>/K      (T, 3, 3)    float64
        cameras/<name>/T_world_camera (T, 4, 4) float64
        cameras/<name>/capture_time_ns (T,) int64
        cameras/<name>/labels (T, H, W)   uint8, optional: per-pixel part labels from the
                                           simulator (training data for a descriptor
                                           network; never an Observation field)

Claims: ``begin_episode`` claims the next number with one ``os.mkdir`` (atomic on a
local file system and on NFS, so it holds across processes and hosts sharing the
store), then writes the group's ``zarr.json`` into the folder it now owns with one
atomic file replace; no zarr call ever deletes or re-creates a claimed folder. Numbers
are never reused: a discarded take keeps its folder as a tombstone (``status:
"discarded"``, its begin ``meta`` and the reason; the arrays are removed), so nothing
that could still write to an index ever shares it with a later take. The claim names
its writer (``writer``: host, pid, a random token) and ``finish`` refuses to mark an
episode whose ``zarr.json`` names another writer.

Crash safety: ``begin_episode`` writes ``status: "recording"`` before any frame;
``finish`` first writes every array, then replaces the group's ``zarr.json`` with
``status: "finished"`` in one atomic file replace (zarr's LocalStore writes to a
temporary file and renames it). Readers list only finished episodes, so a process
killed mid-episode leaves a ``recording`` group that ``unfinished()`` reports and every
finished one intact; the next writer simply takes the next number.

Images are written one frame at a time (memory stays flat over long demos); the small
per-frame arrays are buffered and written every ``flush_every`` frames and at finish.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import secrets
import shutil
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.abc.codec import ArrayBytesCodec
from zarr.codecs import BloscCodec, BloscShuffle, BytesCodec, ZstdCodec
from zarr.core.buffer import Buffer, NDBuffer
from zarr.core.sync import sync

from gendp_protocols.messages import CameraFrame, Observation, Proprio

FORMAT = "gendp-episodes"
FORMAT_VERSION = 1
STATUS_RECORDING = "recording"
STATUS_FINISHED = "finished"
STATUS_ABORTED = "aborted"
STATUS_DISCARDED = "discarded"
STATUS_EMPTY = "empty"  # a claimed folder whose zarr.json was never written (killed at once)
_EPISODE_RE = re.compile(r"^episode_(\d{6,})$")
_PROPRIO_FIELDS = ("joint_pos", "ee_pose", "gripper", "T_world_base")


class JpegCodec(ArrayBytesCodec):
    """zarr 3 array->bytes codec: each (1, H, W, 3) uint8 chunk as one JPEG (lossy)."""

    is_fixed_size = False

    def __init__(self, *, quality: int = 90) -> None:
        if not 1 <= int(quality) <= 100:
            raise ValueError(f"JPEG quality {quality} must be in 1..100")
        object.__setattr__(self, "quality", int(quality))

    quality: int

    def __eq__(self, other: object) -> bool:
        return isinstance(other, JpegCodec) and other.quality == self.quality

    def __hash__(self) -> int:
        return hash(("gendp_jpeg", self.quality))

    def __repr__(self) -> str:
        return f"JpegCodec(quality={self.quality})"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JpegCodec:
        return cls(**(data.get("configuration") or {}))

    def to_dict(self) -> dict[str, Any]:
        return {"name": "gendp_jpeg", "configuration": {"quality": self.quality}}

    def validate(self, *, shape: Any, dtype: Any, chunk_grid: Any) -> None:
        chunks = getattr(chunk_grid, "chunk_shape", None)
        if dtype.to_native_dtype() != np.uint8 or len(shape) != 4 or shape[-1] != 3:
            raise ValueError(f"gendp_jpeg needs a uint8 (T, H, W, 3) array, got {dtype} {shape}")
        if chunks is not None and (chunks[0] != 1 or tuple(chunks[1:]) != tuple(shape[1:])):
            raise ValueError(f"gendp_jpeg needs chunks of one whole frame, got {chunks}")

    def _decode_sync(self, chunk_bytes: Buffer, chunk_spec: Any) -> NDBuffer:
        import simplejpeg

        img = simplejpeg.decode_jpeg(chunk_bytes.to_bytes(), colorspace="RGB")
        return chunk_spec.prototype.nd_buffer.from_ndarray_like(img.reshape(chunk_spec.shape))

    def _encode_sync(self, chunk_array: NDBuffer, chunk_spec: Any) -> Buffer:
        import simplejpeg

        a = np.ascontiguousarray(chunk_array.as_numpy_array().reshape(chunk_spec.shape[1:]))
        data = simplejpeg.encode_jpeg(a, quality=self.quality, colorspace="RGB")
        return chunk_spec.prototype.buffer.from_bytes(data)

    # simplejpeg releases the GIL: run in threads so cameras encode/decode in parallel.
    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: Any) -> NDBuffer:
        return await asyncio.to_thread(self._decode_sync, chunk_bytes, chunk_spec)

    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec: Any) -> Buffer | None:
        return await asyncio.to_thread(self._encode_sync, chunk_array, chunk_spec)

    def compute_encoded_size(self, input_byte_length: int, _chunk_spec: Any) -> int:
        raise NotImplementedError("JPEG size is data dependent")


zarr.registry.register_codec("gendp_jpeg", JpegCodec)


def _gather(coroutines: list[Any]) -> list[Any]:
    """Run zarr reads/writes of several arrays concurrently (one frame of every camera)."""

    async def run() -> list[Any]:
        return list(await asyncio.gather(*coroutines))

    return sync(run())


@dataclass(frozen=True)
class EpisodeInfo:
    """One finished episode. ``meta`` is the free task/object-instance dict given at begin
    (plus anything added at finish)."""

    index: int
    length: int
    meta: dict[str, Any]
    success: bool | None
    robot_id: str
    episode_id: str
    cameras: list[str]
    action_space: str | None
    started_time_ns: int
    finished_time_ns: int
    name: str = ""


@dataclass(frozen=True)
class EpisodeRecord:
    """One claimed episode number and what became of it (see ``EpisodeStore.records``)."""

    index: int
    status: str
    meta: dict[str, Any]


_NOT_UNFINISHED = (STATUS_FINISHED, STATUS_DISCARDED)


@dataclass
class _Layout:
    """What the first frame fixed: array paths -> (per-frame shape, dtype)."""

    arrays: dict[str, tuple[tuple[int, ...], np.dtype]] = field(default_factory=dict)
    cameras: list[str] = field(default_factory=list)


def _frame_arrays(
    obs: Observation, action: np.ndarray | None, labels: list[np.ndarray] | None = None
) -> dict[str, Any]:
    """Flatten one observation (and its per-camera label images) into
    ``{array path: per-frame value}``."""
    out: dict[str, Any] = {
        "capture_time_ns": np.int64(obs.capture_time_ns),
        "seq": np.int64(obs.seq),
    }
    for name in _PROPRIO_FIELDS:
        v = getattr(obs.proprio, name)
        if v is not None:
            out[f"proprio/{name}"] = v
    if action is not None:
        out["actions"] = np.asarray(action, dtype=np.float32)
    for c in obs.cameras:
        p = f"cameras/{c.name}"
        out[f"{p}/color"] = c.color
        out[f"{p}/depth"] = c.depth
        out[f"{p}/K"] = c.K.astype(np.float64)
        out[f"{p}/T_world_camera"] = c.T_world_camera.astype(np.float64)
        out[f"{p}/capture_time_ns"] = np.int64(c.capture_time_ns)
    if labels is not None:
        if len(labels) != len(obs.cameras):
            raise ValueError(f"labels: {len(labels)} label images for {len(obs.cameras)} cameras")
        for c, lab in zip(obs.cameras, labels):
            lab = np.asarray(lab)
            if lab.dtype != np.uint8 or lab.shape != c.depth.shape:
                raise ValueError(
                    f"labels.{c.name}: want uint8 {c.depth.shape} like the depth, "
                    f"got {lab.dtype} {lab.shape}"
                )
            out[f"cameras/{c.name}/labels"] = lab
    return out


def _is_image(path: str) -> bool:
    return path.endswith(("/color", "/depth", "/labels"))


def _json_meta(meta: dict[str, Any], what: str) -> dict[str, Any]:
    if not isinstance(meta, dict):
        raise TypeError(f"{what} must be a dict, got {type(meta).__name__}")
    try:
        return json.loads(json.dumps(meta))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} must be JSON-serializable: {e}") from None


class EpisodeWriter:
    """Records one episode frame by frame. Use as a context manager or call ``finish``.

    Leaving the ``with`` block normally finishes the episode (success unknown); leaving it
    by an exception marks it ``aborted`` (kept on disk, skipped by readers).
    """

    def __init__(
        self,
        group: zarr.Group,
        index: int,
        color_codec: str,
        jpeg_quality: int,
        flush_every: int,
    ) -> None:
        self.group = group
        self.index = index
        self._color_codec = color_codec
        self._jpeg_quality = jpeg_quality
        self._flush_every = max(1, flush_every)
        self._layout: _Layout | None = None
        self._arrays: dict[str, zarr.Array] = {}
        self._pending: dict[str, list[np.ndarray]] = {}
        self._flushed = 0  # frames of the small arrays already on disk
        self._capacity = 0
        self.length = 0
        self._done = False
        self._writer = dict(group.attrs.get("writer") or {})

    # -- writing ----------------------------------------------------------------
    def append(
        self,
        obs: Observation,
        action: np.ndarray | None = None,
        labels: list[np.ndarray] | None = None,
    ) -> int:
        """Add one frame; ``action`` (D,) defaults to ``obs.demo_action``; ``labels``: one
        uint8 (H, W) part-label image per camera (every frame or none). Returns its t."""
        if self._done:
            raise RuntimeError(f"episode {self.index} is already finished or discarded")
        if action is None:
            action = obs.demo_action
        frame = _frame_arrays(obs, action, labels)
        if self._layout is None:
            self._create(obs, frame)
        self._check(obs, frame)
        t = self.length
        if t >= self._capacity:
            self._capacity += 64
            for path, arr in self._arrays.items():
                if _is_image(path):
                    arr.resize((self._capacity, *arr.shape[1:]))
        writes = []
        for path, value in frame.items():
            if _is_image(path):
                writes.append(self._arrays[path].async_array.setitem(t, value))
            else:
                self._pending[path].append(np.asarray(value))
        _gather(writes)
        self.length += 1
        if self.length - self._flushed >= self._flush_every:
            self._flush()
        return t

    def finish(
        self, success: bool | None = None, meta: dict[str, Any] | None = None
    ) -> EpisodeInfo:
        """Write everything, then atomically mark the episode finished."""
        if self._done:
            raise RuntimeError(f"episode {self.index} is already finished or discarded")
        if self.length == 0:
            raise ValueError(f"episode {self.index} has no frames; discard() it instead")
        self._flush()
        for arr in self._arrays.values():
            if arr.shape[0] != self.length:
                arr.resize((self.length, *arr.shape[1:]))
        attrs = dict(self.group.attrs)
        if meta:
            attrs["meta"] = {**attrs.get("meta", {}), **_json_meta(meta, "finish meta")}
        attrs.update(
            status=STATUS_FINISHED,
            success=None if success is None else bool(success),
            length=self.length,
            finished_time_ns=time.time_ns(),
        )
        self._check_owner()
        self.group.attrs.put(attrs)  # one atomic replace of zarr.json: the finish marker
        self._done = True
        return _info(self.index, self.group.basename, attrs)

    def discard(self, reason: str = "") -> None:
        """Drop this take's data (a failed take). The folder stays as a tombstone
        (``status: "discarded"``, begin meta, ``reason``) so its number is never reused."""
        if self._done:
            return
        self._done = True
        self._check_owner()
        attrs = dict(self.group.attrs)
        attrs.update(status=STATUS_DISCARDED, discarded_time_ns=time.time_ns())
        if reason:
            attrs["reason"] = str(reason)[:2000]
        self.group.attrs.put(attrs)  # one atomic replace: readers never see it as finished
        root = Path(self.group.store.root) / self.group.path  # type: ignore[attr-defined]
        for child in root.iterdir():
            if child.is_dir():
                shutil.rmtree(child, ignore_errors=True)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self._done:
            return
        if exc_type is None and self.length:
            self.finish()
        elif exc_type is None:
            self.discard()
        else:
            self._done = True
            self._flush()
            self.group.attrs.update(status=STATUS_ABORTED, error=f"{exc_type.__name__}: {exc}")

    def _check_owner(self) -> None:
        """Refuse to write a marker into an episode this writer does not own."""
        path = Path(self.group.store.root) / self.group.path / "zarr.json"  # type: ignore[attr-defined]
        try:
            writer = json.loads(path.read_text()).get("attributes", {}).get("writer")
        except (OSError, ValueError) as e:
            raise RuntimeError(f"episode {self.index}: its zarr.json is unreadable ({e})") from e
        if writer != self._writer:
            raise RuntimeError(
                f"episode {self.index} is claimed by another writer ({writer}), not {self._writer}"
            )

    # -- internals -----------------------------------------------------------------
    def _create(self, obs: Observation, frame: dict[str, Any]) -> None:
        layout = _Layout(cameras=[c.name for c in obs.cameras])
        for path, value in frame.items():
            value = np.asarray(value)
            layout.arrays[path] = (value.shape, value.dtype)
            if path.endswith("/color"):
                codecs: dict[str, Any] = (
                    {"serializer": JpegCodec(quality=self._jpeg_quality), "compressors": None}
                    if self._color_codec == "jpeg"
                    else {"serializer": BytesCodec(), "compressors": ZstdCodec(level=3)}
                )
                chunks = (1, *value.shape)
            elif path.endswith(("/depth", "/labels")):
                codecs = {
                    "compressors": BloscCodec(
                        cname="zstd", clevel=3, shuffle=BloscShuffle.bitshuffle
                    )
                }
                chunks = (1, *value.shape)
            else:
                codecs = {"compressors": ZstdCodec(level=3)}
                chunks = (max(256, self._flush_every), *value.shape)
            self._arrays[path] = self.group.create_array(
                path, shape=(0, *value.shape), chunks=chunks, dtype=value.dtype, **codecs
            )
            if not _is_image(path):
                self._pending[path] = []
        attrs = dict(self.group.attrs)
        attrs.update(
            cameras=layout.cameras,
            robot_id=obs.robot_id,
            episode_id=obs.episode_id,
            action_space=obs.demo_action_space or attrs.get("action_space"),
        )
        self.group.attrs.put(attrs)
        self._layout = layout

    def _check(self, obs: Observation, frame: dict[str, Any]) -> None:
        assert self._layout is not None
        names = [c.name for c in obs.cameras]
        if names != self._layout.cameras:
            raise ValueError(f"cameras: {names} differ from the episode's {self._layout.cameras}")
        missing = set(self._layout.arrays) - set(frame)
        extra = set(frame) - set(self._layout.arrays)
        if missing or extra:
            what = sorted(missing | extra)[0]
            had = "was recorded in earlier frames" if what in missing else "was absent before"
            raise ValueError(f"{what.replace('/', '.')}: {had} (frame {self.length})")
        for path, value in frame.items():
            shape, dtype = self._layout.arrays[path]
            value = np.asarray(value)
            if value.shape != shape or value.dtype != dtype:
                raise ValueError(
                    f"{path.replace('/', '.')}: {value.dtype} {value.shape} differs from the "
                    f"episode's {dtype} {shape} (frame {self.length})"
                )

    def _flush(self) -> None:
        n = self.length - self._flushed
        if n <= 0:
            return
        for path, values in self._pending.items():
            arr = self._arrays[path]
            if arr.shape[0] < self.length:
                arr.resize((self.length, *arr.shape[1:]))
            arr[self._flushed : self.length] = np.stack(values)
            values.clear()
        self._flushed = self.length


def _info(index: int, name: str, attrs: dict[str, Any]) -> EpisodeInfo:
    return EpisodeInfo(
        index=index,
        length=int(attrs["length"]),
        meta=dict(attrs.get("meta", {})),
        success=attrs.get("success"),
        robot_id=attrs.get("robot_id", ""),
        episode_id=attrs.get("episode_id", ""),
        cameras=list(attrs.get("cameras", [])),
        action_space=attrs.get("action_space"),
        started_time_ns=int(attrs.get("started_time_ns", 0)),
        finished_time_ns=int(attrs.get("finished_time_ns", 0)),
        name=name,
    )


class EpisodeStore:
    """A directory of episodes. ``mode="a"`` creates it if needed; ``"r"`` only reads.

    ``color_codec``: ``"jpeg"`` (default, ~15x smaller than raw at quality 90) or
    ``"zstd"`` (lossless, ~1.2x on camera images). Depth is always lossless.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        mode: str = "a",
        color_codec: str = "jpeg",
        jpeg_quality: int = 90,
        flush_every: int = 64,
    ) -> None:
        if mode not in ("a", "r"):
            raise ValueError(f"mode {mode!r} must be 'a' or 'r'")
        if color_codec not in ("jpeg", "zstd"):
            raise ValueError(f"color_codec {color_codec!r} must be 'jpeg' or 'zstd'")
        self.path = Path(path)
        self.mode = mode
        self.color_codec = color_codec
        self.jpeg_quality = jpeg_quality
        self.flush_every = flush_every
        if mode == "r" or (self.path / "zarr.json").exists():
            if not (self.path / "zarr.json").exists():
                raise FileNotFoundError(f"no episode store at {self.path}")
            self.root = zarr.open_group(str(self.path), mode="r" if mode == "r" else "r+")
            fmt = self.root.attrs.get("format")
            version = self.root.attrs.get("format_version")
            if fmt != FORMAT:
                raise ValueError(f"{self.path} is not an episode store (format={fmt!r})")
            if not isinstance(version, int) or version > FORMAT_VERSION:
                raise ValueError(
                    f"{self.path}: format_version {version} is newer than {FORMAT_VERSION}"
                )
        else:
            self.root = zarr.open_group(str(self.path), mode="a")
            self.root.attrs.put({"format": FORMAT, "format_version": FORMAT_VERSION})
        self._cache: dict[int, tuple[EpisodeInfo, zarr.Group]] = {}
        self._small: dict[int, dict[str, np.ndarray]] = {}

    # -- writing -------------------------------------------------------------------
    def begin_episode(self, meta: dict[str, Any] | None = None) -> EpisodeWriter:
        """Start a new episode (status ``recording``). ``meta``: task, object instances,
        source (sim/real), anything JSON-serializable. ``meta["action_space"]`` names the
        action space when observations do not carry ``demo_action_space``."""
        if self.mode == "r":
            raise PermissionError(f"{self.path} is open read-only")
        meta = _json_meta(meta or {}, "meta")
        index = max(self._all_indices(), default=-1) + 1
        while True:  # claim a number atomically: exactly one writer's mkdir succeeds
            name = f"episode_{index:06d}"
            try:
                os.mkdir(self.path / name)
                break
            except FileExistsError:
                index += 1
        attrs = {
            "status": STATUS_RECORDING,
            "meta": meta,
            "action_space": meta.get("action_space"),
            "started_time_ns": time.time_ns(),
            "color_codec": self.color_codec,
            "writer": {
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "token": secrets.token_hex(8),
            },
        }
        # The folder is ours: write its group metadata inside it (temp file + rename)
        # instead of zarr's create_group(overwrite=True), which deletes and re-creates
        # the folder and so lets another writer's mkdir take the same number.
        folder = self.path / name
        tmp = folder / f".zarr.json.{secrets.token_hex(4)}.tmp"
        tmp.write_text(json.dumps({"zarr_format": 3, "node_type": "group", "attributes": attrs}))
        os.replace(tmp, folder / "zarr.json")
        group = zarr.open_group(str(folder), mode="r+")
        return EpisodeWriter(group, index, self.color_codec, self.jpeg_quality, self.flush_every)

    # -- listing -------------------------------------------------------------------
    def _all_indices(self) -> list[int]:
        out = []
        for p in self.path.iterdir():
            m = _EPISODE_RE.match(p.name)
            if m and p.is_dir():
                out.append(int(m.group(1)))
        return sorted(out)

    def _status(self, index: int) -> dict[str, Any] | None:
        meta = self.path / f"episode_{index:06d}" / "zarr.json"
        try:
            return json.loads(meta.read_text()).get("attributes", {})
        except (OSError, ValueError):
            return None

    def episodes(self) -> list[EpisodeInfo]:
        """Finished episodes in creation order (unfinished and aborted ones are skipped)."""
        out = []
        for i in self._all_indices():
            attrs = self._status(i)
            if attrs is not None and attrs.get("status") == STATUS_FINISHED:
                out.append(_info(i, f"episode_{i:06d}", attrs))
        return out

    def unfinished(self) -> list[tuple[int, str]]:
        """(index, status) of episodes that were never finished: ``recording`` (its
        writer crashed or is still writing), ``aborted`` (left by an exception),
        ``empty`` (claimed, killed before its metadata). Discarded takes are not listed
        (see ``records``)."""
        return [(r.index, r.status) for r in self.records() if r.status not in _NOT_UNFINISHED]

    def records(self) -> list[EpisodeRecord]:
        """Every claimed number in order, whatever its status (finished, recording,
        aborted, discarded, empty), with its begin/finish ``meta``: what a resumed
        collection reads to skip seeds already tried."""
        out = []
        for i in self._all_indices():
            attrs = self._status(i)
            if attrs is None:
                exists = (self.path / f"episode_{i:06d}" / "zarr.json").exists()
                out.append(EpisodeRecord(i, "corrupt" if exists else STATUS_EMPTY, {}))
            else:
                out.append(
                    EpisodeRecord(i, attrs.get("status", "corrupt"), dict(attrs.get("meta", {})))
                )
        return out

    def __len__(self) -> int:
        return len(self.episodes())

    def info(self, index: int) -> EpisodeInfo:
        return self._episode(index)[0]

    def _episode(self, index: int) -> tuple[EpisodeInfo, zarr.Group]:
        if index in self._cache:
            return self._cache[index]
        if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
            raise TypeError(f"episode index must be an int, got {type(index).__name__}")
        attrs = self._status(int(index))
        if attrs is None or attrs.get("status") != STATUS_FINISHED:
            known = [e.index for e in self.episodes()]
            why = "does not exist" if attrs is None else f"is {attrs.get('status')!r}"
            raise IndexError(
                f"episode {index} {why} in {self.path} (finished episodes: {known or 'none'})"
            )
        name = f"episode_{int(index):06d}"
        entry = (_info(int(index), name, attrs), zarr.open_group(str(self.path / name), mode="r"))
        self._cache[int(index)] = entry
        return entry

    def _small_arrays(self, index: int) -> dict[str, np.ndarray]:
        """Every per-frame array except images, read once per episode (finished
        episodes never change): {"actions": (T, D), "cameras/c0/K": (T, 3, 3), ...}."""
        if index not in self._small:
            _, g = self._episode(index)
            paths = ["capture_time_ns", "seq", "actions"]
            paths += [f"proprio/{n}" for n in _PROPRIO_FIELDS]
            for name in self.info(index).cameras:
                paths += [f"cameras/{name}/{k}" for k in ("K", "T_world_camera", "capture_time_ns")]
            present = [p for p in paths if p in g]
            values = _gather([g[p].async_array.getitem(slice(None)) for p in present])
            self._small[index] = dict(zip(present, values))
        return self._small[index]

    def _frame_index(self, info: EpisodeInfo, t: int) -> int:
        if not -info.length <= t < info.length:
            raise IndexError(
                f"frame {t} is out of range for episode {info.index} of length {info.length}"
            )
        return t % info.length

    def _window(self, info: EpisodeInfo, start: int, stop: int | None) -> slice:
        stop = info.length if stop is None else stop
        if not 0 <= start <= stop <= info.length:
            raise IndexError(
                f"window [{start}, {stop}) is out of range for episode {info.index} "
                f"of length {info.length}"
            )
        return slice(start, stop)

    # -- reading -------------------------------------------------------------------
    def actions(self, index: int) -> np.ndarray:
        """(T, D) float32 actions of an episode."""
        small = self._small_arrays(index)
        if "actions" not in small:
            raise KeyError(f"episode {index} was recorded without actions")
        return small["actions"].copy()

    def proprio(self, index: int, name: str = "joint_pos") -> np.ndarray:
        """(T, J) joint positions, or another proprio field: ``ee_pose`` (T, A, 4, 4),
        ``gripper`` (T, A), ``T_world_base`` (T, A, 4, 4)."""
        if name not in _PROPRIO_FIELDS:
            raise KeyError(f"proprio field {name!r} (known: {', '.join(_PROPRIO_FIELDS)})")
        small = self._small_arrays(index)
        if f"proprio/{name}" not in small:
            raise KeyError(f"episode {index} was recorded without proprio.{name}")
        return small[f"proprio/{name}"].copy()

    def capture_times(self, index: int, camera: str | None = None) -> np.ndarray:
        """(T,) int64 capture times in ns: the observations', or one camera's frames'
        (without reading its images)."""
        if camera is None:
            return self._small_arrays(index)["capture_time_ns"].copy()
        info = self.info(index)
        if camera not in info.cameras:
            raise KeyError(f"camera {camera!r} not in episode {index} (has {info.cameras})")
        return self._small_arrays(index)[f"cameras/{camera}/capture_time_ns"].copy()

    def read_camera(
        self, index: int, camera: str, start: int = 0, stop: int | None = None
    ) -> dict[str, np.ndarray]:
        """A window of one camera: ``color`` (n, H, W, 3) uint8, ``depth`` (n, H, W),
        ``K`` (n, 3, 3), ``T_world_camera`` (n, 4, 4), ``capture_time_ns`` (n,)."""
        info, g = self._episode(index)
        if camera not in info.cameras:
            raise KeyError(f"camera {camera!r} not in episode {index} (has {info.cameras})")
        sl = self._window(info, start, stop)
        p = f"cameras/{camera}"
        color, depth = _gather([g[f"{p}/{k}"].async_array.getitem(sl) for k in ("color", "depth")])
        small = self._small_arrays(index)
        out = {"color": color, "depth": depth}
        out.update(
            {k: small[f"{p}/{k}"][sl].copy() for k in ("K", "T_world_camera", "capture_time_ns")}
        )
        return out

    def has_labels(self, index: int) -> bool:
        """Whether the episode was recorded with per-camera part labels."""
        info, g = self._episode(index)
        return bool(info.cameras) and f"cameras/{info.cameras[0]}/labels" in g

    def read_labels(
        self, index: int, camera: str, start: int = 0, stop: int | None = None
    ) -> np.ndarray:
        """(n, H, W) uint8 part labels of one camera (``KeyError`` when not recorded)."""
        info, g = self._episode(index)
        if camera not in info.cameras:
            raise KeyError(f"camera {camera!r} not in episode {index} (has {info.cameras})")
        path = f"cameras/{camera}/labels"
        if path not in g:
            raise KeyError(f"episode {index} was recorded without part labels")
        return g[path][self._window(info, start, stop)]

    def read_observation(self, index: int, t: int) -> Observation:
        """Frame ``t`` of an episode as the Observation that was recorded (colour
        JPEG-decoded when stored as JPEG); its action, if any, is ``demo_action``."""
        info, g = self._episode(index)
        t = self._frame_index(info, t)
        small = self._small_arrays(index)
        images = _gather(
            [
                g[f"cameras/{name}/{k}"].async_array.getitem(t)
                for name in info.cameras
                for k in ("color", "depth")
            ]
        )
        cams = []
        for i, name in enumerate(info.cameras):
            p = f"cameras/{name}"
            cams.append(
                CameraFrame(
                    name=name,
                    capture_time_ns=int(small[f"{p}/capture_time_ns"][t]),
                    color=images[2 * i],
                    depth=images[2 * i + 1],
                    K=small[f"{p}/K"][t].copy(),
                    T_world_camera=small[f"{p}/T_world_camera"][t].copy(),
                )
            )
        proprio = {
            n: small[f"proprio/{n}"][t].copy() for n in _PROPRIO_FIELDS if f"proprio/{n}" in small
        }
        action = small["actions"][t].copy() if "actions" in small else None
        return Observation(
            robot_id=info.robot_id or "unknown",
            episode_id=info.episode_id or info.name,
            seq=int(small["seq"][t]),
            capture_time_ns=int(small["capture_time_ns"][t]),
            cameras=cams,
            proprio=Proprio(**proprio),
            demo_action=action,
            demo_action_space=info.action_space if action is not None else None,
        )

    def read_observations(self, index: int, start: int, stop: int) -> list[Observation]:
        """Frames ``start..stop-1`` (e.g. an observation horizon) as Observations."""
        info, _ = self._episode(index)
        sl = self._window(info, start, stop)
        return [self.read_observation(index, t) for t in range(sl.start, sl.stop)]
