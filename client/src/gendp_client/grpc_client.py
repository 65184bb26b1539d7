"""GrpcPolicyClient: the PolicyClient interface over gRPC instead of zenoh.

For robot stacks and networks that only pass HTTP/2. Same methods, callbacks and errors
as :class:`gendp_client.policy_client.PolicyClient`, so a bridge switches transport by
configuration (:func:`make_policy_client`):

- ``connect`` calls ``GetInfo`` (waiting for state ``ready``) and checks compatibility;
- ``publish`` feeds one long-lived bidirectional ``Stream``; only the newest unsent
  observation is kept (latest wins on both sides); chunks and errors from the stream go to
  ``on_chunk`` / ``on_error``;
- ``infer`` is the unary ``Infer`` with a deadline; a failure raises :class:`ServerError`
  carrying the server's Error (field named) from the trailing metadata;
- server presence comes from the standard ``grpc.health.v1`` service, polled by a monitor
  thread; ``on_server(server_id, alive)`` fires on every change, and the stream is
  re-opened after the server comes back.

Needs the optional extra ``gendp-protocols[grpc]``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import grpc
from gendp_protocols import (
    DEFAULT_MAX_BYTES,
    RAW,
    ActionChunk,
    Compression,
    Error,
    Observation,
    ProtocolError,
    ServerInfo,
)
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc import gendp_v1_pb2_grpc as pb_grpc
from gendp_protocols.rpc.convert import (
    chunk_from_pb,
    error_from_pb,
    info_from_pb,
    observation_to_pb,
)
from gendp_protocols.rpc.status import error_from_rpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gendp_client.policy_client import NoServer, ServerError, check_compatible, check_robot_of
from gendp_client.scheduling import ActionScheduler, DelayEstimator, prefixed_observation

log = logging.getLogger(__name__)

SERVICE_NAME = "gendp.v1.PolicyService"
ROBOT_ID_METADATA = "gendp-robot-id"
"""Call metadata naming the robot (what the zenoh key's robot id is on zenoh)."""


def tls_channel_credentials(
    root_ca: Path | str,
    certificate: Path | str | None = None,
    private_key: Path | str | None = None,
) -> grpc.ChannelCredentials:
    """TLS credentials from ``gendp-certs`` files: the lab CA verifies the server (its SANs
    must name the target host), ``certificate``/``private_key`` are this robot's identity
    (``robot-<id>/cert.pem``, ``key.pem``) for servers that require client certificates."""
    if (certificate is None) != (private_key is None):
        raise ValueError("tls: give both certificate and private_key, or neither")

    def read(setting: str, path: Path | str) -> bytes:
        try:
            return Path(path).read_bytes()
        except OSError as e:
            raise ValueError(f"tls ({setting}): cannot read {path}: {e}") from None

    return grpc.ssl_channel_credentials(
        root_certificates=read("root_ca", root_ca),
        private_key=read("private_key", private_key) if private_key is not None else None,
        certificate_chain=read("certificate", certificate) if certificate is not None else None,
    )


def channel_options(max_bytes: int = DEFAULT_MAX_BYTES) -> list[tuple[str, int]]:
    """Message-size limits that fit four 640x480 RGBD frames (and more), and a reconnect
    backoff capped at one second: gRPC's default grows to two minutes, so a robot whose
    server restarted could wait that long to see it back."""
    return [
        ("grpc.max_send_message_length", max_bytes),
        ("grpc.max_receive_message_length", max_bytes),
        ("grpc.keepalive_time_ms", 10_000),
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.min_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 1_000),
    ]


class GrpcPolicyClient:
    """Connects one robot to a policy server over gRPC.

    Args:
        target: ``host:port`` of the server's gRPC endpoint.
        robot_id: this robot's id (must match every observation's ``robot_id``).
        accept_action_spaces: action spaces this robot can execute; None accepts any.
        compression: how camera images travel (RAW on one host; COMPRESSED on Wi-Fi).
        credentials: ``grpc.ssl_channel_credentials(...)`` for TLS, None for plain TCP (or
            the ``tls_*`` files below).
        tls_root_ca, tls_certificate, tls_private_key: the lab CA and this robot's certificate
            and key from ``gendp-certs`` (the same files as the zenoh client's
            ``SessionConfig.tls_*``); with them the channel is mutual TLS. The certificate's
            common name ``robot-<id>`` must be this ``robot_id`` when the server binds ids.
        health_period_s: how often the monitor thread checks the server's health.
    """

    def __init__(
        self,
        target: str,
        robot_id: str,
        accept_action_spaces: Iterable[str] | None = None,
        max_bytes: int = DEFAULT_MAX_BYTES,
        compression: Compression = RAW,
        credentials: grpc.ChannelCredentials | None = None,
        health_period_s: float = 0.25,
        tls_root_ca: Path | str | None = None,
        tls_certificate: Path | str | None = None,
        tls_private_key: Path | str | None = None,
        on_chunk: Callable[[ActionChunk], None] | None = None,
        on_error: Callable[[Error], None] | None = None,
        on_server: Callable[[str, bool], None] | None = None,
    ) -> None:
        self.target = target
        self.robot_id = robot_id
        self.accept_action_spaces = accept_action_spaces
        self.max_bytes = max_bytes
        self.compression = compression
        self.on_chunk = on_chunk
        self.on_error = on_error
        self.on_server = on_server
        opts = channel_options(max_bytes)
        if tls_root_ca is not None:
            if credentials is not None:
                raise ValueError("give credentials or the tls_* files, not both")
            credentials = tls_channel_credentials(tls_root_ca, tls_certificate, tls_private_key)
        elif tls_certificate is not None or tls_private_key is not None:
            raise ValueError("tls_root_ca: needed with tls_certificate/tls_private_key")
        self._channel = (
            grpc.secure_channel(target, credentials, options=opts)
            if credentials is not None
            else grpc.insecure_channel(target, options=opts)
        )
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._metadata = ((ROBOT_ID_METADATA, robot_id),)
        self._health = health_pb2_grpc.HealthStub(self._channel)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._pending: pb.Observation | None = None
        self._info: ServerInfo | None = None
        self._alive = False
        self._latest: ActionChunk | None = None
        self._closed = threading.Event()
        self._stream_thread: threading.Thread | None = None
        self._stream_call: grpc.RpcContext | None = None
        self.counters: Counter[str] = Counter()
        self.delay = DelayEstimator()
        self.now_ns: Callable[[], int] = time.time_ns
        """The clock chunk arrivals are stamped on for :attr:`delay` (the capture clock; a
        simulated robot on simulated time sets its own)."""
        """Round trips (capture -> chunk in hand) of this robot's chunks, as
        :attr:`PolicyClient.delay`; its p90 is the delay :meth:`with_prefix` commits to."""
        self._health_period_s = health_period_s
        self._monitor = threading.Thread(target=self._monitor_loop, daemon=True, name="grpc-health")
        self._monitor.start()

    # ------------------------------------------------------------------ state
    @property
    def info(self) -> ServerInfo | None:
        return self._info

    @property
    def server_id(self) -> str | None:
        return self._info.server_id if self._info else None

    @property
    def server_alive(self) -> bool:
        return self._alive

    def latest_chunk(self) -> ActionChunk | None:
        with self._lock:
            return self._latest

    # ------------------------------------------------------------------ handshake
    def connect(self, timeout_s: float = 10.0) -> ServerInfo:
        """Wait until the server reports ``ready``, check it fits this robot, return its info."""
        deadline = time.monotonic() + timeout_s
        last: Exception | None = None
        while time.monotonic() < deadline:
            try:
                info = info_from_pb(
                    self._stub.GetInfo(
                        pb.GetInfoRequest(), timeout=max(0.1, deadline - time.monotonic())
                    )
                )
            except (grpc.RpcError, ProtocolError) as e:
                last = e
                time.sleep(0.1)
                continue
            if info.state != "ready":
                time.sleep(0.1)
                continue
            check_compatible(info, self.accept_action_spaces)
            self._info = info
            return info
        raise NoServer(f"no ready policy server at {self.target} within {timeout_s:.1f} s ({last})")

    def refresh_info(self, timeout_s: float = 2.0) -> ServerInfo:
        """Ask the server for its current info (state, counters)."""
        try:
            info = info_from_pb(self._stub.GetInfo(pb.GetInfoRequest(), timeout=timeout_s))
        except grpc.RpcError as e:
            raise NoServer(f"no policy server at {self.target}: {e.code()}") from None
        self._info = info
        return info

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.5) -> ServerInfo:
        """Same as :meth:`connect` (which already waits for ``ready``)."""
        return self.connect(timeout_s)

    def alive_servers(self) -> set[str]:
        sid = self.server_id or self.target
        return {sid} if self._alive else set()

    # ------------------------------------------------------------------ sending
    def publish(self, obs: Observation, history_only: bool = False) -> None:
        """Send an observation on the stream; chunks arrive through ``on_chunk``.
        ``history_only``: as :meth:`PolicyClient.publish` (kept as history, no chunk)."""
        check_robot_of(obs, self.robot_id)
        if history_only and not obs.history_only:
            obs = obs.model_copy(update={"history_only": True})
        msg = observation_to_pb(obs, self.compression)
        with self._cond:
            if self._pending is not None:
                self.counters["obs_replaced"] += 1
            self._pending = msg
            self._cond.notify_all()
            if self._stream_thread is None or not self._stream_thread.is_alive():
                self._stream_thread = threading.Thread(
                    target=self._stream_loop, daemon=True, name="grpc-stream"
                )
                self._stream_thread.start()
        self.counters["obs_published"] += 1

    def infer(self, obs: Observation, timeout_s: float = 2.0) -> ActionChunk:
        """One chunk for one observation; raises ServerError (field named) or TimeoutError."""
        check_robot_of(obs, self.robot_id)
        try:
            reply = self._stub.Infer(
                observation_to_pb(obs, self.compression), timeout=timeout_s, metadata=self._metadata
            )
        except grpc.RpcError as e:
            if e.code() == grpc.StatusCode.DEADLINE_EXCEEDED and not _has_error(e):
                self.counters["infer_timeouts"] += 1
                raise TimeoutError(
                    f"no reply from {self.target} within {timeout_s:.1f} s"
                ) from None
            raise ServerError(error_from_rpc(e)) from None
        chunk = chunk_from_pb(reply, self.max_bytes)
        self.delay.record_chunk(chunk, self.now_ns())
        with self._lock:
            self._latest = chunk
        return chunk

    def with_prefix(
        self,
        obs: Observation,
        scheduler: ActionScheduler,
        now_ns: int | None = None,
        time_scale: float = 1.0,
    ) -> Observation:
        """``obs`` carrying the committed prefix, as :meth:`PolicyClient.with_prefix`."""
        return prefixed_observation(obs, scheduler, self.delay, now_ns, time_scale)

    # ------------------------------------------------------------------ background
    def _requests(self) -> Iterator[pb.Observation]:
        while not self._closed.is_set():
            with self._cond:
                while self._pending is None and not self._closed.is_set():
                    self._cond.wait(0.2)
                msg, self._pending = self._pending, None
            if msg is not None:
                yield msg

    def _stream_loop(self) -> None:
        while not self._closed.is_set():
            try:
                call = self._stub.Stream(self._requests(), metadata=self._metadata)
                self._stream_call = call
                for reply in call:
                    self._deliver(reply)
                return
            except grpc.RpcError as e:
                if self._closed.is_set():
                    return
                self.counters["stream_broken"] += 1
                log.info("gRPC stream to %s ended: %s; reopening", self.target, e.code())
                time.sleep(0.2)

    def _deliver(self, reply: pb.StreamReply) -> None:
        kind = reply.WhichOneof("reply")
        if kind == "chunk":
            try:
                chunk = chunk_from_pb(reply.chunk, self.max_bytes)
            except ProtocolError as e:
                self.counters["malformed_chunk"] += 1
                err = Error(code=e.code, field=e.field, message=f"malformed chunk: {e.detail}")
                if self.on_error:
                    self.on_error(err)
                return
            self.delay.record_chunk(chunk, self.now_ns())
            with self._lock:
                self._latest = chunk
            self.counters["chunks_received"] += 1
            if self.on_chunk:
                self.on_chunk(chunk)
        elif kind == "error":
            self.counters["errors_received"] += 1
            if self.on_error:
                self.on_error(error_from_pb(reply.error))

    def _monitor_loop(self) -> None:
        while not self._closed.wait(self._health_period_s):
            try:
                resp = self._health.Check(
                    health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=1.0
                )
                alive = resp.status == health_pb2.HealthCheckResponse.SERVING
            except grpc.RpcError:
                alive = False
            except ValueError:
                if self._closed.is_set():  # close() shut the channel during the check
                    return
                raise
            if alive != self._alive:
                self._alive = alive
                if alive:
                    try:
                        self._info = info_from_pb(
                            self._stub.GetInfo(pb.GetInfoRequest(), timeout=1.0)
                        )
                    except grpc.RpcError:
                        pass
                sid = self.server_id or self.target
                log.info("server %s %s", sid, "appeared" if alive else "disappeared")
                if self.on_server:
                    self.on_server(sid, alive)

    def close(self) -> None:
        self._closed.set()
        with self._cond:
            self._cond.notify_all()
        if self._stream_call is not None:
            self._stream_call.cancel()
        self._channel.close()

    def __enter__(self) -> GrpcPolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _has_error(e: grpc.RpcError) -> bool:
    return any(k == "gendp-error-bin" for k, _ in (e.trailing_metadata() or ()))
