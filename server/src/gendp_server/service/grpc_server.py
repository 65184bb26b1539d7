"""The gRPC side of the policy server: the same sessions, models and worker as zenoh.

:class:`GrpcFrontend` serves ``gendp.v1.PolicyService`` (``gendp_v1.proto``) and the
standard ``grpc.health.v1`` Health service from a thread pool, inside the
:class:`~gendp_server.service.server.PolicyServer` process:

- ``GetInfo``: the same :class:`ServerInfo` as the zenoh info queryable.
- ``Infer`` (unary): observation in, chunk out; a rejected observation ends the call with a
  status (:mod:`gendp_protocols.rpc.status`) whose message is ``"<field>: <message>"`` and
  whose trailing metadata ``gendp-error-bin`` carries the full Error. The deadline is
  honoured: a request still queued when it passes is dropped (counter
  ``infer_deadline_dropped``) and the call ends with ``DEADLINE_EXCEEDED``.
- ``Stream`` (bidirectional): observations in, ``StreamReply`` (chunk or error) out. Accepted
  observations enter the robot's session exactly like zenoh ones (latest wins: an unserved
  frame is replaced by a newer one); the worker's chunk for a frame goes back on the stream
  the frame came from, so a robot's chunks return over the transport its observation used.
- Health: ``SERVING`` for ``""`` and ``gendp.v1.PolicyService`` only while the server state is
  ``ready``; ``NOT_SERVING`` while starting, warming and stopping.

Requests are taken as raw bytes (no deserializer) so that an oversize or unparseable message
gets the same ``too_large`` / ``malformed`` Error naming ``payload`` as on zenoh, instead of
killing the stream. gRPC's own transport limit is twice ``max_message_bytes``.

The robot id of a call is its ``gendp-robot-id`` metadata (the zenoh key's robot id); without
it, each observation's own ``robot_id``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Iterator
from concurrent import futures
from typing import TYPE_CHECKING, Any

import grpc
from gendp_protocols.errors import MALFORMED, NOT_READY, TOO_LARGE, ProtocolError
from gendp_protocols.messages import ActionChunk, Error, FieldsDebug, Observation, ServerState
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc.convert import (
    chunk_to_pb,
    error_to_pb,
    info_to_pb,
    observation_from_pb,
)
from gendp_protocols.rpc.status import error_details, error_metadata, status_of
from gendp_server.service.grpc_security import (
    IdentityGuard,
    check_exposure,
    grpc_listen_host,
    server_credentials,
)
from gendp_server.service.logs import log_event
from gendp_server.service.validation import check_observation
from gendp_server.service.worker import Delivery, Job
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

if TYPE_CHECKING:
    from gendp_server.service.server import PolicyServer

log = logging.getLogger("gendp_server.service.grpc")

SERVICE_NAME = "gendp.v1.PolicyService"
ROBOT_ID_METADATA = "gendp-robot-id"
_STREAM_END = object()


class _PendingInfer:
    """The reply slot of one unary ``Infer``: the worker fills it, the handler waits on it."""

    def __init__(self) -> None:
        self.done = threading.Event()
        self.chunk: ActionChunk | None = None
        self.error: Error | None = None


class _StreamSink:
    """One open ``Stream`` call: its outgoing replies and the frames it submitted."""

    def __init__(self) -> None:
        self.out: queue.Queue[Any] = queue.Queue()
        self.open = True

    def send(self, reply: pb.StreamReply) -> None:
        if self.open:
            self.out.put(reply)


class GrpcFrontend:
    """gRPC endpoint of one :class:`PolicyServer` (``settings.grpc_host:grpc_port``)."""

    def __init__(self, server: PolicyServer, max_workers: int = 16) -> None:
        self.server = server
        st = server.settings
        self.max_bytes = st.max_message_bytes
        transport_limit = 2 * st.max_message_bytes
        self._grpc = grpc.server(
            futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="gendp-grpc"),
            options=[
                ("grpc.max_receive_message_length", transport_limit),
                ("grpc.max_send_message_length", transport_limit),
                ("grpc.so_reuseport", 0),  # a port already in use is an error, not a share
            ],
        )
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._grpc)
        self._grpc.add_generic_rpc_handlers((self._handlers(),))
        self.port: int | None = None
        # robot id -> (capture_time_ns, seq) -> stream that submitted that frame
        self._origins: dict[str, dict[tuple[int, int], _StreamSink]] = {}
        self._origin_order: dict[str, deque[tuple[int, int]]] = {}
        self._lock = threading.Lock()
        self._sinks: set[_StreamSink] = set()
        self._accepting = True
        self.guard = IdentityGuard(bound=st.grpc.mutual)
        self.set_state(server.state)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> int:
        """Bind and start serving; returns the bound port (``grpc_port: 0`` picks one)."""
        st = self.server.settings
        host = grpc_listen_host(st)
        check_exposure(st, host)
        address = f"{host}:{st.grpc_port}"
        try:
            if st.grpc.tls:
                port = self._grpc.add_secure_port(address, server_credentials(st.grpc))
            else:
                port = self._grpc.add_insecure_port(address)
        except RuntimeError as e:
            raise OSError(f"grpc_port: cannot listen on {address}: {e}") from None
        if port == 0:
            raise OSError(f"grpc_port: cannot listen on {address} (in use?)")
        self._grpc.start()
        self.port = port
        log_event(log, "grpc_listening", address=f"{host}:{port}", mode=st.grpc.mode)
        return port

    def set_state(self, state: ServerState) -> None:
        status = (
            health_pb2.HealthCheckResponse.SERVING
            if state == "ready"
            else health_pb2.HealthCheckResponse.NOT_SERVING
        )
        for name in ("", SERVICE_NAME):
            self.health.set(name, status)

    def stop_intake(self) -> None:
        """New observations and requests are refused with ``not_ready`` from now on."""
        self._accepting = False
        self.health.enter_graceful_shutdown()

    def stop(self, grace_s: float = 2.0) -> None:
        """End every stream and call (after the worker has answered what it had)."""
        self._accepting = False
        with self._lock:
            sinks = list(self._sinks)
        for s in sinks:
            s.out.put(_STREAM_END)
        self._grpc.stop(grace_s).wait(grace_s + 1)

    def delivery(self, zenoh_delivery: Delivery) -> Delivery:
        """The worker's delivery: gRPC jobs answered here, everything else by ``zenoh_delivery``."""
        return _RoutingDelivery(self, zenoh_delivery)

    # ------------------------------------------------------------------ handlers
    def _handlers(self) -> grpc.GenericRpcHandler:
        methods = {
            "GetInfo": grpc.unary_unary_rpc_method_handler(
                self._get_info,
                request_deserializer=pb.GetInfoRequest.FromString,
                response_serializer=pb.ServerInfo.SerializeToString,
            ),
            "Infer": grpc.unary_unary_rpc_method_handler(
                self._infer, response_serializer=pb.ActionChunk.SerializeToString
            ),
            "Stream": grpc.stream_stream_rpc_method_handler(
                self._stream, response_serializer=pb.StreamReply.SerializeToString
            ),
        }
        return grpc.method_handlers_generic_handler(SERVICE_NAME, methods)

    def _get_info(self, request: pb.GetInfoRequest, context: grpc.ServicerContext) -> pb.ServerInfo:
        return info_to_pb(self.server.info())

    def _accept(
        self,
        payload: bytes,
        metadata_robot: str | None,
        context: grpc.ServicerContext | None = None,
    ) -> tuple[Observation, float]:
        """Parse, convert and check one observation; raises ProtocolError naming the field.

        ``metadata_robot`` is the call's robot id (:meth:`IdentityGuard.robot_of_call`)."""
        t = time.perf_counter()
        srv = self.server
        if srv.state != "ready" or not self._accepting or srv.worker is None:
            raise ProtocolError("", f"server is {srv.state}", NOT_READY)
        if len(payload) > self.max_bytes:
            raise ProtocolError(
                "payload", f"{len(payload)} bytes exceeds the limit of {self.max_bytes}", TOO_LARGE
            )
        try:
            msg = pb.Observation.FromString(payload)
        except DecodeError as e:
            raise ProtocolError("payload", f"not a gendp.v1.Observation: {e}", MALFORMED) from None
        obs = observation_from_pb(msg, self.max_bytes)
        if context is not None:
            self.guard.check_observation_robot(context, metadata_robot, obs.robot_id)
        st = srv.settings
        check_observation(
            obs,
            srv.spec,
            metadata_robot or obs.robot_id,
            srv._allowed,
            st.max_obs_age_s,
            st.allow_nan_depth,
        )
        srv.claims.admit(obs.robot_id, "grpc")
        return obs, (time.perf_counter() - t) * 1e3

    def _reject(self, e: Exception, robot_id: str) -> Error:
        if isinstance(e, ProtocolError):
            if e.code == NOT_READY:
                return self.server._error(NOT_READY, e.field, e.detail, robot_id, None)
            return self.server._rejected(robot_id, e, None)
        log.exception("grpc_observation_failed")
        return self.server._error(MALFORMED, "payload", f"{type(e).__name__}: {e}", robot_id, None)

    def _count_received(self) -> None:
        m = self.server.metrics
        m.frames_received.inc()
        m.count("frames_received")
        m.count("grpc_frames_received")

    def _infer(self, payload: bytes, context: grpc.ServicerContext) -> pb.ActionChunk:
        received = time.time_ns()
        robot = _metadata_robot(context)
        self._count_received()
        srv = self.server
        try:
            robot = self.guard.robot_of_call(context, robot)
            obs, decode_ms = self._accept(payload, robot, context)
        except Exception as e:
            _abort(context, self._reject(e, robot or ""))
        assert srv.registry is not None and srv.worker is not None
        remaining = context.time_remaining()
        if remaining is not None and remaining <= 0:
            self._deadline_dropped(obs, None)
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "deadline passed before queueing")
        session, frame, new_episode = srv.registry.add_request_frame(obs, received, decode_ms)
        if new_episode:
            srv._episode_started(obs)
        pending = _PendingInfer()
        job = Job(session, frame, "request", reply=pending)
        srv.worker.submit_request(job)
        remaining = context.time_remaining()
        if not pending.done.wait(timeout=remaining):
            self._deadline_dropped(obs, job)
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "deadline passed before the chunk")
        if pending.error is not None:
            _abort(context, pending.error)
        assert pending.chunk is not None
        return chunk_to_pb(pending.chunk)

    def _deadline_dropped(self, obs: Observation, job: Job | None) -> None:
        srv = self.server
        if job is not None and srv.worker is not None and srv.registry is not None:
            with srv.registry.cond:
                try:
                    srv.worker.requests.remove(job)
                except ValueError:
                    pass  # already being served; its chunk goes nowhere
        srv.metrics.count("infer_deadline_dropped")
        log_event(
            log, "infer_deadline_dropped", logging.WARNING, robot_id=obs.robot_id, seq=obs.seq
        )

    def _stream(
        self, requests: Iterator[bytes], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamReply]:
        robot = _metadata_robot(context)
        try:
            robot = self.guard.robot_of_call(context, robot)
        except ProtocolError as e:
            _abort(context, self._reject(e, robot or ""))
        sink = _StreamSink()
        with self._lock:
            self._sinks.add(sink)
        reader = threading.Thread(
            target=self._read_stream,
            args=(requests, sink, robot, context),
            name=f"gendp-grpc-read-{robot or 'any'}",
            daemon=True,
        )
        reader.start()
        try:
            while context.is_active():
                try:
                    item = sink.out.get(timeout=0.5)
                except queue.Empty:
                    continue
                if item is _STREAM_END:
                    break
                yield item
        finally:
            sink.open = False
            self._forget(sink)

    def _read_stream(
        self,
        requests: Iterator[bytes],
        sink: _StreamSink,
        robot: str | None,
        context: grpc.ServicerContext | None = None,
    ) -> None:
        srv = self.server
        try:
            for payload in requests:
                received = time.time_ns()
                self._count_received()
                try:
                    obs, decode_ms = self._accept(payload, robot, context)
                except Exception as e:
                    sink.send(pb.StreamReply(error=error_to_pb(self._reject(e, robot or ""))))
                    continue
                self._remember(obs, sink)
                assert srv.registry is not None
                superseded, new_episode = srv.registry.receive(obs, received, decode_ms)
                if superseded:
                    srv.metrics.frames_dropped.labels("superseded").inc()
                    srv.metrics.count("frames_dropped_superseded")
                if new_episode:
                    srv._episode_started(obs)
        except grpc.RpcError:
            pass  # the client went away
        except Exception:
            log.exception("grpc_stream_reader_failed")
        finally:
            sink.out.put(_STREAM_END)

    # ------------------------------------------------------------------ routing
    def _remember(self, obs: Observation, sink: _StreamSink, keep: int = 64) -> None:
        key = (obs.capture_time_ns, obs.seq)
        with self._lock:
            d = self._origins.setdefault(obs.robot_id, {})
            order = self._origin_order.setdefault(obs.robot_id, deque())
            d[key] = sink
            order.append(key)
            while len(order) > keep:
                d.pop(order.popleft(), None)

    def _forget(self, sink: _StreamSink) -> None:
        with self._lock:
            self._sinks.discard(sink)
            for d in self._origins.values():
                for k in [k for k, s in d.items() if s is sink]:
                    del d[k]

    def origin(self, robot_id: str, capture_time_ns: int, seq: int) -> _StreamSink | None:
        """The open stream that sent this frame, or None (it came over zenoh)."""
        with self._lock:
            return self._origins.get(robot_id, {}).get((capture_time_ns, seq))


class _RoutingDelivery:
    """Sends each result back over the transport its observation came from."""

    def __init__(self, frontend: GrpcFrontend, zenoh: Delivery) -> None:
        self.frontend = frontend
        self.zenoh = zenoh

    def _sink(self, job: Job) -> _StreamSink | None:
        return self.frontend.origin(job.session.robot_id, job.frame.capture_time_ns, job.frame.seq)

    def chunk(self, job: Job, chunk: ActionChunk) -> None:
        if isinstance(job.reply, _PendingInfer):
            job.reply.chunk = chunk
            job.reply.done.set()
        elif job.mode == "stream" and (sink := self._sink(job)) is not None:
            sink.send(pb.StreamReply(chunk=chunk_to_pb(chunk)))
        else:
            self.zenoh.chunk(job, chunk)

    def error(self, job: Job, error: Error) -> None:
        if isinstance(job.reply, _PendingInfer):
            job.reply.error = error
            job.reply.done.set()
        elif job.mode == "stream" and (sink := self._sink(job)) is not None:
            sink.send(pb.StreamReply(error=error_to_pb(error)))
        else:
            self.zenoh.error(job, error)

    def fields(self, job: Job, debug: FieldsDebug) -> None:
        self.zenoh.fields(job, debug)


def _metadata_robot(context: grpc.ServicerContext) -> str | None:
    for key, value in context.invocation_metadata() or ():
        if key == ROBOT_ID_METADATA:
            return str(value)
    return None


def _abort(context: grpc.ServicerContext, error: Error) -> None:
    context.set_trailing_metadata(error_metadata(error))
    context.abort(status_of(error), error_details(error))
