"""The gRPC frontend: gRPC calls in, :class:`Intake` calls and ``reply_to`` objects out.

:class:`GrpcFrontend` serves ``gendp.v1.PolicyService`` (``gendp_v1.proto``) and the
standard ``grpc.health.v1`` Health service from a thread pool, beside the zenoh frontend
in the same process (the same intake, sessions and worker):

- ``GetInfo``: the same :class:`ServerInfo` as the zenoh info queryable.
- ``Infer`` (unary): observation in, chunk out; a rejected observation ends the call with a
  status (:mod:`gendp_protocols.rpc.status`) whose message is ``"<field>: <message>"`` and
  whose trailing metadata ``gendp-error-bin`` carries the full Error. The deadline is
  honoured: a request still queued when it passes is dropped (counter
  ``infer_deadline_dropped``) and the call ends with ``DEADLINE_EXCEEDED``.
- ``Stream`` (bidirectional): observations in, ``StreamReply`` (chunk or error) out. Accepted
  observations enter the robot's session exactly like zenoh ones (latest wins: an unserved
  frame is replaced by a newer one); each frame carries its stream as ``reply_to``, so its
  chunk goes back on the stream it came from. A stream the server ends because it stops
  ends with ``UNAVAILABLE`` (reconnect), not ``OK``. When a stream has closed (the call
  terminated, cancelled or not, and its reader has admitted its last frame), every robot
  it brought frames for that no other open stream still serves is handed to
  ``stream_closed(robot_id)`` (the server ends the robot's gRPC claim). A unary ``Infer``
  returning ends nothing.

Admission is the server's :class:`~gendp_server.service.intake.Intake`, as for zenoh; every
handler turns every failure into a status with ``gendp-error-bin``.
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
from collections.abc import Callable, Iterator
from concurrent import futures
from typing import Any, Literal, NoReturn

import grpc
from gendp_protocols.errors import INFERENCE_FAILED, MALFORMED, NOT_READY, ProtocolError
from gendp_protocols.messages import ActionChunk, Error, Observation, ServerInfo, ServerState
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc.convert import (
    chunk_to_pb,
    error_to_pb,
    info_to_pb,
    observation_from_pb,
)
from gendp_protocols.rpc.status import error_details, error_metadata, status_of
from gendp_server.service.config import ServerSettings
from gendp_server.service.grpc_security import (
    IdentityGuard,
    check_exposure,
    grpc_listen_host,
    server_credentials,
)
from gendp_server.service.intake import Admitted, Intake
from gendp_server.service.logs import log_event
from gendp_server.service.metrics import ServiceMetrics
from gendp_server.service.sessions import ReplyTo
from gendp_server.service.worker import InferenceWorker, Job
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

log = logging.getLogger("gendp_server.service.grpc")

SERVICE_NAME = "gendp.v1.PolicyService"
ROBOT_ID_METADATA = "gendp-robot-id"
_STREAM_END = object()
_SERVER_STOPPING = object()
MAX_STREAM_ROBOTS = 64
"""Robots one stream is remembered for (a stream without ``gendp-robot-id`` may carry any
id); the claims of robots beyond it end by the idle expiry alone."""
StreamClosed = Callable[[str], None]
"""``stream_closed(robot_id)``: the last open stream that brought frames for it closed."""


class _PendingInfer:
    """The reply slot of one unary ``Infer``: the worker fills it, the handler waits on it.
    The chunk is converted here, in the worker's isolated delivery step, so a chunk that
    cannot be sent fails that robot alone with an Error."""

    transport = "grpc"

    def __init__(self) -> None:
        self.done = threading.Event()
        self.reply: pb.ActionChunk | None = None
        self.err: Error | None = None

    def chunk(self, chunk: ActionChunk) -> None:
        self.reply = chunk_to_pb(chunk)
        self.done.set()

    def error(self, error: Error) -> None:
        self.err = error
        self.done.set()


class _StreamSink:
    """One open ``Stream`` call: its outgoing replies (every frame's ``reply_to``)."""

    transport = "grpc"

    def __init__(self) -> None:
        self.out: queue.Queue[Any] = queue.Queue()
        self.open = True
        self.robots: set[str] = set()
        """Robots this stream brought admitted frames for (at most MAX_STREAM_ROBOTS)."""
        self.ends_left = 2
        """The call terminating and the reader finishing: the stream is closed after both."""

    def send(self, reply: pb.StreamReply) -> None:
        if self.open:
            self.out.put(reply)

    def chunk(self, chunk: ActionChunk) -> None:
        self.send(pb.StreamReply(chunk=chunk_to_pb(chunk)))

    def error(self, error: Error) -> None:
        self.send(pb.StreamReply(error=error_to_pb(error)))


class GrpcFrontend:
    """gRPC endpoint of one server (``settings.grpc_host:grpc_port``); ``info`` gives its
    current :class:`ServerInfo`. Calls are refused ``not_ready`` until :meth:`serve`."""

    def __init__(
        self,
        settings: ServerSettings,
        metrics: ServiceMetrics,
        info: Callable[[], ServerInfo],
        max_workers: int = 16,
    ) -> None:
        st = self.settings = settings
        self.server_id = settings.server_id
        self.metrics = metrics
        self.info = info
        self.intake: Intake | None = None
        self.worker: InferenceWorker | None = None
        self._state: ServerState = "starting"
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
        self._lock = threading.Lock()
        self._sinks: set[_StreamSink] = set()
        self._stream_robots: dict[str, int] = {}
        """Robot id -> open streams that brought admitted frames for it."""
        self.stream_closed: StreamClosed | None = None
        self._accepting = True
        self.guard = IdentityGuard(bound=st.grpc.mutual)
        self.set_state(self._state)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> int:
        """Bind and start serving; returns the bound port (``grpc_port: 0`` picks one)."""
        st = self.settings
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

    def serve(
        self,
        intake: Intake,
        worker: InferenceWorker,
        stream_closed: StreamClosed | None = None,
    ) -> None:
        """Admit observations through ``intake`` and queue requests on ``worker``; tell
        ``stream_closed`` about robots whose last stream closed."""
        self.intake, self.worker, self.stream_closed = intake, worker, stream_closed

    def set_state(self, state: ServerState) -> None:
        self._state = state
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
            s.out.put(_SERVER_STOPPING)
        self._grpc.stop(grace_s).wait(grace_s + 1)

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
        try:
            return info_to_pb(self.info())
        except Exception as e:
            log.exception("grpc_info_failed")
            _abort(
                context,
                Error(
                    code=INFERENCE_FAILED,
                    message=f"server info failed: {type(e).__name__}: {e}",
                    server_id=self.server_id,
                ),
            )

    def _decode(self, payload: bytes, max_bytes: int) -> Observation:
        try:
            msg = pb.Observation.FromString(payload)
        except DecodeError as e:
            raise ProtocolError("payload", f"not a gendp.v1.Observation: {e}", MALFORMED) from None
        return observation_from_pb(msg, max_bytes)

    def _admit(
        self,
        payload: bytes,
        robot: str | None,
        context: grpc.ServicerContext,
        mode: Literal["stream", "request"],
        reply_to: ReplyTo,
    ) -> Admitted | Error:
        """One observation through the intake (with this call's identity check)."""
        received = time.time_ns()
        intake = self.intake
        self.metrics.count("grpc_frames_received")
        if intake is None or not self._accepting:
            return Error(
                code=NOT_READY,
                message=f"server is {self._state}",
                robot_id=robot or "",
                server_id=self.server_id,
            )

        def identity(obs: Observation) -> None:
            self.guard.check_observation_robot(context, robot, obs.robot_id)

        return intake.admit(
            payload, robot, self._decode, mode, "grpc", reply_to, received, identity
        )

    def _call_robot(self, context: grpc.ServicerContext) -> str | None:
        """The call's robot id (metadata, bound to its certificate); aborts when refused."""
        robot = _metadata_robot(context)
        try:
            return self.guard.robot_of_call(context, robot)
        except ProtocolError as e:
            self.metrics.frames_received.inc()
            if self.intake is not None:
                _abort(context, self.intake.refuse(robot or "", e))
            _abort(context, Error(code=e.code, field=e.field, message=e.detail))
        return None  # not reached: abort raises

    def _infer(self, payload: bytes, context: grpc.ServicerContext) -> pb.ActionChunk:
        try:
            return self._infer_checked(payload, context)
        except Exception as e:
            if _aborted(context):
                raise
            log.exception("grpc_infer_failed")
            self.metrics.inference_failures.inc()
            _abort(
                context,
                Error(
                    code=INFERENCE_FAILED,
                    field="",
                    message=f"internal error: {type(e).__name__}: {e}",
                    robot_id=_metadata_robot(context) or "",
                    server_id=self.server_id,
                ),
            )
            raise  # not reached

    def _infer_checked(self, payload: bytes, context: grpc.ServicerContext) -> pb.ActionChunk:
        robot = self._call_robot(context)
        pending = _PendingInfer()
        result = self._admit(payload, robot, context, "request", pending)
        if isinstance(result, Error):
            _abort(context, result)
        assert isinstance(result, Admitted) and result.session is not None
        assert result.frame is not None and self.worker is not None
        obs = result.obs
        remaining = context.time_remaining()
        if remaining is not None and remaining <= 0:
            result.frame.take_reply()
            self._deadline_dropped(obs, None)
            _deadline_abort(context, "deadline passed before queueing")
        job = self.worker.submit_request(result.session, result.frame)
        remaining = context.time_remaining()
        if not pending.done.wait(timeout=remaining):
            self._deadline_dropped(obs, job)
            _deadline_abort(context, "deadline passed before the chunk")
        if pending.err is not None:
            _abort(context, pending.err)
        assert pending.reply is not None
        return pending.reply

    def _deadline_dropped(self, obs: Observation, job: Job | None) -> None:
        if job is not None and self.worker is not None:
            self.worker.cancel(job)  # False: already being served; its chunk goes nowhere
        self.metrics.count("infer_deadline_dropped")
        log_event(
            log, "infer_deadline_dropped", logging.WARNING, robot_id=obs.robot_id, seq=obs.seq
        )

    def _stream(
        self, requests: Iterator[bytes], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamReply]:
        robot = self._call_robot(context)
        sink = _StreamSink()
        with self._lock:
            self._sinks.add(sink)
        if not context.add_callback(lambda: self._stream_part_ended(sink)):
            self._stream_part_ended(sink)  # the call has terminated already
        reader = threading.Thread(
            target=self._read_stream,
            args=(requests, sink, robot, context),
            name=f"gendp-grpc-read-{(robot or 'any')[:32]}",
            daemon=True,
        )
        reader.start()
        stopping = False
        try:
            while context.is_active():
                try:
                    item = sink.out.get(timeout=0.5)
                except queue.Empty:
                    continue
                if item is _STREAM_END:
                    break
                if item is _SERVER_STOPPING:
                    stopping = True
                    break
                yield item
        finally:
            sink.open = False
            with self._lock:
                self._sinks.discard(sink)
        if stopping:
            context.abort(grpc.StatusCode.UNAVAILABLE, "server is stopping; reconnect")

    def _read_stream(
        self,
        requests: Iterator[bytes],
        sink: _StreamSink,
        robot: str | None,
        context: grpc.ServicerContext,
    ) -> None:
        try:
            for payload in requests:
                result = self._admit(payload, robot, context, "stream", sink)
                if isinstance(result, Error):
                    sink.error(result)
                else:
                    self._stream_serves(sink, result.obs.robot_id)
        except grpc.RpcError:
            pass  # the client went away
        except Exception:
            log.exception("grpc_stream_reader_failed")
        finally:
            sink.out.put(_STREAM_END)
            self._stream_part_ended(sink)

    def _stream_serves(self, sink: _StreamSink, robot_id: str) -> None:
        """``sink``'s stream brought an admitted frame for ``robot_id``."""
        with self._lock:
            if robot_id in sink.robots or len(sink.robots) >= MAX_STREAM_ROBOTS:
                return
            sink.robots.add(robot_id)
            self._stream_robots[robot_id] = self._stream_robots.get(robot_id, 0) + 1

    def _stream_part_ended(self, sink: _StreamSink) -> None:
        """The call terminated, or the reader finished; after both the stream is closed and
        its robots that no other open stream serves are handed to ``stream_closed``."""
        gone: list[str] = []
        with self._lock:
            sink.ends_left -= 1
            if sink.ends_left != 0:
                return
            for r in sink.robots:
                n = self._stream_robots.get(r, 0) - 1
                if n > 0:
                    self._stream_robots[r] = n
                else:
                    self._stream_robots.pop(r, None)
                    gone.append(r)
            sink.robots.clear()
        callback = self.stream_closed
        for r in gone:
            if callback is None:
                break
            try:
                callback(r)
            except Exception:
                log.exception("grpc_stream_closed_callback_failed")


def _metadata_robot(context: grpc.ServicerContext) -> str | None:
    for key, value in context.invocation_metadata() or ():
        if key == ROBOT_ID_METADATA:
            return str(value)
    return None


def _deadline_abort(context: grpc.ServicerContext, message: str) -> NoReturn:
    """The caller's own deadline passed: DEADLINE_EXCEEDED without ``gendp-error-bin`` (a
    client tells its timeout from a server's ``stale`` Error by that)."""
    context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, message)
    raise AssertionError("not reached")


def _aborted(context: grpc.ServicerContext) -> bool:
    """Whether the handler already ended the call with a status (``context.abort``)."""
    code = getattr(context, "code", None)
    return callable(code) and code() is not None


def _abort(context: grpc.ServicerContext, error: Error) -> NoReturn:
    context.set_trailing_metadata(error_metadata(error))
    context.abort(status_of(error), error_details(error))
