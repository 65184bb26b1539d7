"""The long-running policy server: a transport-neutral core and its frontends.

:func:`build_service` makes a :class:`PolicyServer` from its settings. Start-up: the zenoh
frontend opens the session and the info queryable, the gRPC frontend its port (state
``starting``, health ``NOT_SERVING``); the pipeline is loaded and warmed up (``warming``:
first-inference costs are paid here, not on a robot's first frame); then the core is
built: the robots' :class:`~gendp_server.service.sessions.SessionRegistry`, the
:class:`~gendp_server.service.intake.Intake` (admission for every transport) and the
:class:`~gendp_server.service.worker.InferenceWorker` (with replica ownership as its one
filter), and the frontends start taking frames (``ready``). :meth:`PolicyServer.stop`
(``stopping``) stops intake, lets the worker finish the batch in progress, withdraws the
liveliness token and closes the frontends. A robot's transport claim
(:class:`~gendp_server.service.transport_claims.TransportClaims`) ends when the frontend
holding it reports the robot gone (zenoh token deleted, last gRPC stream closed).

The frontends (:mod:`~gendp_server.service.frontends.zenoh`,
:mod:`~gendp_server.service.frontends.grpc`) turn their transport's messages into intake
calls and ``reply_to`` objects; the worker answers each frame through its ``reply_to``.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Literal

from gendp_client.session import SessionConfig
from gendp_protocols.keys import Keys
from gendp_protocols.messages import Observation, ServerInfo, ServerState
from gendp_protocols.synthetic import table_observation
from gendp_server.service.config import ServerSettings
from gendp_server.service.frontends.grpc import GrpcFrontend
from gendp_server.service.frontends.zenoh import ZenohFrontend
from gendp_server.service.intake import Intake, IntakeLimits
from gendp_server.service.logs import log_event
from gendp_server.service.metrics import ServiceMetrics
from gendp_server.service.pipeline import Pipeline, PipelineSpec
from gendp_server.service.replicas import ReplicaSet
from gendp_server.service.sessions import SessionRegistry
from gendp_server.service.transport_claims import TransportClaims
from gendp_server.service.worker import InferenceWorker, Job, WorkerConfig

log = logging.getLogger("gendp_server.service")


def build_service(settings: ServerSettings, pipeline: Pipeline | None = None) -> PolicyServer:
    """The server of ``settings`` (not started). ``pipeline`` may be given (tests,
    benchmarks); otherwise it is loaded from ``settings.checkpoint`` during start."""
    return PolicyServer(settings, pipeline)


def worker_config(settings: ServerSettings, spec: PipelineSpec) -> WorkerConfig:
    """The worker's settings, with the checkpoint's action offset and expiry as defaults."""
    offset = settings.action_offset_s
    return WorkerConfig(
        max_batch=settings.max_batch,
        action_offset_s=spec.action_offset_s if offset is None else offset,
        chunk_expiry_s=settings.chunk_expiry_s or spec.n_action_steps * spec.dt,
        debug_fields=settings.debug_fields,
        batch_window_s=settings.batch_window_s,
        max_obs_age_s=settings.max_obs_age_s,
        inject_delay_s=settings.inject_delay_ms * 1e-3,
    )


def warmup_observation(spec: PipelineSpec, seq: int = 0) -> Observation:
    """A synthetic frame of the expected cameras and size (a table top in depth)."""
    return table_observation(
        spec.cameras, *spec.image_size, seq=seq, robot_id="warmup", episode_id="warmup"
    )


class PolicyServer:
    """One server process: the frontends of ``settings`` around the core (see the module
    docstring). Prefer :func:`build_service`."""

    def __init__(self, settings: ServerSettings, pipeline: Pipeline | None = None) -> None:
        self.settings = settings
        self.keys = Keys(settings.key_prefix)
        self.server_id = settings.server_id
        self.metrics = ServiceMetrics(settings.server_id)
        self.metrics.inject_delay.set(settings.inject_delay_ms * 1e-3)
        self.pipeline = pipeline
        self.started_time_ns = time.time_ns()
        self._state: ServerState = "starting"
        self._stopped = False
        self._stop_lock = threading.Lock()
        self.zenoh = (
            ZenohFrontend(self._session_config(), self.keys, self.server_id, self.info)
            if settings.zenoh_enabled
            else None
        )
        self.grpc = (
            GrpcFrontend(settings, self.metrics, self.info)
            if settings.grpc_port is not None
            else None
        )
        self.claims = TransportClaims(settings.session_idle_s)
        """Which transport (zenoh or gRPC) holds each robot id: one at a time."""
        self.registry: SessionRegistry | None = None
        self.intake: Intake | None = None
        self.worker: InferenceWorker | None = None
        self.replicas: ReplicaSet | None = None
        """Which robots this replica owns, when ``settings.replicas.enabled``."""

    def _session_config(self) -> SessionConfig:
        st = self.settings
        return st.replicas.session_config(st.zenoh) if st.replicas.enabled else st.zenoh

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> ServerState:
        return self._state

    def _set_state(self, state: ServerState) -> None:
        self._state = state
        self.metrics.set_ready(state == "ready")
        if self.grpc is not None:
            self.grpc.set_state(state)
        log_event(log, "state", state=state, server_id=self.server_id)

    @property
    def spec(self) -> PipelineSpec:
        if self.pipeline is None:
            raise RuntimeError("the pipeline is not loaded yet")
        return self.pipeline.spec

    def info(self) -> ServerInfo:
        counters = self.metrics.counters()
        counters["sessions"] = len(self.registry) if self.registry is not None else 0
        spec = self.pipeline.spec.server_info_fields() if self.pipeline is not None else {}
        prefix = getattr(self.pipeline, "prefix", None)
        prefix_mode = "" if self.pipeline is None else "none" if prefix is None else prefix.mode
        choice = getattr(self.pipeline, "backend", None)
        policy = getattr(self.pipeline, "policy", None)
        steps = getattr(policy, "num_inference_steps", None)
        return ServerInfo(
            policy_backend=choice.backend if choice is not None else "",
            policy_backend_reason=choice.reason if choice is not None else "",
            num_inference_steps=steps if isinstance(steps, int) else 0,
            server_id=self.server_id,
            state=self._state,
            counters=counters,
            started_time_ns=self.started_time_ns,
            prefix_mode=prefix_mode,
            inject_delay_ms=self.settings.inject_delay_ms,
            **spec,
        )

    # ------------------------------------------------------------------ start / stop
    def start(self) -> None:
        st = self.settings
        if self.zenoh is None and self.grpc is None:
            raise ValueError(
                "zenoh_enabled/grpc_port: zenoh and gRPC are both off; nothing to serve"
            )
        self._set_state("starting")
        if self.zenoh is not None:
            self.zenoh.open()
        if self.grpc is not None:
            self.grpc.start()
        if st.metrics_port is not None:
            port = self.metrics.serve_http(st.metrics_port, st.metrics_addr)
            log_event(log, "metrics_endpoint", port=port, addr=st.metrics_addr)
        if st.torch_threads is not None:
            import torch

            torch.set_num_threads(st.torch_threads)
        if self.pipeline is None:
            self.pipeline = self._load_pipeline()
        self._report_backend()
        self._set_state("warming")
        self._warm_up()
        self._build_core(self.pipeline.spec)
        assert self.intake is not None and self.worker is not None
        self.worker.start()
        if self.zenoh is not None:
            accept = self.replicas.accept if self.replicas is not None else None
            self.zenoh.serve(
                self.intake,
                self.worker,
                st.streaming,
                st.request,
                accept,
                robot_gone=lambda robot_id: self._release(robot_id, "zenoh", "token_gone"),
            )
        if self.grpc is not None:
            self.grpc.serve(
                self.intake,
                self.worker,
                stream_closed=lambda robot_id: self._release(robot_id, "grpc", "stream_closed"),
            )
        self._set_state("ready")
        log_event(
            log,
            "ready",
            server_id=self.server_id,
            streaming=st.streaming,
            request=st.request,
            zenoh_listen=st.zenoh.listen,
            zenoh_connect=st.zenoh.connect,
            metrics_port=self.metrics.http_port,
            zenoh=st.zenoh_enabled,
            grpc_port=self.grpc.port if self.grpc is not None else None,
        )
        if st.inject_delay_ms > 0:
            log_event(
                log,
                "inject_delay",
                logging.WARNING,
                inject_delay_ms=st.inject_delay_ms,
                detail="experiment setting: every chunk is held this long before it is sent",
            )

    def _load_pipeline(self) -> Pipeline:
        from gendp_server.service.checkpoint_pipeline import CheckpointPipeline

        st = self.settings
        t = time.perf_counter()
        from gendp_server.policy.prefix import PrefixConditioning

        pipeline = CheckpointPipeline.load(
            st.checkpoint,
            st.resolved_device(),
            st.num_inference_steps,
            st.policy_backend,
            prefix=PrefixConditioning(**st.prefix.model_dump()),
            cache_dir=st.cache_dir,
            seed=st.sampler_seed,
            noise=st.sampler_noise,
            fields_backend=st.fields_backend,
        )
        choice = pipeline.backend
        log_event(
            log,
            "checkpoint_loaded",
            checkpoint=str(st.checkpoint),
            policy_backend=choice.backend,
            fields_backend=pipeline.fields_backend.backend,
            num_inference_steps=pipeline.policy.num_inference_steps,
            sampler_noise=st.sampler_noise,
            sampler_seed=st.sampler_seed,
            seconds=round(time.perf_counter() - t, 3),
            **{k: v for k, v in vars(pipeline.spec).items() if k != "channels"},
        )
        return pipeline

    def _report_backend(self) -> None:
        """One ``policy_backend`` event (a warning when ``auto`` fell back to torch on the
        CPU) and the ``gendp_policy_backend`` gauge, for a pipeline that says its backend;
        one ``fields_backend`` event likewise for its learned backbone's runtime."""
        fields = getattr(self.pipeline, "fields_backend", None)
        if fields is not None:
            fell_back = fields.code in ("export_failed", "mismatch")  # asked for, not served
            log_event(
                log,
                "fields_backend",
                logging.WARNING if fell_back else logging.INFO,
                **{k: v for k, v in fields.as_dict().items() if v is not None},
            )
        choice = getattr(self.pipeline, "backend", None)
        if choice is None:
            return
        self.metrics.set_policy_backend(choice.backend, choice.requested, choice.code)
        fell_back = choice.requested == "auto" and choice.code not in ("matched", "device")
        log_event(
            log,
            "policy_backend",
            logging.WARNING if fell_back else logging.INFO,
            **{k: v for k, v in choice.as_dict().items() if v is not None and v != ()},
        )

    def _build_core(self, spec: PipelineSpec) -> None:
        """Sessions, intake, replica ownership and the worker for the loaded pipeline."""
        assert self.pipeline is not None
        st = self.settings
        self.registry = SessionRegistry(
            spec.obs_horizon,
            spec.obs_interval_s,
            st.session_idle_s,
            max_robots=st.max_robots,
            max_frames=st.history_max_frames,
            max_bytes=st.history_max_bytes,
        )
        self.intake = Intake(
            IntakeLimits.of(st),
            spec,
            self.registry,
            self.metrics,
            self.server_id,
            is_open=lambda: self._state == "ready",
            hooks=[self._claim],
        )
        if st.replicas.enabled and self.zenoh is not None and self.zenoh.session is not None:
            self.replicas = ReplicaSet(
                self.zenoh.session, self.keys, self.server_id, st.replicas, self.metrics
            )
        self.worker = InferenceWorker(
            self.pipeline,
            self.registry,
            self.metrics,
            self.server_id,
            worker_config(st, spec),
            serves=self._serves if self.replicas is not None else None,
            publish_fields=self.zenoh.put_fields if self.zenoh is not None else None,
        )

    def _serves(self, job: Job, stage: Literal["take", "chunk", "error"]) -> bool:
        """Replica ownership, the worker's one filter in front of delivery."""
        assert self.replicas is not None
        if job.reply_to is None:
            return True
        robot = job.session.robot_id
        return self.replicas.serves(robot, job.reply_to.transport, stage, job.frame.seq)

    def _claim(self, obs: Observation, transport: str) -> None:
        self.claims.admit(obs.robot_id, transport)

    def _release(self, robot_id: str, transport: str, reason: str) -> None:
        """The robot left ``transport`` (its zenoh token disappeared, its last gRPC stream
        closed): end its claim if that transport holds it, so that it may come back over
        the other one at once."""
        if self.claims.release(robot_id, transport):
            self.metrics.count("claims_released")
            log_event(log, "claim_released", robot_id=robot_id, transport=transport, reason=reason)

    def _warm_up(self) -> None:
        assert self.pipeline is not None
        n = self.settings.warmup_iterations
        if n == 0:
            return
        spec = self.pipeline.spec
        t = time.perf_counter()
        batches = sorted({1, min(self.settings.max_batch, 2)})
        for i in range(n):
            for b in batches:
                obs = [warmup_observation(spec, seq=i * 10 + j) for j in range(b)]
                feats = self.pipeline.compute_frames(obs)
                self.pipeline.predict([[f] * spec.obs_horizon for f in feats])
        log_event(log, "warmed_up", seconds=round(time.perf_counter() - t, 3), batch_sizes=batches)

    def stop(self) -> None:
        """Stop serving: intake off, finish the current batch, withdraw the token, close."""
        with self._stop_lock:
            if self._stopped:
                return
            self._stopped = True
        self._set_state("stopping")
        if self.grpc is not None:
            self.grpc.stop_intake()
        if self.zenoh is not None:
            self.zenoh.stop_intake()
        if self.worker is not None:
            self.worker.stop()
        if self.zenoh is not None:
            self.zenoh.withdraw_token()
        if self.replicas is not None:
            self.replicas.close()
        if self.zenoh is not None:
            self.zenoh.close()
        if self.grpc is not None:
            self.grpc.stop()
        self.metrics.close()
        log_event(log, "stopped", server_id=self.server_id, counters=self.metrics.counters())

    def __enter__(self) -> PolicyServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
