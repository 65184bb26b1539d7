"""ActionScheduler: turns timestamped ActionChunks into one action per control tick.

A chunk's action ``i`` is meant for ``start_time_ns + i * dt``. At a control time ``t``
each chunk that covers ``t`` gives the linear interpolation of its two neighbouring
steps (so a 10 Hz chunk drives a 50 Hz loop smoothly); chunks whose last action is
in the past are dropped. Overlapping chunks are blended:

- ``"ensemble"``: ACT's temporal ensembling, weights ``exp(-k * i)`` with ``i = 0`` the
  oldest chunk (by the capture time of the observation it answers). With a small
  ``k`` (ACT uses 0.01) all chunks count almost equally; a larger ``k`` favours the old.
- ``"latest"``: the chunk answering the newest observation wins.

``action_at`` returns None ("hold": keep the robot where it is) when no chunk covers
``t``, when the newest chunk answers an observation older than ``expiry_s``, or when a
chunk would be started after its ``expires_time_ns``. ``counters`` say why it held.

The tail: a policy predicts more steps than it executes (Diffusion Policy: 15 of a 16-step
horizon come to the robot, 8 are executed before the next chunk takes over). With
``tail`` > 0 the steps after the ``horizon`` are kept, and when the next chunk is late and
no chunk covers ``t`` within its executed part, the newest chunk's tail is executed
instead of holding still (``counters["tail_actions"]``): the robot goes on along the
plan it has rather than stopping mid-motion and then jumping to catch up with the late
chunk. The tail never blends with nor overrides an executed part, and
:meth:`planned_until_ns` (the request cadence) ends where the executed parts end.

Real-time chunking (protocol 1.2): :meth:`ActionScheduler.commit_prefix` returns the
actions the robot will execute between now and now + the delay estimate (a
:class:`~gendp_protocols.messages.CommittedPrefix` to send with the observation) and commits
to them: until the prefix's last committed action, ``action_at`` executes the prefix
whatever chunks arrive; after it, the chunks as the mode says ("latest": the new chunk from
its first step after the prefix). :class:`DelayEstimator` gives the delay: a high
percentile of the last N capture -> chunk round trips.

Pure numpy and thread-safe (``add`` is usually called from a zenoh callback,
``action_at`` from the control loop).
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from gendp_protocols import ACTION_SPACES, ActionChunk, CommittedPrefix, Observation, ServerInfo

SchedulerMode = Literal["ensemble", "latest"]
HoldReason = Literal["no_chunk", "not_started", "exhausted", "expired", "stale"]


class IncompatibleChunk(ValueError):
    """A chunk of another action space or dimension than the scheduler executes."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")


@dataclass
class _Scheduled:
    chunk: ActionChunk
    actions: np.ndarray  # (H, D) float64, possibly cut to the scheduler's horizon + tail
    start_ns: int
    step_ns: float
    end_ns: int  # time of the last executed action (the horizon's)
    order: int  # arrival order, breaks ties between equal capture times
    started: bool = False
    tail_end_ns: int | None = None  # time of the last tail action (None: no tail)

    @property
    def kept_until_ns(self) -> int:
        return self.end_ns if self.tail_end_ns is None else self.tail_end_ns

    @property
    def age_key(self) -> tuple[int, int]:
        return self.chunk.obs_capture_time_ns, self.order

    def interpolate(self, t_ns: int) -> np.ndarray:
        """(D,) action at ``t_ns``, which must lie in [start_ns, kept_until_ns]."""
        u = (t_ns - self.start_ns) / self.step_ns
        i0 = min(int(math.floor(u)), len(self.actions) - 1)
        frac = u - i0
        if i0 + 1 >= len(self.actions) or frac <= 0.0:
            return self.actions[i0].copy()
        return (1.0 - frac) * self.actions[i0] + frac * self.actions[i0 + 1]


class DelayEstimator:
    """The delay before a new chunk can be executed: the ``percentile`` (default p90) of the
    last ``window`` measured round trips (capture time of an observation -> its chunk in
    hand), ``default_s`` until one is measured."""

    def __init__(self, window: int = 20, percentile: float = 90.0, default_s: float = 0.3) -> None:
        if window < 1 or not 0 <= percentile <= 100 or default_s < 0:
            raise ValueError("DelayEstimator: window >= 1, percentile in [0, 100], default_s >= 0")
        self.window = window
        self.percentile = percentile
        self.default_s = default_s
        self._samples: list[float] = []
        self._lock = threading.Lock()

    def record(self, round_trip_s: float) -> None:
        if not math.isfinite(round_trip_s) or round_trip_s < 0:
            return
        with self._lock:
            self._samples.append(round_trip_s)
            del self._samples[: max(0, len(self._samples) - self.window)]

    def record_chunk(self, chunk: ActionChunk, received_ns: int) -> None:
        """One round trip: ``chunk`` arrived at ``received_ns`` (same clock as capture)."""
        self.record((received_ns - chunk.obs_capture_time_ns) * 1e-9)

    @property
    def count(self) -> int:
        with self._lock:
            return len(self._samples)

    def estimate_s(self) -> float:
        with self._lock:
            if not self._samples:
                return self.default_s
            return float(np.percentile(self._samples, self.percentile))


class ActionScheduler:
    """Chooses the action for each control tick from the chunks received so far.

    Args:
        mode: "ensemble" (ACT temporal ensembling) or "latest" (newest chunk wins).
        expiry_s: hold when the newest chunk answers an observation captured more than
            this long before the control time. None disables the check.
        ensemble_k: ``k`` of the ensemble weights ``exp(-k * i)``, i = 0 the oldest chunk.
        action_space, action_dim: what this robot executes; None takes them from the
            first chunk. Chunks that differ are refused with :class:`IncompatibleChunk`.
        horizon: execute only the first ``horizon`` actions of each chunk (None: all).
        tail: keep up to this many actions after the ``horizon`` and execute them only
            while no chunk covers the time within its horizon (a late chunk; see the
            module docstring). 0: hold instead.
        max_chunks: most chunks kept at once (the oldest is dropped first).
    """

    def __init__(
        self,
        mode: SchedulerMode = "ensemble",
        expiry_s: float | None = 1.0,
        ensemble_k: float = 0.01,
        action_space: str | None = None,
        action_dim: int | None = None,
        horizon: int | None = None,
        max_chunks: int = 16,
        tail: int = 0,
    ) -> None:
        if mode not in ("ensemble", "latest"):
            raise ValueError(f"mode: {mode!r} is not 'ensemble' or 'latest'")
        if expiry_s is not None and expiry_s <= 0:
            raise ValueError(f"expiry_s: {expiry_s} must be positive (or None)")
        if action_space is not None and action_space not in ACTION_SPACES:
            raise ValueError(
                f"action_space: unknown {action_space!r} (known: {', '.join(ACTION_SPACES)})"
            )
        if horizon is not None and horizon < 1:
            raise ValueError(f"horizon: {horizon} must be at least 1")
        if max_chunks < 1:
            raise ValueError(f"max_chunks: {max_chunks} must be at least 1")
        if tail < 0 or (tail and horizon is None):
            raise ValueError(f"tail: {tail} must be >= 0, and needs a horizon")
        self.mode: SchedulerMode = mode
        self.expiry_s = expiry_s
        self.ensemble_k = float(ensemble_k)
        self.action_space = action_space
        self.action_dim = action_dim
        self.horizon = horizon
        self.max_chunks = max_chunks
        self.tail = int(tail)
        self.counters: Counter[str] = Counter()
        self.last_hold_reason: HoldReason | None = None
        self._lock = threading.Lock()
        self._chunks: list[_Scheduled] = []
        self._newest_capture_ns: int | None = None
        self._last_drop: HoldReason = "exhausted"
        self._order = 0
        self._committed: _Scheduled | None = None

    @classmethod
    def for_server(cls, info: ServerInfo, **kwargs: object) -> ActionScheduler:
        """A scheduler for the action space, dimension and execution horizon of a server,
        with the rest of its chunks as the tail (``tail=0`` to hold at the horizon)."""
        kwargs.setdefault("horizon", info.action_horizon)
        kwargs.setdefault("tail", max(0, info.chunk_horizon - info.action_horizon))
        return cls(action_space=info.action_space, action_dim=info.action_dim, **kwargs)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ input
    def add(self, chunk: ActionChunk) -> None:
        """Schedule a chunk. Raises :class:`IncompatibleChunk` on a space/dim mismatch."""
        d = chunk.actions.shape[1]
        with self._lock:
            if self.action_space is None:
                self.action_space = chunk.action_space
            if chunk.action_space != self.action_space:
                self.counters["refused"] += 1
                raise IncompatibleChunk(
                    "action_space",
                    f"chunk is {chunk.action_space!r}, this scheduler executes {self.action_space!r}",
                )
            if self.action_dim is None:
                self.action_dim = d
            if d != self.action_dim:
                self.counters["refused"] += 1
                raise IncompatibleChunk(
                    "actions", f"chunk has dimension {d}, this scheduler executes {self.action_dim}"
                )
            if self.horizon is None:
                actions, executed = chunk.actions, len(chunk.actions)
            else:
                actions = chunk.actions[: self.horizon + self.tail]
                executed = min(self.horizon, len(actions))
            if len(actions) == 0:
                self.counters["refused"] += 1
                raise IncompatibleChunk("actions", "chunk has no actions")
            step_ns = chunk.dt * 1e9
            self._order += 1
            t0 = chunk.start_time_ns
            self._chunks.append(
                _Scheduled(
                    chunk=chunk,
                    actions=np.asarray(actions, dtype=np.float64),
                    start_ns=t0,
                    step_ns=step_ns,
                    end_ns=t0 + round((executed - 1) * step_ns),
                    order=self._order,
                    tail_end_ns=(
                        t0 + round((len(actions) - 1) * step_ns)
                        if len(actions) > executed
                        else None
                    ),
                )
            )
            if len(self._chunks) > self.max_chunks:
                self._chunks.sort(key=lambda s: s.age_key)
                del self._chunks[0]
                self.counters["dropped_overflow"] += 1
            cap = chunk.obs_capture_time_ns
            if self._newest_capture_ns is None or cap > self._newest_capture_ns:
                self._newest_capture_ns = cap
            self.counters["added"] += 1

    def reset(self) -> None:
        """Forget every chunk (e.g. at the start of an episode). Counters stay."""
        with self._lock:
            self._chunks.clear()
            self._newest_capture_ns = None
            self._last_drop = "exhausted"
            self._committed = None

    @property
    def num_chunks(self) -> int:
        with self._lock:
            return len(self._chunks)

    # ------------------------------------------------------------------ output
    def action_at(self, t_ns: int) -> np.ndarray | None:
        """The (D,) float32 action for control time ``t_ns``, or None to hold."""
        with self._lock:
            if self._newest_capture_ns is None:
                return self._hold("no_chunk")
            self._drop_past(t_ns)
            if not self._chunks:
                return self._hold(self._last_drop)
            if self.expiry_s is not None and t_ns - self._newest_capture_ns > self.expiry_s * 1e9:
                return self._hold("stale")
            active = sorted(
                (s for s in self._chunks if s.start_ns <= t_ns <= s.end_ns), key=lambda s: s.age_key
            )
            committed = self._committed
            if committed is not None and committed.start_ns <= t_ns <= committed.end_ns:
                self.counters["actions"] += 1
                self.counters["prefix_actions"] += 1
                self.last_hold_reason = None
                return committed.interpolate(t_ns).astype(np.float32)
            if committed is not None and t_ns > committed.end_ns:
                self._committed = None
            if not active:
                tails = [s for s in self._chunks if s.start_ns <= t_ns]
                if not tails:
                    return self._hold("not_started")
                # past every executed part: the newest chunk's tail (see the module docstring)
                s = max(tails, key=lambda s: s.age_key)
                s.started = True
                self.counters["actions"] += 1
                self.counters["tail_actions"] += 1
                self.last_hold_reason = None
                return s.interpolate(t_ns).astype(np.float32)
            for s in active:
                s.started = True
            action = self._blend(active, t_ns)
            self.counters["actions"] += 1
            self.last_hold_reason = None
            return action.astype(np.float32)

    def _blend(self, active: list[_Scheduled], t_ns: int) -> np.ndarray:
        """The mode's action at ``t_ns`` from ``active`` (oldest first), no side effects."""
        if self.mode == "latest":
            return active[-1].interpolate(t_ns)
        w = np.exp(-self.ensemble_k * np.arange(len(active)))
        stacked = np.stack([s.interpolate(t_ns) for s in active])
        return (w[:, None] * stacked).sum(0) / w.sum()

    # ------------------------------------------------------------------ real-time chunking
    def commit_prefix(
        self, now_ns: int, delay_s: float, overlap: bool = True
    ) -> CommittedPrefix | None:
        """The actions the robot will execute from ``now_ns`` until a chunk answering an
        observation captured now can arrive (``delay_s`` later), and the commitment to
        execute exactly them (see the module docstring). None when nothing is scheduled
        then (no chunk yet, or it holds): send the observation without a prefix.

        The prefix is on the grid of the newest chunk executing at ``now_ns``: from its last
        step at or before ``now_ns`` to its first step at or after ``now_ns + delay_s``
        (committed), then, with ``overlap``, the rest of what the scheduler would execute
        (RTC's soft target). Values are what :meth:`action_at` would return then."""
        with self._lock:
            if self._newest_capture_ns is None:
                return None
            chunks = [s for s in self._chunks if s.start_ns <= now_ns <= s.end_ns]
            if not chunks:
                return None
            chunks.sort(key=lambda s: s.age_key)
            grid = chunks[-1]
            k0 = int(math.floor((now_ns - grid.start_ns) / grid.step_ns + 1e-9))
            k1 = int(math.ceil((now_ns + delay_s * 1e9 - grid.start_ns) / grid.step_ns - 1e-9))
            last = len(grid.actions) - 1
            k1 = min(max(k1, k0), last)
            k_end = last if overlap else k1
            times = [grid.start_ns + round(k * grid.step_ns) for k in range(k0, k_end + 1)]
            actions = []
            for t in times:
                committed = self._committed
                if committed is not None and committed.start_ns <= t <= committed.end_ns:
                    actions.append(committed.interpolate(t))
                    continue
                active = sorted(
                    (s for s in self._chunks if s.start_ns <= t <= s.end_ns),
                    key=lambda s: s.age_key,
                )
                actions.append(self._blend(active, t) if active else grid.interpolate(t))
            arr = np.asarray(actions, dtype=np.float32)
            n_committed = k1 - k0 + 1
            step = grid.step_ns
            self._committed = _Scheduled(
                chunk=grid.chunk,
                actions=arr[:n_committed].astype(np.float64),
                start_ns=times[0],
                step_ns=step,
                end_ns=times[n_committed - 1],
                order=0,
                started=True,
            )
            self.counters["prefixes_committed"] += 1
            return CommittedPrefix(
                actions=arr,
                start_time_ns=times[0],
                dt=step * 1e-9,
                committed_steps=n_committed,
                delay_ms=delay_s * 1e3,
            )

    def planned_until_ns(self) -> int | None:
        """Time of the last action any scheduled chunk (or the committed prefix) gives, the
        end of what :meth:`action_at` can execute without a new chunk (None: nothing)."""
        with self._lock:
            ends = [s.end_ns for s in self._chunks]
            if self._committed is not None:
                ends.append(self._committed.end_ns)
            return max(ends) if ends else None

    @property
    def committed_until_ns(self) -> int | None:
        """Time of the last committed prefix action still to execute (None: none)."""
        with self._lock:
            return None if self._committed is None else self._committed.end_ns

    def _drop_past(self, t_ns: int) -> None:
        kept: list[_Scheduled] = []
        for s in self._chunks:
            if t_ns > s.kept_until_ns:
                self.counters["dropped_exhausted"] += 1
                self._last_drop = "exhausted"
            elif (
                not s.started
                and s.chunk.expires_time_ns is not None
                and t_ns > s.chunk.expires_time_ns
            ):
                self.counters["dropped_expired"] += 1
                self._last_drop = "expired"
            else:
                kept.append(s)
        self._chunks = kept

    def _hold(self, reason: HoldReason) -> None:
        self.counters[f"held_{reason}"] += 1
        self.last_hold_reason = reason
        return None

    def hold_counts(self) -> dict[str, int]:
        """How many ticks held, per reason (no_chunk, not_started, exhausted, expired, stale)."""
        with self._lock:
            return {
                k.removeprefix("held_"): v
                for k, v in self.counters.items()
                if k.startswith("held_")
            }


FrameUse = Literal["request", "history", "skip"]


class ChunkRequests:
    """When a streaming bridge asks for its next chunk, and which frames it sends only as
    history: the request cadence of asynchronous execution.

    A bridge that asks with every frame makes the server run a forward per frame (12.5 a
    second at ``obs_interval_s`` = 0.08) while each chunk plans ``action_horizon`` steps
    ahead, and a bridge that renders its cameras (the simulator) renders every frame. Like
    LeRobot's async inference (a new chunk when the action queue falls below a fraction of
    the chunk), a frame at time ``t`` is a **request** when no request is in flight and the
    plan left after ``t`` (:meth:`ActionScheduler.planned_until_ns`) is at most
    ``lead_s = max(threshold * chunk_span_s, delay_s + obs_interval_s)``: the chunk in hand
    is ``threshold`` used up, or a new one would arrive too late otherwise. The
    ``obs_horizon - 1`` frames before a request are **history** (sent ``history_only``: the
    server keeps them for the observation horizon and runs no forward); every other frame is
    **skip** (neither captured for the server nor sent). A request is in flight from when
    it is sent until a chunk answering it (or a later frame) arrives, or ``timeout_s``
    passes (a lost frame or chunk must not stop the requests). Looking ahead for the
    history frame, a request in flight is taken as answered ``delay_s`` after it was sent
    with one chunk span of plan; a request is never sent without its history frames (the
    server would otherwise pair it with an older frame than the policy was trained on).

    All times on the scheduler's clock (a simulation passes its simulated time).
    """

    def __init__(
        self,
        obs_interval_s: float,
        obs_horizon: int,
        chunk_span_s: float,
        threshold: float = 0.5,
        timeout_s: float = 1.0,
    ) -> None:
        if obs_interval_s <= 0 or obs_horizon < 1 or chunk_span_s < 0:
            raise ValueError(
                "ChunkRequests: obs_interval_s > 0, obs_horizon >= 1, chunk_span_s >= 0"
            )
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"ChunkRequests: threshold {threshold} must be in [0, 1]")
        if timeout_s <= 0:
            raise ValueError(f"ChunkRequests: timeout_s {timeout_s} must be positive")
        self.interval_ns = round(obs_interval_s * 1e9)
        self.obs_horizon = obs_horizon
        self.chunk_span_s = chunk_span_s
        self.threshold = threshold
        self.timeout_ns = round(timeout_s * 1e9)
        self._lock = threading.Lock()
        self._in_flight_ns: int | None = None
        self._sent: list[int] = []  # times of the last frames sent (request or history)
        self.counts: Counter[str] = Counter()

    @classmethod
    def for_server(cls, info: ServerInfo, **kwargs: float) -> ChunkRequests:
        """The cadence for a server's observation horizon, interval and executed span."""
        span = max(0, info.action_horizon - 1) * info.dt
        return cls(info.obs_interval_s, info.obs_horizon, span, **kwargs)  # type: ignore[arg-type]

    def lead_s(self, delay_s: float) -> float:
        return max(self.threshold * self.chunk_span_s, delay_s + self.interval_ns * 1e-9)

    def _due(self, t_ns: int, planned_until: int | None, delay_s: float) -> bool:
        """A request at ``t_ns`` by the rule (the in-flight timeout, the plan left)."""
        if self._in_flight_ns is not None and t_ns - self._in_flight_ns < self.timeout_ns:
            return False
        left_s = 0.0 if planned_until is None else max(0, planned_until - t_ns) * 1e-9
        return left_s <= self.lead_s(delay_s) + 1e-9

    def _due_later(self, t_ns: int, planned_until: int | None, delay_s: float) -> bool:
        """Whether a request will be due at the later frame ``t_ns``: a request in flight
        counts as answered ``delay_s`` after it was sent, its chunk extending the plan by
        one chunk span from then (what the answer will most likely bring)."""
        sent = self._in_flight_ns
        if sent is None or t_ns - sent >= self.timeout_ns:
            return self._due(t_ns, planned_until, delay_s)
        if t_ns < sent + round(delay_s * 1e9):
            return False
        expected = sent + round(self.chunk_span_s * 1e9)
        planned = expected if planned_until is None else max(planned_until, expected)
        left_s = max(0, planned - t_ns) * 1e-9
        return left_s <= self.lead_s(delay_s) + 1e-9

    def _history_sent(self, t_ns: int) -> bool:
        """The ``obs_horizon - 1`` frames one, two, ... intervals before ``t_ns`` were sent."""
        half = self.interval_ns // 2
        return all(
            any(abs(s - (t_ns - k * self.interval_ns)) <= half for s in self._sent)
            for k in range(1, self.obs_horizon)
        )

    def use(self, t_ns: int, scheduler: ActionScheduler, delay_s: float) -> FrameUse:
        """What the frame at ``t_ns`` is for: ``request``, ``history`` or ``skip``. A
        ``request`` counts as sent (in flight) from ``t_ns``. A request is never sent
        without the history frames before it: when one is due but they were not sent (an
        answer came sooner or later than expected), this frame goes as history and the
        request follows with the next."""
        planned = scheduler.planned_until_ns()
        with self._lock:
            if self._due(t_ns, planned, delay_s) and self._history_sent(t_ns):
                self._in_flight_ns = t_ns
                use: FrameUse = "request"
            elif self._due(t_ns, planned, delay_s) or any(
                self._due_later(t_ns + k * self.interval_ns, planned, delay_s)
                for k in range(1, self.obs_horizon)
            ):
                use = "history"
            else:
                use = "skip"
            if use != "skip":
                self._sent.append(t_ns)
                del self._sent[: max(0, len(self._sent) - self.obs_horizon)]
            self.counts[use] += 1
            return use

    def answered(self, obs_capture_time_ns: int) -> None:
        """A chunk answering the frame captured at ``obs_capture_time_ns`` arrived (same
        clock as :meth:`use`'s ``t_ns``): the request in flight, if that old, is done."""
        with self._lock:
            if self._in_flight_ns is not None and obs_capture_time_ns >= self._in_flight_ns:
                self._in_flight_ns = None


ExecutionMode = Literal["latest", "ensemble", "rtc", "inpaint"]
EXECUTION_MODES: tuple[str, ...] = get_args(ExecutionMode)
"""How a bridge executes chunks (``gendp-sim eval --execution``, ``gendp-robot run
--execution`` / ``control.scheduler_mode``). ``latest``: the newest chunk from its first
step not yet past; ``ensemble``: overlapping chunks averaged (the scheduler's modes);
``rtc`` / ``inpaint``: real-time chunking: every request carries the committed prefix
(:func:`prefixed_observation`: the actions the robot executes until the chunk can arrive,
from the p90 of measured round trips), the robot executes it, then the new chunk from the
first step after it (``latest``). Which of the two the chunks honour is the server's
setting (``--prefix-mode``): a bridge only checks that the server's info says the mode
asked for (:func:`check_prefix_mode`), so a table never names a mode the server did not
run."""

PREFIX_MODES: tuple[str, ...] = ("rtc", "inpaint")
"""The execution modes that send the committed prefix."""


def scheduler_mode_of(execution: str) -> SchedulerMode:
    """The :class:`ActionScheduler` mode of an execution mode (:data:`EXECUTION_MODES`)."""
    if execution not in EXECUTION_MODES:
        raise ValueError(f"execution mode {execution!r}: expected one of {EXECUTION_MODES}")
    return "ensemble" if execution == "ensemble" else "latest"


def check_prefix_mode(info: ServerInfo, execution: str) -> None:
    """Raise ValueError unless a server with ``info`` runs ``execution``'s prefix conditioning
    (nothing to check for ``latest`` / ``ensemble``: they send no prefix)."""
    if execution not in PREFIX_MODES:
        return
    served = getattr(info, "prefix_mode", "")
    if served != execution:
        said = f"serves prefix mode {served!r}" if served else "does not say its prefix mode"
        raise ValueError(
            f"execution mode {execution!r}: server {info.server_id} {said}; start it with "
            f"--prefix-mode {execution} (protocol 1.2)"
        )


def prefixed_observation(
    obs: Observation,
    scheduler: ActionScheduler,
    delay: DelayEstimator,
    now_ns: int | None = None,
    time_scale: float = 1.0,
) -> Observation:
    """``obs`` carrying the committed prefix (protocol 1.2, real-time chunking): the actions
    ``scheduler`` will execute from the moment ``obs`` was captured until a chunk answering
    it can arrive, ``delay.estimate_s()`` later, which the scheduler then commits to
    executing. ``obs`` unchanged when nothing is scheduled then. The one implementation
    behind ``PolicyClient.with_prefix`` and ``GrpcPolicyClient.with_prefix``.

    ``now_ns``: the capture moment on the scheduler's clock (default ``obs.capture_time_ns``:
    the scheduler runs on the capture clock, as on a robot). A scheduler on another clock
    (a simulation's) gives it, and ``time_scale``, its seconds per wall second (the
    real-time factor: a wall-clock round trip of L costs it L * time_scale); the prefix is
    moved onto ``obs``'s clock (its steps keep ``dt``), where the server expects it."""
    if time_scale <= 0:
        raise ValueError(f"time_scale: {time_scale} must be positive")
    now = obs.capture_time_ns if now_ns is None else now_ns
    prefix = scheduler.commit_prefix(now, delay.estimate_s() * time_scale)
    if prefix is None:
        return obs
    shift = obs.capture_time_ns - now
    if shift:
        prefix = prefix.model_copy(update={"start_time_ns": max(0, prefix.start_time_ns + shift)})
    return obs.model_copy(update={"committed_prefix": prefix})
