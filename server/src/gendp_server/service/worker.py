"""The inference worker: one thread that serves waiting robots in batches.

zenoh's callback threads only decode, check and enqueue; everything that touches the
model runs here. Each loop takes every robot that has something waiting (``infer``
queries first, then the newest streamed frame of each robot, at most ``max_batch``, round
robin: the robot served longest ago first), answers ``stale`` instead of serving a frame
that has grown older than ``max_obs_age_s`` while it waited, computes the fields of the
frames that do not have them yet in one batch, runs one batched policy step and hands each
robot its chunk through the job's ``reply_to`` (the transport it came from). When a batch
fails, its robots are retried one by one; after the batched forward every robot's own steps
(chunk build, encode, delivery) are isolated, so one robot's bad frame or failure never
costs the others theirs. An optional filter (replica ownership) decides, when a job is
taken and before anything is sent, whether this server serves it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from gendp_protocols.errors import INFERENCE_FAILED, NOT_READY, ProtocolError
from gendp_protocols.messages import ActionChunk, Error, FieldsDebug
from gendp_server.policy.prefix import PrefixConditioning, PrefixTarget, align_prefix
from gendp_server.service.logs import log_event
from gendp_server.service.metrics import ServiceMetrics
from gendp_server.service.pipeline import Pipeline, PipelineSpec
from gendp_server.service.sessions import Frame, ReplyTo, RobotSession, SessionRegistry
from gendp_server.service.validation import check_stale

INT64_MAX = 2**63 - 1
"""Largest time a chunk may carry (msgpack and protobuf int64)."""

log = logging.getLogger("gendp_server.service.worker")


@dataclass(eq=False)
class Job:
    """One robot's step: its frame, the history sampled for it and where the answer goes."""

    session: RobotSession
    frame: Frame
    mode: Literal["stream", "request"]
    reply_to: ReplyTo | None
    """Taken from the frame (:meth:`Frame.take_reply`); None when nobody waits (tests)."""
    history: list[Frame] = field(default_factory=list)
    error: str | None = None
    prefix: PrefixTarget | None = None
    """The frame's committed prefix on the chunk's grid, when the pipeline honours it."""
    episode_id: str = field(init=False)
    """The robot's episode when the job was made (the session may move on meanwhile)."""

    def __post_init__(self) -> None:
        self.episode_id = self.session.episode_id


def noise_key(job: Job) -> str:
    """What a chunk's sampling noise is seeded by: the robot, its episode and the frame
    answered, so a rerun of the same episode gets the same noise whatever else the server
    is doing."""
    return noise_key_of(job.session.robot_id, job.episode_id, job.frame.seq)


def noise_key_of(robot_id: str, episode_id: str, seq: int) -> str:
    """The noise key of frame ``seq`` of ``robot_id``'s episode ``episode_id``."""
    return f"{robot_id}/{episode_id}/{seq}"


@dataclass(frozen=True)
class WorkerConfig:
    """How the worker batches and stamps chunks."""

    max_batch: int = 8
    """Most robots served by one batched forward."""
    action_offset_s: float = 0.0
    """A chunk's start time = the frame's capture time + this."""
    chunk_expiry_s: float = 1.0
    """A chunk expires this long after its start."""
    debug_fields: bool = False
    """Publish each chunk's FieldsDebug (through ``publish_fields``)."""
    batch_window_s: float = 0.0
    """Wait up to this long for robots about to send (0: serve at once)."""
    max_obs_age_s: float | None = None
    """A frame older than this when taken is answered ``stale`` (None: never)."""
    inject_delay_s: float = 0.0
    """Experiments: each chunk is sent this long after it is built, by a timer thread
    (:class:`DelayedReplies`), while the worker serves on (0: sent at once)."""


class DelayedReplies:
    """Sends chunks ``delay_s`` after they are handed in, in order, from one daemon thread
    (the injected delay of :attr:`WorkerConfig.inject_delay_s`). ``stop`` sends what is
    still held at once, so no reply is lost when the server stops."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self._held: deque[tuple[float, ReplyTo, ActionChunk]] = deque()
        self._cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="gendp-delayed", daemon=True)
        self._thread.start()

    def send(self, reply_to: ReplyTo, chunk: ActionChunk) -> None:
        with self._cond:
            self._held.append((time.monotonic() + self.delay_s, reply_to, chunk))
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._held and not self._stop:
                    self._cond.wait()
                if not self._held:
                    return
                due, reply_to, chunk = self._held[0]
                left = due - time.monotonic()
                if left > 0 and not self._stop:
                    self._cond.wait(left)
                    continue
                self._held.popleft()
            try:
                reply_to.chunk(chunk)
            except Exception as e:  # this robot's chunk only, answered with an Error
                log.exception("delayed_delivery_failed")
                err = Error(
                    code=INFERENCE_FAILED,
                    field="deliver",
                    message=f"deliver failed: {type(e).__name__}: {e}",
                    robot_id=chunk.robot_id,
                    seq=chunk.obs_seq,
                    server_id=chunk.server_id,
                    episode_id=chunk.episode_id,
                )
                try:
                    reply_to.error(err)
                except Exception:
                    log.exception("error_delivery_failed")

    def stop(self, timeout_s: float = 5.0) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout_s)


JobFilter = Callable[[Job, Literal["take", "chunk", "error"]], bool]
"""``serves(job, stage)``: False when this server must not serve or answer ``job`` (replica
ownership): at ``take`` the job is dropped, at ``chunk`` / ``error`` nothing is sent."""


class InferenceWorker:
    def __init__(
        self,
        pipeline: Pipeline,
        registry: SessionRegistry,
        metrics: ServiceMetrics,
        server_id: str,
        config: WorkerConfig,
        serves: JobFilter | None = None,
        publish_fields: Callable[[FieldsDebug], None] | None = None,
    ) -> None:
        self.pipeline = pipeline
        self.config = config
        self.spec: PipelineSpec = pipeline.spec
        self.registry = registry
        self.metrics = metrics
        self.server_id = server_id
        self.serves = serves
        self.publish_fields = publish_fields
        self.max_batch = config.max_batch
        self.batch_window_s = config.batch_window_s
        self.offset_ns = int(round(config.action_offset_s * 1e9))
        self.expiry_ns = int(round(config.chunk_expiry_s * 1e9))
        self.max_obs_age_s = config.max_obs_age_s
        self.prefix: PrefixConditioning | None = getattr(pipeline, "prefix", None)
        """How the pipeline honours committed prefixes (None or ``none``: it does not)."""
        self.seeded_noise: bool = bool(getattr(pipeline, "seeded_noise", False))
        """The pipeline seeds each chunk's noise from its request (``noise_keys=``)."""
        self.delayed = DelayedReplies(config.inject_delay_s) if config.inject_delay_s > 0 else None
        self.requests: deque[Job] = deque()
        self._stale: list[tuple[Job, ProtocolError]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="gendp-inference", daemon=True)

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        self._thread.start()

    def submit_request(self, session: RobotSession, frame: Frame) -> Job:
        """Queue an admitted request (its frame carries the reply); returns its job."""
        job = Job(session, frame, "request", frame.take_reply())
        with self.registry.cond:
            self.requests.append(job)
            self.registry.cond.notify_all()
        return job

    def cancel(self, job: Job) -> bool:
        """Withdraw a request not taken yet; False when it is already being served."""
        with self.registry.cond:
            try:
                self.requests.remove(job)
            except ValueError:
                return False
        return True

    def stop(self, timeout_s: float = 30.0) -> None:
        """Finish the batch in progress, answer waiting queries with ``not_ready``, stop."""
        with self.registry.cond:
            self._stop = True
            self.registry.cond.notify_all()
        self._thread.join(timeout_s)
        with self.registry.cond:
            left = list(self.requests)
            self.requests.clear()
        for job in left:
            self._fail(job, NOT_READY, "", "server is stopping")
        if self.delayed is not None:
            self.delayed.stop()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------------ loop
    def _take_jobs(self) -> list[Job]:
        """Up to ``max_batch`` jobs, one per robot, requests first, each group round robin;
        frames that went stale while waiting are set aside (``_stale``) to be answered.
        Call with ``registry.cond`` held."""
        jobs: list[Job] = []
        robots: set[str] = set()
        now_ns = time.time_ns()
        order = sorted(self.requests, key=lambda j: j.session.last_served_ns)  # stable
        for job in order:
            if len(jobs) >= self.max_batch:
                break
            if job.session.robot_id in robots or job.session.busy:
                continue
            self.requests.remove(job)
            if self._went_stale(job, now_ns):
                continue
            job.session.busy = True
            job.session.last_served_ns = now_ns
            robots.add(job.session.robot_id)
            jobs.append(job)
        while len(jobs) < self.max_batch:
            taken = self.registry.take_pending(self.max_batch - len(jobs), robots)
            if not taken:
                break
            for session, frame in taken:
                robots.add(session.robot_id)
                job = Job(session, frame, "stream", frame.take_reply())
                if self._went_stale(job, now_ns):
                    session.busy = False
                else:
                    jobs.append(job)
        if self.serves is None:
            return jobs
        kept = [j for j in jobs if self.serves(j, "take")]
        if len(kept) < len(jobs):
            dropped = [j.session.robot_id for j in jobs if j not in kept]
            for r in dropped:
                self.registry.sessions[r].busy = False
            self.registry.cond.notify_all()
        return kept

    def _went_stale(self, job: Job, now_ns: int) -> bool:
        if self.max_obs_age_s is None:
            return False
        try:
            check_stale(job.frame.capture_time_ns, self.max_obs_age_s, now_ns)
        except ProtocolError as e:
            self._stale.append((job, e))
            return True
        return False

    def _answer_stale(self) -> None:
        with self.registry.cond:
            stale, self._stale = self._stale, []
        for job, e in stale:
            self.metrics.frames_dropped.labels("stale").inc()
            log_event(
                log,
                "stale_when_taken",
                logging.WARNING,
                robot_id=job.session.robot_id,
                seq=job.frame.seq,
                detail=e.detail,
            )
            self._fail(job, e.code, e.field, e.detail)

    def _wait_for_batch(self) -> None:
        """With a batch window: when a frame is waiting and other robots that stream are
        about to send theirs, wait up to ``batch_window_s`` so that one forward serves them
        all. Call with ``registry.cond`` held."""
        if self.batch_window_s <= 0:
            return
        deadline = time.monotonic() + self.batch_window_s
        slack_ns = self.batch_window_s * 1e9
        while not self._stop:
            now_ns = time.time_ns()
            sessions = [s for s in self.registry.sessions.values() if not s.busy]
            waiting = sum(1 for s in sessions if s.pending is not None) + len(self.requests)
            coming = sum(
                1 for s in sessions if s.pending is None and s.expected_soon(now_ns, slack_ns)
            )
            left = deadline - time.monotonic()
            if waiting == 0 or coming == 0 or waiting >= self.max_batch or left <= 0:
                return
            self.registry.cond.wait(left)

    def _run(self) -> None:
        last_expire = time.monotonic()
        while True:
            with self.registry.cond:
                jobs: list[Job] = []
                while not self._stop:
                    self._wait_for_batch()
                    jobs = self._take_jobs()
                    if jobs or self._stale:
                        break
                    self.registry.cond.wait(timeout=1.0)
                    if time.monotonic() - last_expire > 1.0:
                        break
                stopping = self._stop and not jobs
            self._answer_stale()
            if stopping:
                return
            if time.monotonic() - last_expire > 1.0:
                last_expire = time.monotonic()
                gone = self.registry.expire_idle(time.time_ns())
                for r in gone:
                    log_event(log, "session_expired", robot_id=r)
                    try:
                        self.metrics.history_bytes.remove(r)
                    except KeyError:
                        pass
                self.metrics.sessions.set(len(self.registry))
            if not jobs:
                continue
            try:
                self._serve(jobs)
            except Exception:  # never let the worker die
                log.exception("batch_failed_unexpectedly")
                for job in jobs:
                    self._fail(job, INFERENCE_FAILED, "", "internal error while serving")
            finally:
                self.registry.release([j.session.robot_id for j in jobs])

    # ------------------------------------------------------------------ one batch
    def _serve(self, jobs: list[Job]) -> None:
        start_ns = time.time_ns()
        spec = self.spec
        for job in jobs:
            job.history = job.session.history_for(job.frame, spec.obs_horizon, spec.obs_interval_s)
        t0 = time.perf_counter()
        self._compute_fields(jobs)
        t1 = time.perf_counter()
        live = [j for j in jobs if j.error is None]
        for job in live:
            self._align_prefix(job)
        actions = self._predict(live)
        t2 = time.perf_counter()
        fields_ms, policy_ms = (t1 - t0) * 1e3, (t2 - t1) * 1e3
        self.metrics.batch_size.observe(len(live))
        self.metrics.stage_seconds.labels("fields").observe(t1 - t0)
        self.metrics.stage_seconds.labels("policy").observe(t2 - t1)
        timings = {"fields": fields_ms, "policy": policy_ms, "batch_size": float(len(live))}
        for job in jobs:
            self.metrics.history_bytes.labels(job.session.robot_id).set(job.session.history_bytes())
        for job, pred in zip(live, actions):
            if job.error is not None:
                continue
            try:
                self._deliver(job, pred, start_ns, timings)
            except Exception as e:  # this robot's chunk only; the others still get theirs
                field_name = e.field if isinstance(e, ProtocolError) else "deliver"
                self._job_failed(job, "deliver", e, field_name)

    def _align_prefix(self, job: Job) -> None:
        """Put the frame's committed prefix on its chunk's grid (horizon step
        ``obs_horizon - 1`` is the chunk's first action, at capture time + offset)."""
        prefix, job.frame.prefix = job.frame.prefix, None  # the history keeps none
        if prefix is None or self.prefix is None or self.prefix.mode == "none":
            return
        spec = self.spec
        job.prefix = align_prefix(
            prefix,
            job.frame.capture_time_ns + self.offset_ns,
            spec.dt,
            spec.horizon,
            spec.obs_horizon - 1,
            self.prefix.decay_steps,
        )

    def _deliver(
        self, job: Job, pred: np.ndarray, start_ns: int, timings: dict[str, float]
    ) -> None:
        """Build, encode and send one robot's chunk (and its FieldsDebug)."""
        spec = self.spec
        s = spec.obs_horizon - 1
        frame = job.frame
        queue_ms = (start_ns - frame.received_ns) * 1e-6
        self.metrics.stage_seconds.labels("queue").observe(max(queue_ms, 0.0) * 1e-3)
        start_time = frame.capture_time_ns + self.offset_ns
        if start_time + self.expiry_ns > INT64_MAX:
            raise ProtocolError(
                "capture_time_ns",
                f"capture time {frame.capture_time_ns} puts the chunk's start and expiry "
                "beyond int64 nanoseconds",
            )
        total_ms = (time.time_ns() - frame.received_ns) * 1e-6
        chunk = ActionChunk(
            robot_id=job.session.robot_id,
            episode_id=job.episode_id,
            obs_seq=frame.seq,
            obs_capture_time_ns=frame.capture_time_ns,
            start_time_ns=start_time,
            dt=spec.dt,
            actions=np.ascontiguousarray(pred[s:], dtype=np.float32),
            action_space=spec.action_space,
            expires_time_ns=start_time + self.expiry_ns,
            server_id=self.server_id,
            prefix_steps=0 if job.prefix is None else int(job.prefix.frozen[s:].sum()),
            timings={
                "decode": frame.decode_ms,
                "queue": queue_ms,
                **timings,
                "server_total": total_ms,
                **({"injected_delay": self.config.inject_delay_s * 1e3} if self.delayed else {}),
            },
        )
        tp = time.perf_counter()
        if self.serves is not None and not self.serves(job, "chunk"):
            return
        if job.reply_to is not None and self.delayed is not None:
            self.delayed.send(job.reply_to, chunk)
        elif job.reply_to is not None:
            job.reply_to.chunk(chunk)
        publish = self.publish_fields if self.config.debug_fields else None
        if publish is not None and frame.features is not None:
            f = frame.features
            publish(
                FieldsDebug(
                    robot_id=job.session.robot_id,
                    obs_seq=frame.seq,
                    capture_time_ns=frame.capture_time_ns,
                    points=np.ascontiguousarray(f.points, dtype=np.float32),
                    semantic=np.ascontiguousarray(f.semantic, dtype=np.float32),
                    channels=list(spec.channels),
                ),
            )
        self.metrics.stage_seconds.labels("publish").observe(time.perf_counter() - tp)
        self.metrics.stage_seconds.labels("total").observe(
            (time.time_ns() - frame.received_ns) * 1e-9
        )
        self.metrics.chunks_published.labels(job.mode).inc()

    def _compute_fields(self, jobs: list[Job]) -> None:
        needed: list[Frame] = []
        seen: set[int] = set()
        for job in jobs:
            for f in job.history:
                if f.features is None and id(f) not in seen:
                    seen.add(id(f))
                    needed.append(f)
        if not needed:
            return
        try:
            self._fields_for(needed)
            return
        except Exception as e:
            if len(jobs) == 1:
                self._job_failed(jobs[0], "fields", e)
                return
        for job in jobs:  # isolate the robot whose frame breaks the batch
            try:
                self._fields_for([f for f in job.history if f.features is None])
            except Exception as e:
                self._job_failed(job, "fields", e)

    def _fields_for(self, frames: list[Frame]) -> None:
        frames = list({id(f): f for f in frames}.values())
        if not frames:
            return
        observations = [f.obs for f in frames]
        if any(o is None for o in observations):
            raise RuntimeError("a history frame lost its observation before its fields")
        features = self.pipeline.compute_frames(observations)  # type: ignore[arg-type]
        if len(features) != len(frames):
            raise RuntimeError(f"fields returned {len(features)} results for {len(frames)} frames")
        for f, feat in zip(frames, features):
            f.features = feat
            f.obs = None  # the images are not needed any more

    def _predict(self, jobs: list[Job]) -> list[np.ndarray]:
        if not jobs:
            return []
        try:
            out = self._policy_step(jobs)
            return list(self._check_actions(out, len(jobs)))
        except Exception as e:
            if len(jobs) == 1:
                self._job_failed(jobs[0], "policy", e)
                return [np.empty(0)]
        results = []
        for job in jobs:
            try:
                out = self._policy_step([job])
                results.append(self._check_actions(out, 1)[0])
            except Exception as e:
                self._job_failed(job, "policy", e)
                results.append(np.empty(0))
        return results

    def _policy_step(self, jobs: list[Job]) -> np.ndarray:
        histories = [[f.features for f in j.history] for j in jobs]
        kwargs: dict[str, Any] = {}
        if any(j.prefix is not None for j in jobs):
            kwargs["prefixes"] = [j.prefix for j in jobs]
        if self.seeded_noise:
            kwargs["noise_keys"] = [noise_key(j) for j in jobs]
        return self.pipeline.predict(histories, **kwargs)  # type: ignore[arg-type]

    def _check_actions(self, out: np.ndarray, n: int) -> np.ndarray:
        want = (n, self.spec.horizon, self.spec.action_dim)
        if out.shape != want:
            raise RuntimeError(f"policy returned actions of shape {out.shape}, expected {want}")
        if not np.isfinite(out).all():
            raise RuntimeError("policy returned NaN or infinite actions")
        return out

    def _job_failed(self, job: Job, stage: str, e: Exception, field_name: str = "") -> None:
        job.error = stage
        self.metrics.inference_failures.inc()
        log_event(
            log,
            "inference_failed",
            logging.ERROR,
            robot_id=job.session.robot_id,
            seq=job.frame.seq,
            stage=stage,
            error=f"{type(e).__name__}: {e}",
        )
        self._fail(
            job,
            INFERENCE_FAILED,
            field_name or stage,
            f"{stage} failed: {type(e).__name__}: {e}",
        )

    def _fail(self, job: Job, code: str, field_name: str, message: str) -> None:
        err = Error(
            code=code,
            field=field_name,
            message=message,
            robot_id=job.session.robot_id,
            seq=job.frame.seq,
            server_id=self.server_id,
            episode_id=job.episode_id,
        )
        if job.reply_to is None or (self.serves is not None and not self.serves(job, "error")):
            return
        try:
            job.reply_to.error(err)
        except Exception:
            log.exception("error_delivery_failed")
