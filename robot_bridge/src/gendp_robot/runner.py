"""``gendp-robot run``: observations to a policy server, its chunks executed safely.

Threads: capture (one per camera), control (50 Hz, :class:`SafeExecutor`), admission,
and the observation publisher here (every ``obs_interval_s``, newest frames + the arm
state nearest their capture time; sent as a request, as history or not at all as the
request cadence, ``control.requests``, says).
"""

from __future__ import annotations

import dataclasses
import logging
import uuid
from dataclasses import dataclass

import numpy as np
from gendp_client.policy_client import PolicyClient
from gendp_client.scheduling import (
    PREFIX_MODES,
    ActionScheduler,
    ChunkRequests,
    check_prefix_mode,
    scheduler_mode_of,
)
from gendp_protocols.messages import ACTION_SPACES, ServerInfo

from gendp_robot import clock
from gendp_robot.arms.rig import ArmRig
from gendp_robot.cameras.capture import CameraRig, StaleCameraError
from gendp_robot.config import RobotConfig
from gendp_robot.control_loop import LoopTiming
from gendp_robot.estop import EStop
from gendp_robot.executor import SafeExecutor
from gendp_robot.names import check_camera_names
from gendp_robot.observation import make_observation
from gendp_robot.safety import ChunkGate, CommandLimiter, RefusalLog

log = logging.getLogger(__name__)


def build_executor(
    config: RobotConfig,
    rig: ArmRig,
    T_world_base: np.ndarray,
    estop: EStop,
    server_alive=None,
    horizon: int | None = None,
    refusals: RefusalLog | None = None,
    expiry_s: float | None | str = "config",
    tail: int = 0,
) -> SafeExecutor:
    """A SafeExecutor with the configured safety limits and scheduler (joint chunks).

    ``horizon``: the actions of each chunk executed; ``tail``: up to this many more kept
    for a late next chunk (``control.execute_tail``; gendp_client.ActionScheduler).
    ``expiry_s``: "config" takes ``safety.chunk_expiry_s``; None disables the staleness
    check (for trusted local trajectories such as a replay).
    """
    refusals = refusals or RefusalLog()
    tail = tail if config.control.execute_tail and horizon is not None else 0
    scheduler = ActionScheduler(
        mode=scheduler_mode_of(config.control.scheduler_mode),
        expiry_s=config.safety.chunk_expiry_s if expiry_s == "config" else expiry_s,
        action_space="joint_pos",
        action_dim=rig.dim,
        horizon=horizon,
        tail=tail,
    )
    return SafeExecutor(
        rig,
        scheduler,
        ChunkGate(config.safety, T_world_base, refusals),
        CommandLimiter(config.safety, len(config.arms), T_world_base),
        refusals,
        estop,
        rate_hz=config.control.rate_hz,
        server_alive=server_alive,
        horizon=None if horizon is None else horizon + tail,
        control=config.control,
        safety=config.safety,
    )


@dataclass
class RunSummary:
    server: ServerInfo
    observations: int
    chunks_received: int
    chunks_admitted: int
    executed_ticks: int
    refusals: dict[str, int]
    holds: dict[str, int]
    timing: LoopTiming
    torque_disabled: bool
    hardware_fault: str | None = None
    stale_camera_skips: int = 0
    frame_uses: dict[str, int] | None = None
    """Request cadence (``control.requests = cadence``): frames sent as requests, as
    history, and not sent."""
    latency_ms: dict[str, float] | None = None
    """Frame -> chunk (the observation's newest camera frame to its chunk's arrival):
    ``p50``, ``p90``, ``max`` over the run's chunks."""
    frame_age_ms: dict[str, float] | None = None
    """How old the newest camera frame of each request was when it was published (the
    cameras' share of ``latency_ms``): ``p50``, ``p90``, ``max``."""
    tail_ticks: int = 0
    """Ticks that executed a chunk's tail while the next chunk was late (instead of
    holding; ``control.execute_tail``)."""
    execution: str = "latest"
    """``control.scheduler_mode``: how chunks were executed (rtc / inpaint: real-time
    chunking)."""
    prefixes: dict[str, float] | None = None
    """rtc / inpaint: ``sent`` (requests carrying a committed prefix), ``committed_steps``
    (mean actions per prefix), ``delay_estimate_ms`` (mean delay the prefixes were cut to),
    ``chunks_with_prefix`` (chunks the server conditioned on one) and ``prefix_steps``
    (mean steps it froze to the prefix in those)."""

    def to_json(self) -> dict:
        """JSON-able: the counts, the loop's timing, and which server and policy ran."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["timing"] = dataclasses.asdict(self.timing)
        out["server"] = {
            "server_id": self.server.server_id,
            "policy_name": self.server.policy_name,
            "action_space": self.server.action_space,
        }
        return out


class PolicyRunner:
    def __init__(
        self,
        config: RobotConfig,
        rig: ArmRig,
        cameras: CameraRig,
        client: PolicyClient,
        T_world_base: np.ndarray,
        estop: EStop,
    ) -> None:
        self.config = config
        self.rig = rig
        self.cameras = cameras
        self.client = client
        self.T_world_base = T_world_base
        self.estop = estop
        self.episode_id = f"{config.robot_id}-run-{uuid.uuid4().hex[:8]}"
        self.executor: SafeExecutor | None = None
        self.observations = 0
        self.chunks_received = 0
        self.latency_ms: list[float] = []
        self.frame_age_ms: list[float] = []
        self.requests: ChunkRequests | None = None
        self.server_errors = 0
        self.stale_camera_skips = 0
        self.with_prefix = config.control.scheduler_mode in PREFIX_MODES
        """rtc / inpaint: requests carry the committed prefix."""
        self.prefix_committed: list[int] = []
        self.prefix_delay_ms: list[float] = []
        self.chunk_prefix_steps: list[int] = []

    def _on_chunk(self, chunk) -> None:
        self.chunks_received += 1
        # frame -> chunk: from the newest camera frame of the observation to its answer
        self.latency_ms.append((clock.time_ns() - chunk.obs_capture_time_ns) / 1e6)
        if self.requests is not None:
            self.requests.answered(chunk.obs_capture_time_ns)
        if self.with_prefix:
            self.chunk_prefix_steps.append(int(chunk.prefix_steps or 0))
        self.executor.submit(chunk)

    def _on_error(self, err) -> None:
        self.server_errors += 1
        log.warning("server error %s on field %r: %s", err.code, err.field, err.message)

    def _check_server(self, info: ServerInfo) -> None:
        ours = [c.name for c in self.config.cameras]
        if info.cameras:
            check_camera_names(ours, list(info.cameras), f"server {info.server_id}")
        sizes = {(c.height, c.width) for c in self.config.cameras}
        if sizes != {tuple(info.image_size)}:
            raise ValueError(
                f"server expects images of (height, width) {tuple(info.image_size)}, "
                f"cameras are configured for {sorted(sizes)}"
            )
        per_arm = ACTION_SPACES[info.action_space]
        if info.action_dim != per_arm * len(self.config.arms):
            raise ValueError(
                f"server action_dim {info.action_dim} ({info.action_space}) does not fit "
                f"{len(self.config.arms)} arms"
            )
        # rtc / inpaint: a server that does not condition on the prefix would send chunks
        # that ignore what the arms are committed to; refuse before moving anything
        check_prefix_mode(info, self.config.control.scheduler_mode)

    def run(self, duration_s: float | None = None, connect_timeout_s: float = 10.0) -> RunSummary:
        info = self.client.connect(connect_timeout_s)
        self._check_server(info)
        log.info(
            "server %s: %s, %s x%d",
            info.server_id,
            info.policy_name,
            info.action_space,
            info.action_dim,
        )
        self.executor = build_executor(
            self.config,
            self.rig,
            self.T_world_base,
            self.estop,
            server_alive=lambda: self.client.server_alive,
            horizon=info.action_horizon,
            tail=max(0, info.chunk_horizon - info.action_horizon),
        )
        self.requests = (
            ChunkRequests.for_server(info) if self.config.control.requests == "cadence" else None
        )
        self.client.on_chunk = self._on_chunk
        self.client.on_error = self._on_error
        self.executor.start()
        interval = observation_interval_s(self.config.control.obs_interval_s, info)
        t_end = None if duration_s is None else clock.monotonic() + duration_s
        next_t = clock.monotonic()
        try:
            while self.executor.running and not self.estop.triggered:
                if t_end is not None and clock.monotonic() >= t_end:
                    break
                try:
                    frames = self.cameras.frames()
                except StaleCameraError as e:
                    # No observation from a stalled camera: the arms hold until it is back.
                    if self.executor.paused is None:
                        log.error("%s: not sending observations, holding the arms", e)
                    self.executor.paused = "camera_stale"
                    self.stale_camera_skips += 1
                    next_t += interval
                    clock.sleep(max(next_t - clock.monotonic(), 0.0))
                    continue
                if self.executor.paused == "camera_stale":
                    log.warning("cameras fresh again: sending observations")
                    self.executor.paused = None
                t_cap = max(f.capture_time_ns for f in frames)
                if self.client.server_alive:
                    use = "request"
                    if self.requests is not None:
                        delay_s = self.client.delay.estimate_s()
                        use = self.requests.use(t_cap, self.executor.scheduler, delay_s)
                    if use != "skip":  # a skipped frame is not assembled at all
                        obs = make_observation(
                            self.config.robot_id,
                            self.episode_id,
                            self.observations,
                            frames,
                            self.executor.state_at(t_cap),
                            self.T_world_base,
                        )
                        if use == "request" and self.with_prefix:
                            obs = self._with_prefix(obs)
                        self.client.publish(obs, history_only=use == "history")
                        if use == "request":  # how old its newest frame was when it left
                            self.frame_age_ms.append((clock.time_ns() - t_cap) / 1e6)
                        self.observations += 1
                next_t += interval
                clock.sleep(max(next_t - clock.monotonic(), 0.0))
            while self.estop.triggered and self.executor.running:
                self.executor.join(0.5)  # the safe stop (a second stop makes it hard)
        finally:
            self.client.on_chunk = None
            self.client.on_error = None
            self.executor.stop()
        return RunSummary(
            server=info,
            observations=self.observations,
            chunks_received=self.chunks_received,
            chunks_admitted=self.executor.admitted,
            executed_ticks=self.executor.executed_ticks,
            refusals=self.executor.refusals.snapshot(),
            holds=self.executor.scheduler.hold_counts(),
            tail_ticks=int(self.executor.scheduler.counters["tail_actions"]),
            timing=self.executor.loop.timing(),
            torque_disabled=self.executor.torque_disabled,
            hardware_fault=self.executor.hardware_fault,
            stale_camera_skips=self.stale_camera_skips,
            frame_uses=None if self.requests is None else dict(self.requests.counts),
            latency_ms=_percentiles(self.latency_ms),
            frame_age_ms=_percentiles(self.frame_age_ms),
            execution=self.config.control.scheduler_mode,
            prefixes=self._prefix_summary(),
        )

    def _with_prefix(self, obs):
        """``obs`` with the committed prefix (real-time chunking): the scheduler runs on the
        cameras' capture clock, so the prefix starts at the observation's capture."""
        estimate_ms = self.client.delay.estimate_s() * 1e3
        obs = self.client.with_prefix(obs, self.executor.scheduler)
        if obs.committed_prefix is not None:
            self.prefix_committed.append(obs.committed_prefix.n_committed)
            self.prefix_delay_ms.append(estimate_ms)
        return obs

    def _prefix_summary(self) -> dict[str, float] | None:
        if not self.with_prefix:
            return None
        with_steps = [k for k in self.chunk_prefix_steps if k > 0]
        return {
            "sent": len(self.prefix_committed),
            "committed_steps": float(np.mean(self.prefix_committed))
            if self.prefix_committed
            else 0.0,
            "delay_estimate_ms": float(np.mean(self.prefix_delay_ms))
            if self.prefix_delay_ms
            else 0.0,
            "chunks_with_prefix": len(with_steps),
            "prefix_steps": float(np.mean(with_steps)) if with_steps else 0.0,
        }


def _percentiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    v = np.asarray(values)
    return {
        "p50": float(np.percentile(v, 50)),
        "p90": float(np.percentile(v, 90)),
        "max": float(v.max()),
    }


def observation_interval_s(config_s: float, info: ServerInfo) -> float:
    """Seconds between the frames the bridge assembles. A policy with a history
    (``obs_horizon`` > 1) was trained on frames ``info.obs_interval_s`` apart, so the bridge
    must capture them that far apart: the server pairs each request with the history frame
    that long before it, and :class:`ChunkRequests` only sends a request once that frame
    went out (at a longer interval none ever does, and no chunk is asked for). Without a
    history the config's ``control.obs_interval_s`` may space them further."""
    if info.obs_horizon > 1:
        if abs(config_s - info.obs_interval_s) > 1e-6:
            log.info(
                "observations every %.3f s, the policy's history interval (control."
                "obs_interval_s %.3f s applies to policies without a history)",
                info.obs_interval_s,
                config_s,
            )
        return info.obs_interval_s
    return max(config_s, info.obs_interval_s)


def wait_for(predicate, timeout_s: float, poll_s: float = 0.01) -> bool:
    deadline = clock.monotonic() + timeout_s
    while clock.monotonic() < deadline:
        if predicate():
            return True
        clock.sleep(poll_s)
    return predicate()
