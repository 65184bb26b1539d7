"""A pipeline that serves recorded actions open loop: the path from chunk to joint, checked
with actions known to do the task.

A bridge's closed-loop figure mixes two things: how good the policy's chunks are, and what
the bridge does with them (request cadence, scheduler, limiter, executor, servos). To see
the second alone, :class:`ReplayPipeline` answers each observation with the stored actions
of an episode that did the task, timed from that episode's first observation: the chunk
for an observation captured ``t`` seconds after its episode's first one holds the stored
actions from step ``round((t + action_offset_s) / dt)`` on (the last one repeated past the
end). Put the robot in the stored episode's initial state (the same sim seed, the same
table) and a bridge that executes chunks faithfully does the task again; a bridge that
loses it on the way loses it with known-good actions.

The ``k``-th episode id the server sees (other than the warm-up's) replays the ``k``-th
stored episode of ``episodes``: run the evaluations in the store's order. It never looks at
the pictures; a diagnostic, not a policy.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from gendp_protocols.messages import Observation
from gendp_server.service.pipeline import FrameFeatures, PipelineSpec

WARMUP_EPISODE = "warmup"


@dataclass
class ReplayFrame(FrameFeatures):
    """No fields: the frame's episode and capture time are all the replay reads."""

    episode_id: str = ""
    capture_time_ns: int = 0


class ReplayPipeline:
    """Stored actions (one (T, D) array per episode, on ``spec.dt``'s grid) for the
    bridges that expect ``spec``: see the module docstring."""

    def __init__(
        self,
        spec: PipelineSpec,
        episodes: list[np.ndarray],
        names: list[str] | None = None,
        action_offset_s: float | None = None,
    ) -> None:
        if not episodes:
            raise ValueError("episodes: nothing to replay")
        for i, a in enumerate(episodes):
            if a.ndim != 2 or a.shape[1] != spec.action_dim or len(a) == 0:
                raise ValueError(
                    f"episode {i}: actions of shape {a.shape}, expected (T, {spec.action_dim})"
                )
        self.spec = spec
        self.episodes = [np.asarray(a, np.float32) for a in episodes]
        self.names = names or [str(i) for i in range(len(episodes))]
        self.offset_s = spec.action_offset_s if action_offset_s is None else action_offset_s
        self._lock = threading.Lock()
        self.assigned: dict[str, int] = {}
        """episode id -> the stored episode it replays (in the order they came)."""
        self._t0: dict[str, int] = {}

    @classmethod
    def from_store(
        cls, store: str | Path, spec: PipelineSpec, indices: list[int] | None = None
    ) -> ReplayPipeline:
        """The actions of ``indices`` (default all, in order) of an episode store; each
        episode's step (its ``dt``, else ``1 / record_hz``) must be the spec's."""
        from gendp_protocols.episodes import EpisodeStore

        s = EpisodeStore(store, mode="r")
        indices = list(range(len(s))) if indices is None else list(indices)
        for i in indices:
            meta = s.info(i).meta
            dt = meta.get("dt") or (1.0 / meta["record_hz"] if meta.get("record_hz") else None)
            if dt is not None and abs(float(dt) - spec.dt) > 1e-6:
                raise ValueError(
                    f"{store}: episode {i} steps every {dt} s, the served policy every {spec.dt} s"
                )
        names = [f"{i} (seed {s.info(i).meta.get('seed')})" for i in indices]
        return cls(spec, [s.actions(i) for i in indices], names)

    def compute_frames(self, observations: list[Observation]) -> list[FrameFeatures]:
        empty = np.zeros((0, 3), np.float32)
        out: list[FrameFeatures] = []
        with self._lock:
            for o in observations:
                if o.episode_id != WARMUP_EPISODE and o.episode_id not in self.assigned:
                    self.assigned[o.episode_id] = len(self.assigned)
                t0 = self._t0.setdefault(o.episode_id, o.capture_time_ns)
                self._t0[o.episode_id] = min(t0, o.capture_time_ns)
                out.append(
                    ReplayFrame(empty, empty[:, :0], empty, {}, o.episode_id, o.capture_time_ns)
                )
        return out

    def step_of(self, frame: ReplayFrame) -> int:
        """The stored step a chunk for ``frame`` starts with."""
        with self._lock:
            t0 = self._t0[frame.episode_id]
        return int(round(((frame.capture_time_ns - t0) * 1e-9 + self.offset_s) / self.spec.dt))

    def predict(self, histories: list[list[FrameFeatures]]) -> np.ndarray:
        spec = self.spec
        out = np.zeros((len(histories), spec.horizon, spec.action_dim), np.float32)
        s = spec.obs_horizon - 1
        for b, history in enumerate(histories):
            newest = history[-1]
            if not isinstance(newest, ReplayFrame):
                raise TypeError("ReplayPipeline.predict takes its own frames")
            index = self.assigned.get(newest.episode_id)
            if index is None:  # the warm-up: any actions of the right shape
                out[b] = self.episodes[0][0]
                continue
            if index >= len(self.episodes):
                raise RuntimeError(
                    f"episode {newest.episode_id!r} is the {index + 1}th the server saw; "
                    f"only {len(self.episodes)} stored episodes to replay"
                )
            actions = self.episodes[index]
            k = np.clip(self.step_of(newest) - s + np.arange(spec.horizon), 0, len(actions) - 1)
            out[b] = actions[k]
        return out


def replay_spec(spec: PipelineSpec, store: str | Path) -> PipelineSpec:
    """``spec`` (a checkpoint's: cameras, image size, horizons, dt) named as a replay."""
    return replace(
        spec,
        policy_name=f"replay of {Path(store).name}",
        checkpoint_hash="replay",
        channels=(),
    )
