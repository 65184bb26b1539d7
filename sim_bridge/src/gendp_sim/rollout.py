"""Episode rollouts: the scripted expert, or a policy served over zenoh.

Closed loop against a server (``run_policy_episode``), synchronously: the simulation
pauses while the server thinks. Every ``replan_steps`` control steps (default: the span of
a chunk's actions, (n - 1) dt, so the next request is made as the last action is
commanded; fewer overlap the chunks) the bridge renders an observation, stamped with the
wall clock when the frame is ready so the server's freshness check holds (see
:func:`observe_now`), asks the server (``PolicyClient.infer``) and schedules the chunk in
an ``ActionScheduler`` on simulated time: the chunk is moved to the simulated time of its
frame, and each control step executes ``scheduler.action_at(t)`` with ``t`` advancing
``CONTROL_DT`` per step, so overlapping chunks line up (``ensemble`` averages them).
``obs_interval_s`` of simulated time before each request one more observation is
published (wall-clock stamped too, marked ``history_only`` so the server keeps it for its
``obs_horizon`` history and runs no forward for it). ``None`` from the scheduler holds the arm.

Episodes run to the end: a policy gets the task's whole ``max_steps``; success never
stops an episode. The one early end: the strict check (object released and in place)
has held for ``EARLY_END_STEPS`` consecutive control steps with the object at rest
(``early_end=False``, ``gendp-sim eval --no-early-end``: not even then, as a run of
``gendp-robot run`` on the rehearsal's rig lasts its whole ``--duration``).
Then (and at the step limit, or when the expert's script ends) the end state is judged
by ``Task.judge_end_state`` (settle, check, settle, check). GenDP's criterion counts if
it held at any control step. ``steps_to_success`` is the first step of the final run of
steps on which the strict check held.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from gendp_client.scheduling import PREFIX_MODES, check_prefix_mode, scheduler_mode_of
from gendp_protocols.messages import ACTION_SPACES

from gendp_sim.env import SimEnv
from gendp_sim.scene import CONTROL_DT, SUBSTEPS
from gendp_sim.tasks.base import EARLY_END_STEPS

log = logging.getLogger(__name__)


@dataclass
class RolloutResult:
    seed: int
    split: str
    instance_index: int
    success: bool
    """The strict end-state check (``Task.success`` after settling)."""
    steps: int
    frames: list[np.ndarray] = field(default_factory=list)
    """Camera mosaics (H, W*cams, 3) uint8 for the GIF, when recorded."""
    holds: int = 0
    chunks: int = 0
    milestones: list[str] = field(default_factory=list)
    """The task's milestones reached at any control step (in the task's order)."""
    gendp_criterion: bool = False
    """GenDP's criterion held at some control step."""
    steps_to_success: int | None = None
    """First control step of the final run of strict-check steps (None: no success)."""
    ended_early: bool = False
    """The episode ended before its step limit because the strict check held at rest."""
    infer_retries: int = 0
    """Requests answered ``stale`` or timed out and asked again (see :data:`INFER_RETRIES`)."""
    end_checks: dict[str, bool] = field(default_factory=dict)
    """The parts of the strict check on the settled end state (``Task.end_checks``)."""


INFER_RETRIES = 3
"""A ``stale`` reply or a timeout (a crowded server) is retried this many times per
request, with a freshly rendered observation, before the episode fails."""


class _EpisodeChecks:
    """Per control step: milestones reached, GenDP's criterion, the strict-check streak."""

    def __init__(self, env: SimEnv, early_end: bool = True) -> None:
        self.task = env.task
        self.early_end = early_end
        self.seen: set[str] = set()
        self.gendp = False
        self.streak_start: int | None = None
        self.streak = 0
        self.resting_streak = 0

    def update(self, step: int) -> None:
        if len(self.seen) < len(self.task.milestones):
            self.seen |= self.task.reached()
        self.gendp = self.gendp or self.task.gendp_criterion()
        if self.task.success():
            if self.streak_start is None:
                self.streak_start = step
            self.streak += 1
            self.resting_streak = self.resting_streak + 1 if self.task.at_rest() else 0
        else:
            self.streak_start, self.streak, self.resting_streak = None, 0, 0

    @property
    def may_end(self) -> bool:
        """The strict check held at rest for ``EARLY_END_STEPS`` consecutive steps (never,
        without ``early_end``: the episode runs to its step limit)."""
        return self.early_end and self.resting_streak >= EARLY_END_STEPS

    def ordered(self) -> list[str]:
        return [m for m in self.task.milestones if m in self.seen]

    def finish(self, result: RolloutResult) -> RolloutResult:
        """Judge the settled end state and fill the result's checks."""
        result.success = self.task.judge_end_state()
        result.end_checks = self.task.end_checks()
        self.seen |= self.task.reached()
        result.milestones = self.ordered()
        result.gendp_criterion = self.gendp or self.task.gendp_criterion()
        result.steps_to_success = (
            (self.streak_start if self.streak_start is not None else result.steps)
            if result.success
            else None
        )
        return result


def observe_now(env: SimEnv):
    """Render an observation and stamp it (and its camera frames) with the wall time
    at which it is ready. The simulation does not move while it renders, so this is
    the time of the state it shows; rendering (slow on CPU) never ages the frame."""
    return restamp(env.observe(), time.time_ns())


def restamp(obs, t_ns: int):
    """``obs`` and its camera frames with the capture stamp ``t_ns``."""
    cams = [c.model_copy(update={"capture_time_ns": t_ns}) for c in obs.cameras]
    return obs.model_copy(update={"capture_time_ns": t_ns, "cameras": cams})


def mosaic(obs) -> np.ndarray:
    """All camera colours of an observation side by side (H, W * N, 3)."""
    return np.concatenate([c.color for c in obs.cameras], axis=1)


def run_expert_rollout(env: SimEnv, seed: int, split: str, record_every: int = 0) -> RolloutResult:
    """The scripted expert on one seed; ``record_every`` > 0 keeps GIF frames."""
    env.reset(seed, split)
    expert = env.task.expert()
    frames = []
    steps = 0
    checks = _EpisodeChecks(env)
    for t in range(env.task.max_steps):
        try:
            action = next(expert)
        except StopIteration:
            break
        if record_every and t % record_every == 0:
            frames.append(mosaic(env.observe()))
        env.step(action, "ee_pose")
        steps += 1
        checks.update(steps)
    result = RolloutResult(seed, env.split, env.instance_index, False, steps, frames)
    return checks.finish(result)


def run_policy_rollout(
    env: SimEnv,
    client,
    seed: int,
    split: str,
    scheduler_mode: str = "latest",
    infer_timeout_s: float = 30.0,
    record_every: int = 0,
    max_steps: int | None = None,
    replan_steps: int | None = None,
    early_end: bool = True,
) -> RolloutResult:
    """One closed-loop episode against the server ``client`` is connected to.

    ``replan_steps``: control steps between requests; None: the chunk's whole span. Fewer
    steps make consecutive chunks overlap (``scheduler_mode="ensemble"`` averages them,
    ``latest`` switches to the newest)."""
    from gendp_client.scheduling import ActionScheduler

    info = client.info
    if info is None:
        raise RuntimeError("run_policy_rollout: connect the PolicyClient first")
    per_arm = ACTION_SPACES[info.action_space]
    if info.action_dim != per_arm * env.task.n_arms:
        raise ValueError(
            f"server action_dim {info.action_dim} ({info.action_space}) does not fit "
            f"{env.task.n_arms} arm(s) of task {env.task.name} ({per_arm * env.task.n_arms})"
        )
    env.reset(seed, split)
    scheduler = ActionScheduler.for_server(info, mode=scheduler_mode, expiry_s=None, tail=0)
    # a chunk's actions span (n - 1) dt from the observation; the next observation is
    # taken at the last control step inside that span, so no step holds between chunks
    span = max(1, int(max(info.action_horizon - 1, 1) * info.dt / CONTROL_DT + 1e-6))
    if replan_steps is not None and not 1 <= replan_steps <= span:
        raise ValueError(f"replan_steps: {replan_steps}, expected 1..{span} (the chunk's span)")
    replan_steps = replan_steps or span
    history_steps = max(1, round(info.obs_interval_s / CONTROL_DT))
    limit = max_steps or env.task.max_steps
    frames: list[np.ndarray] = []
    holds = chunks = steps = retries = 0
    checks = _EpisodeChecks(env, early_end)
    ended_early = False
    # the scheduler runs on simulated time (the sim pauses while the server infers): each
    # chunk is moved from its frame's wall-clock capture time to the simulated time of
    # that frame, so chunks asked for at different moments line up where they overlap
    step_ns = round(CONTROL_DT * 1e9)
    while steps < limit and not ended_early:
        if info.obs_horizon > 1 and steps == 0:
            client.publish(observe_now(env), history_only=True)
            for _ in range(history_steps):
                _hold_step(env)
                steps += 1
        obs = observe_now(env)
        t_sim = SIM_CLOCK_START_NS + steps * step_ns
        if record_every and (steps // replan_steps) % record_every == 0:
            frames.append(mosaic(obs))
        chunk, retried = _infer_retrying(env, client, obs, infer_timeout_s)
        retries += retried
        scheduler.add(_on_sim_clock(chunk, t_sim))
        chunks += 1
        for k in range(1, replan_steps + 1):
            if steps >= limit:
                break
            action = scheduler.action_at(t_sim + k * step_ns)
            holds += _step_or_hold(env, action, info.action_space)
            steps += 1
            checks.update(steps)
            if checks.may_end:
                ended_early = True
                break
            if info.obs_horizon > 1 and k == replan_steps - history_steps:
                client.publish(observe_now(env), history_only=True)
    result = RolloutResult(
        seed, env.split, env.instance_index, False, steps, frames, holds, chunks,
        ended_early=ended_early, infer_retries=retries,
    )  # fmt: skip
    return checks.finish(result)


def _infer_retrying(env: SimEnv, client, obs, timeout_s: float):
    """``client.infer(obs)``; a ``stale`` reply or a timeout is asked again with a fresh
    observation, at most :data:`INFER_RETRIES` times. Returns (chunk, retries)."""
    from gendp_client.policy_client import ServerError

    for attempt in range(INFER_RETRIES + 1):
        try:
            return client.infer(obs, timeout_s=timeout_s), attempt
        except (ServerError, TimeoutError) as e:
            stale = isinstance(e, TimeoutError) or e.error.code == "stale"
            if not stale or attempt == INFER_RETRIES:
                raise
            log.warning("infer retry %d after %s", attempt + 1, e)
            obs = observe_now(env)
    raise AssertionError("not reached")


SIM_CLOCK_START_NS = 1_000_000_000
"""Simulated time (ns) of an episode's first control step, on the sync rollout's clock."""


def _on_sim_clock(chunk, t_sim_ns: int):
    """``chunk`` with every time moved by the same amount, so that its frame was captured
    at simulated time ``t_sim_ns`` (the start clamped at 0; sync and async rollouts)."""
    shift = t_sim_ns - chunk.obs_capture_time_ns
    return chunk.model_copy(
        update={
            "obs_capture_time_ns": t_sim_ns,
            "start_time_ns": max(0, chunk.start_time_ns + shift),
            "expires_time_ns": None
            if chunk.expires_time_ns is None
            else chunk.expires_time_ns + shift,
        }
    )


def _hold_step(env: SimEnv) -> None:
    """One control step holding every arm's current targets."""
    env.cell.settle(SUBSTEPS)
    env.cell.step_count += 1


def _step_or_hold(env: SimEnv, action: np.ndarray | None, action_space: str) -> int:
    """One control step: the scheduler's action, or a hold when it has none (returns 1)."""
    if action is None:
        _hold_step(env)
        return 1
    env.step(action, action_space)
    return 0


REQUEST_MODES = ("cadence", "every")
"""How an asynchronous rollout asks for chunks (see :func:`run_async_policy_rollout`)."""


@dataclass
class AsyncStats:
    """What an asynchronous episode measured (wall clock)."""

    real_time_factor: float
    """Requested: simulated seconds per wall second."""
    sustained_rtf: float
    """Achieved: simulated time over wall time of the episode (rendering can lag)."""
    latency_ms: list[float] = field(default_factory=list)
    """Frame -> chunk: wall time from an observation's capture to its chunk's arrival."""
    observations: int = 0
    late_steps: int = 0
    """Control steps simulated after their due wall time (the sim fell behind)."""
    execution: str = "latest"
    """The execution mode (:data:`gendp_client.scheduling.EXECUTION_MODES`)."""
    delay_estimate_ms: list[float] = field(default_factory=list)
    """rtc / inpaint: the client's delay estimate (wall ms, p90 of recent round trips) each
    committed prefix was cut to, one per prefix sent."""
    committed_steps: list[int] = field(default_factory=list)
    """rtc / inpaint: committed actions of each prefix sent."""
    prefix_steps: list[int] = field(default_factory=list)
    """``ActionChunk.prefix_steps`` of each chunk received (steps the server froze to the
    prefix; 0 without one)."""
    server_prefix_mode: str = ""
    """The server's ``prefix_mode`` (its info) during the episode."""
    inject_delay_ms: float = 0.0
    """The server's injected delay (its info; experiments)."""
    requests: str = "cadence"
    """``cadence`` (:class:`~gendp_client.scheduling.ChunkRequests`) or ``every`` frame."""
    frame_uses: dict[str, int] = field(default_factory=dict)
    """How many due frames were requests, history frames, and skipped (not rendered)."""
    tail_steps: int = 0
    """Control steps that executed a chunk's tail while the next chunk was late (the
    scheduler's tail; held otherwise)."""

    def summary(self) -> dict:
        """This episode's figures for its log line: mode, latency p50/p90, delay estimate,
        prefix steps, sustained real-time factor."""
        pct = lambda xs, q: round(float(np.percentile(xs, q)), 1) if xs else None  # noqa: E731
        return {
            "execution": self.execution,
            "sustained_rtf": round(self.sustained_rtf, 3),
            "latency_ms_p50": pct(self.latency_ms, 50),
            "latency_ms_p90": pct(self.latency_ms, 90),
            "delay_estimate_ms_median": pct(self.delay_estimate_ms, 50),
            "prefixes_sent": len(self.committed_steps),
            "prefix_steps_total": int(sum(self.prefix_steps)),
            "chunks_with_prefix": sum(1 for k in self.prefix_steps if k > 0),
            "server_prefix_mode": self.server_prefix_mode,
            "inject_delay_ms": self.inject_delay_ms,
            "late_steps": self.late_steps,
            "requests": self.requests,
            "frame_uses": dict(self.frame_uses),
            "tail_steps": self.tail_steps,
        }


def run_async_policy_rollout(
    env: SimEnv,
    client,
    seed: int,
    split: str,
    real_time_factor: float = 1.0,
    execution: str = "latest",
    expiry_s: float | None = 1.0,
    record_every: int = 0,
    max_steps: int | None = None,
    requests: str = "cadence",
    early_end: bool = True,
    tail: bool = True,
) -> tuple[RolloutResult, AsyncStats]:
    """One episode where the world does not wait for the server.

    Control step k is simulated when wall time reaches ``t0 + k * CONTROL_DT /
    real_time_factor``. Every ``info.obs_interval_s`` of simulated time a frame is due;
    with ``requests="cadence"`` (:class:`~gendp_client.scheduling.ChunkRequests`) it is
    rendered and published as a request only when the plan in hand runs low and no
    request is in flight, as ``history_only`` when the observation horizon needs it before
    a request, and not rendered otherwise; ``"every"`` renders and requests with every due
    frame (a forward per frame). Either way the bridge goes on at once.
    Chunks arrive on zenoh's thread (``client.on_chunk``) and go into an
    :class:`ActionScheduler` exactly as on the ALOHA bridge (mode, ``expiry_s``,
    holds). The scheduler runs on the simulated clock: a chunk answering the frame
    captured at simulated time s is re-stamped from s (its offsets kept), so a server
    that takes L wall seconds costs ``L * real_time_factor`` simulated seconds, the
    delay a robot running at that speed would see. At a real-time factor of 1 frames
    carry their wall capture time (the server's freshness check applies as on a robot).
    At any other factor they carry simulated time on the host's epoch (the wall time at
    the episode's start plus the simulated time of the frame), as the rehearsal rig's
    bridge does below real time: the server picks each request's history frames by
    capture time at the policy's ``obs_interval_s``, so wall stamps 1 / factor as far
    apart would drop the history frame from its window and repeat the current one. Such a
    server needs a freshness check as wide as the run's drift (``gendp-server serve
    --max-obs-age-s`` below real time, ``--max-future-skew-s`` above).

    ``tail``: execute the newest chunk's actions past its horizon while the next chunk is
    late (`ActionScheduler`'s tail); False holds instead (as before the tail existed).

    ``execution`` (:data:`EXECUTION_MODES`): ``rtc`` and ``inpaint`` send each frame with
    the committed prefix (``client.with_prefix`` on the simulated clock, the measured
    wall-clock delay scaled by ``real_time_factor``) and need a server whose info says
    that ``prefix_mode`` (ValueError otherwise, before the episode starts).
    """
    from gendp_client.scheduling import ActionScheduler, ChunkRequests, IncompatibleChunk

    info = client.info
    if info is None:
        raise RuntimeError("run_async_policy_rollout: connect the PolicyClient first")
    if real_time_factor <= 0:
        raise ValueError(f"real_time_factor: {real_time_factor} must be positive")
    if requests not in REQUEST_MODES:
        raise ValueError(f"requests: {requests!r} is not one of {', '.join(REQUEST_MODES)}")
    check_prefix_mode(info, execution)
    with_prefix = execution in PREFIX_MODES
    env.reset(seed, split)
    scheduler = ActionScheduler.for_server(
        info, mode=scheduler_mode_of(execution), expiry_s=expiry_s, **({} if tail else {"tail": 0})
    )
    cadence = ChunkRequests.for_server(info) if requests == "cadence" else None
    obs_steps = max(1, round(info.obs_interval_s / CONTROL_DT))
    limit = max_steps or env.task.max_steps
    stats = AsyncStats(
        real_time_factor,
        0.0,
        execution=execution,
        server_prefix_mode=getattr(info, "prefix_mode", ""),
        inject_delay_ms=getattr(info, "inject_delay_ms", 0.0),
        requests=requests,
    )
    # obs seq -> (capture stamp the server saw, sim ns, wall ns when it was ready)
    sent: dict[int, tuple[int, int, int]] = {}
    lock = threading.Lock()
    chunks = [0]
    sim_stamps = real_time_factor != 1.0
    epoch_ns = time.time_ns()

    def sim_ns(step: int) -> int:
        return round(step * CONTROL_DT * 1e9)

    def stamped(obs, step: int):
        """``obs`` with the capture stamp the server sees (see the docstring)."""
        return restamp(obs, epoch_ns + sim_ns(step)) if sim_stamps else obs

    def on_chunk(chunk) -> None:
        arrived = time.time_ns()
        with lock:
            stamp = sent.get(chunk.obs_seq) if chunk.episode_id == env.episode_id else None
        if stamp is None:
            return  # another episode's, or not ours
        capture_ns, s_ns, wall_ns = stamp
        if chunk.obs_capture_time_ns != capture_ns:
            return
        stats.latency_ms.append((arrived - wall_ns) / 1e6)
        stats.prefix_steps.append(int(chunk.prefix_steps or 0))
        if cadence is not None:
            cadence.answered(s_ns)
        try:
            scheduler.add(_on_sim_clock(chunk, s_ns))
            chunks[0] += 1
        except IncompatibleChunk:
            log.warning("async rollout: refused an incompatible chunk")

    previous, previous_now = client.on_chunk, getattr(client, "now_ns", None)
    client.on_chunk = on_chunk
    frames: list[np.ndarray] = []
    holds = steps = 0
    checks = _EpisodeChecks(env, early_end)
    ended_early = False
    t0 = time.monotonic()
    if sim_stamps:  # arrivals on the frames' clock: the delay estimate is simulated time
        client.now_ns = lambda: epoch_ns + round((time.monotonic() - t0) * real_time_factor * 1e9)
    # the delay estimate in simulated seconds: wall seconds x the factor, or as it is when
    # arrivals are stamped on simulated time
    delay_scale = 1.0 if sim_stamps else real_time_factor
    try:
        while steps < limit and not ended_early:
            due = t0 + steps * CONTROL_DT / real_time_factor
            lag = due - time.monotonic()
            if lag > 0:
                time.sleep(lag)
            elif lag < -CONTROL_DT / real_time_factor:
                stats.late_steps += 1
            use = "request"
            if steps % obs_steps == 0 and cadence is not None:
                delay_sim_s = client.delay.estimate_s() * delay_scale
                use = cadence.use(sim_ns(steps), scheduler, delay_sim_s)
            if steps % obs_steps == 0 and use == "history":
                client.publish(stamped(observe_now(env), steps), history_only=True)
                stats.observations += 1
            elif steps % obs_steps == 0 and use == "request":
                obs = observe_now(env)
                wall = obs.capture_time_ns
                obs = stamped(obs, steps)
                if with_prefix:
                    estimate_ms = client.delay.estimate_s() * 1e3
                    obs = client.with_prefix(obs, scheduler, sim_ns(steps), delay_scale)
                    if obs.committed_prefix is not None:
                        stats.delay_estimate_ms.append(estimate_ms)
                        stats.committed_steps.append(obs.committed_prefix.n_committed)
                with lock:
                    sent[obs.seq] = (obs.capture_time_ns, sim_ns(steps), wall)
                client.publish(obs)
                stats.observations += 1
                if record_every and (steps // obs_steps) % record_every == 0:
                    frames.append(mosaic(obs))
            holds += _step_or_hold(env, scheduler.action_at(sim_ns(steps)), info.action_space)
            steps += 1
            checks.update(steps)
            ended_early = checks.may_end
    finally:
        client.on_chunk = previous
        if sim_stamps:
            client.now_ns = previous_now
    stats.sustained_rtf = steps * CONTROL_DT / max(time.monotonic() - t0, 1e-9)
    if cadence is not None:
        stats.frame_uses = dict(cadence.counts)
    stats.tail_steps = int(scheduler.counters["tail_actions"])
    result = RolloutResult(
        seed, env.split, env.instance_index, False, steps, frames, holds, chunks[0],
        ended_early=ended_early,
    )  # fmt: skip
    return checks.finish(result), stats
