"""The long-running policy server: zenoh in, action chunks out.

Start-up: open the zenoh session and the info queryable (state ``starting``), load the
pipeline, warm it up (``warming``: first-inference costs are paid here, not on a robot's
first frame), then declare the observation subscriber, the ``infer`` queryable and the
liveliness token ``{prefix}/alive/servers/{id}`` (``ready``). :meth:`PolicyServer.stop`
(``stopping``) stops intake, lets the worker finish the batch in progress, withdraws the
token and closes the session.

zenoh's callback threads hand each message to the
:class:`~gendp_server.service.intake.Intake` (admission, the same for gRPC) and answer a
refused one with its :class:`Error` (on the errors key of the robot the key names, or as
the query's error reply; a key naming no valid robot is counted and logged); the model
runs in the :class:`~gendp_server.service.worker.InferenceWorker` thread.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
import zenoh
from gendp_client.session import open_session
from gendp_protocols.codec import decode, encode
from gendp_protocols.errors import ProtocolError
from gendp_protocols.keys import Keys
from gendp_protocols.messages import (
    ActionChunk,
    CameraFrame,
    Error,
    FieldsDebug,
    Observation,
    Proprio,
    ServerInfo,
    ServerState,
)
from gendp_server.service.config import ServerSettings
from gendp_server.service.intake import Admitted, Intake, IntakeLimits
from gendp_server.service.logs import log_event
from gendp_server.service.metrics import ServiceMetrics
from gendp_server.service.pipeline import Pipeline, PipelineSpec
from gendp_server.service.replicas import OwnedInferenceWorker, ReplicaSet
from gendp_server.service.sessions import SessionRegistry
from gendp_server.service.transport_claims import TransportClaims
from gendp_server.service.worker import InferenceWorker, Job

log = logging.getLogger("gendp_server.service")


class PolicyServer:
    """One server process. ``pipeline`` may be given (tests, benchmarks); otherwise it is
    loaded from ``settings.checkpoint`` during :meth:`start`."""

    def __init__(self, settings: ServerSettings, pipeline: Pipeline | None = None) -> None:
        self.settings = settings
        self.keys = Keys(settings.key_prefix)
        self.server_id = settings.server_id
        self.metrics = ServiceMetrics(settings.server_id)
        self.pipeline = pipeline
        self.started_time_ns = time.time_ns()
        self._state: ServerState = "starting"
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._token: Any = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._pub_lock = threading.Lock()
        self._stop_lock = threading.Lock()
        self._stopped = False
        self.registry: SessionRegistry | None = None
        self.worker: InferenceWorker | None = None
        self.intake: Intake | None = None
        """Admission for every transport (built once the pipeline is loaded)."""
        self.claims = TransportClaims(settings.session_idle_s)
        """Which transport (zenoh or gRPC) holds each robot id: one at a time."""
        self.grpc: Any = None
        """The :class:`~gendp_server.service.grpc_server.GrpcFrontend` when gRPC is on."""
        self.replicas: ReplicaSet | None = None
        """Which robots this replica owns, when ``settings.replicas.enabled``."""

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
        base: dict[str, Any] = {
            "server_id": self.server_id,
            "state": self._state,
            "counters": counters,
            "started_time_ns": self.started_time_ns,
        }
        if self.pipeline is not None:
            s = self.pipeline.spec
            base.update(
                policy_name=s.policy_name,
                checkpoint_hash=s.checkpoint_hash,
                cameras=list(s.cameras),
                image_size=s.image_size,
                action_space=s.action_space,
                action_dim=s.action_dim,
                obs_horizon=s.obs_horizon,
                obs_interval_s=s.obs_interval_s,
                action_horizon=s.n_action_steps,
                chunk_horizon=s.chunk_horizon,
                dt=s.dt,
                workspace_box=[v for corner in s.workspace_box or () for v in corner],
                workspace_frame=s.workspace_frame if s.workspace_box else "",
            )
        return ServerInfo(**base)

    # ------------------------------------------------------------------ start / stop
    def start(self) -> None:
        st = self.settings
        if not st.zenoh_enabled and st.grpc_port is None:
            raise ValueError(
                "zenoh_enabled/grpc_port: zenoh and gRPC are both off; nothing to serve"
            )
        self._set_state("starting")
        if st.zenoh_enabled:
            replicated = st.replicas.enabled
            self._session = open_session(
                st.replicas.session_config(st.zenoh) if replicated else st.zenoh
            )
            self._declared.append(
                self._session.declare_queryable(
                    self.keys.server_info(self.server_id), self._on_info
                )
            )
        if st.grpc_port is not None:
            from gendp_server.service.grpc_server import GrpcFrontend

            self.grpc = GrpcFrontend(self)
            self.grpc.start()
        if st.metrics_port is not None:
            port = self.metrics.serve_http(st.metrics_port, st.metrics_addr)
            log_event(log, "metrics_endpoint", port=port, addr=st.metrics_addr)
        if st.torch_threads is not None:
            import torch

            torch.set_num_threads(st.torch_threads)
        if self.pipeline is None:
            from gendp_server.service.checkpoint_pipeline import CheckpointPipeline

            t = time.perf_counter()
            self.pipeline = CheckpointPipeline.load(
                st.checkpoint, st.resolved_device(), st.num_inference_steps
            )
            log_event(
                log,
                "checkpoint_loaded",
                checkpoint=str(st.checkpoint),
                seconds=round(time.perf_counter() - t, 3),
                **{k: v for k, v in vars(self.pipeline.spec).items() if k != "channels"},
            )
        self._set_state("warming")
        self._warm_up()
        spec = self.pipeline.spec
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
        offset = st.action_offset_s if st.action_offset_s is not None else spec.action_offset_s
        expiry = st.chunk_expiry_s or spec.n_action_steps * spec.dt
        zenoh_delivery: Any = _ZenohDelivery(self)
        worker_args: tuple[Any, ...] = ()
        worker_cls: Any = InferenceWorker
        if st.replicas.enabled and self._session is not None:
            self.replicas = ReplicaSet(
                self._session, self.keys, self.server_id, st.replicas, self.metrics
            )
            zenoh_delivery = self.replicas.guard_delivery(zenoh_delivery)
            worker_cls, worker_args = OwnedInferenceWorker, (self.replicas,)
        self.worker = worker_cls(
            *worker_args,
            self.pipeline,
            self.registry,
            self.grpc.delivery(zenoh_delivery) if self.grpc else zenoh_delivery,
            self.metrics,
            self.server_id,
            st.max_batch,
            offset,
            expiry,
            st.debug_fields,
            batch_window_s=st.batch_window_s,
            max_obs_age_s=st.max_obs_age_s,
        )
        self.worker.start()
        if st.streaming and self._session is not None:
            self._declared.append(
                self._session.declare_subscriber(self.keys.all_obs(), self._on_obs)
            )
        if st.request and self._session is not None:
            self._declared.append(
                self._session.declare_queryable(self.keys.all_infer(), self._on_infer)
            )
        if self._session is not None:
            self._token = self._session.liveliness().declare_token(
                self.keys.alive_server(self.server_id)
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
        info_q = self._declared[:1]
        for d in self._declared[1:]:
            _undeclare(d)
        if self.worker is not None:
            self.worker.stop()
        if self._token is not None:
            _undeclare(self._token)
            self._token = None
        if self.replicas is not None:
            self.replicas.close()
        for d in info_q:
            _undeclare(d)
        with self._pub_lock:
            for p in self._publishers.values():
                _undeclare(p)
            self._publishers.clear()
        if self._session is not None:
            self._session.close()
            self._session = None
        if self.grpc is not None:
            self.grpc.stop()
        self.metrics.close()
        log_event(log, "stopped", server_id=self.server_id, counters=self.metrics.counters())

    def __enter__(self) -> PolicyServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ zenoh side
    def put(self, key: str, payload: bytes) -> None:
        session = self._session
        if session is None:
            return
        with self._pub_lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK, express=True
                )
                self._publishers[key] = pub
        pub.put(payload)

    def _claim(self, obs: Observation, transport: str) -> None:
        self.claims.admit(obs.robot_id, transport)

    def put_error(self, error: Error) -> None:
        """Send ``error`` on its robot's errors key (never raises: zenoh callbacks use it)."""
        if not error.robot_id:
            return  # the key named no valid robot: counted and logged by the intake
        try:
            self.put(self.keys.errors(error.robot_id), encode(error))
        except Exception:
            log.exception("error_put_failed")

    def _key_robot(self, key: str, what: str) -> str | None:
        """The robot id the key names, or None when this replica leaves it to another."""
        robot_id = self.keys.robot_id_of(key)
        if self.replicas is not None and not self.replicas.accept(robot_id, what):
            return None
        return robot_id

    def _on_obs(self, sample: zenoh.Sample) -> None:
        received = time.time_ns()
        try:
            robot_id = self._key_robot(str(sample.key_expr), "obs")
            if robot_id is None or self.intake is None:
                return
            result = self.intake.admit(
                sample.payload.to_bytes(), robot_id, _decode_obs, "stream", "zenoh", None, received
            )
            if isinstance(result, Error):
                self.put_error(result)
        except Exception:  # never raise into zenoh
            log.exception("obs_callback_failed")

    def _on_infer(self, query: zenoh.Query) -> None:
        received = time.time_ns()
        try:
            robot_id = self._key_robot(str(query.key_expr), "infer")
            if robot_id is None:
                return  # the owner answers; dropping the query finalizes our part unanswered
            if self.intake is None or self.worker is None:
                raise ProtocolError("", f"server is {self._state}", "not_ready")
            payload = query.payload.to_bytes() if query.payload is not None else None
            result = self.intake.admit(
                payload, robot_id, _decode_obs, "request", "zenoh", None, received
            )
            if isinstance(result, Error):
                query.reply_err(encode(result))
                return
            self.worker.submit_request(_request_job(result, query))
        except ProtocolError as e:
            _reply_err(
                query,
                Error(code=e.code, field=e.field, message=e.detail, server_id=self.server_id),
            )
        except Exception as e:
            log.exception("infer_callback_failed")
            _reply_err(
                query,
                Error(
                    code="malformed",
                    field="payload",
                    message=f"{type(e).__name__}: {e}",
                    server_id=self.server_id,
                ),
            )

    def _on_info(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys.server_info(self.server_id), encode(self.info()))
        except Exception:
            log.exception("info_reply_failed")


class _ZenohDelivery:
    def __init__(self, server: PolicyServer) -> None:
        self.server = server

    def chunk(self, job: Job, chunk: ActionChunk) -> None:
        payload = encode(chunk)
        if job.mode == "request":
            job.reply.reply(self.server.keys.infer(chunk.robot_id), payload)
            job.reply = None  # drop the query: that finalizes it
        else:
            self.server.put(self.server.keys.actions(chunk.robot_id), payload)

    def error(self, job: Job, error: Error) -> None:
        payload = encode(error)
        if job.mode == "request" and job.reply is not None:
            job.reply.reply_err(payload)
            job.reply = None
        else:
            self.server.put(self.server.keys.errors(error.robot_id), payload)

    def fields(self, job: Job, debug: FieldsDebug) -> None:
        self.server.put(self.server.keys.fields(debug.robot_id), encode(debug))


def _decode_obs(payload: bytes, max_bytes: int) -> Observation:
    return decode(payload, expect=Observation, max_bytes=max_bytes)


def _request_job(admitted: Admitted, reply: Any) -> Job:
    assert admitted.session is not None and admitted.frame is not None
    return Job(admitted.session, admitted.frame, "request", reply=reply)


def _reply_err(query: zenoh.Query, error: Error) -> None:
    try:
        query.reply_err(encode(error))
    except Exception:
        log.exception("infer_reply_failed")


def _undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception:
        log.debug("undeclare failed", exc_info=True)


def warmup_observation(spec: PipelineSpec, seq: int = 0) -> Observation:
    """A synthetic observation of the expected cameras and size: cameras on a circle looking
    at the origin, a table top at z = 5 cm (inside the usual workspace box) in depth."""
    h, w = spec.image_size
    rng = np.random.default_rng(seq)
    now = time.time_ns()
    f = 0.5 * h / np.tan(np.deg2rad(29.0))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays_cam = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1)
    cams = []
    n = len(spec.cameras)
    for i, name in enumerate(spec.cameras):
        angle = 2 * np.pi * i / n + np.pi / 4
        eye = np.array([0.6 * np.cos(angle), 0.6 * np.sin(angle), 0.5])
        z = -eye / np.linalg.norm(eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
        rays_world_z = rays_cam @ T[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (0.05 - eye[2]) / rays_world_z[..., 2]  # depth along z_cam (ray z_cam = 1)
        depth_mm = np.where((t > 0) & (t < 5), t * 1000, 0).astype(np.uint16)
        cams.append(
            CameraFrame(
                name=name,
                capture_time_ns=now,
                color=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                depth=depth_mm,
                K=K,
                T_world_camera=T,
            )
        )
    return Observation(
        robot_id="warmup",
        episode_id="warmup",
        seq=seq,
        capture_time_ns=now,
        cameras=cams,
        proprio=Proprio(
            joint_pos=np.zeros(14),
            ee_pose=np.stack([np.eye(4)] * 2),
            gripper=np.ones(2),
            T_world_base=np.stack([np.eye(4)] * 2),
        ),
    )
