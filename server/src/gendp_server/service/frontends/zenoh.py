"""The zenoh frontend: zenoh messages in, :class:`Intake` calls and ``reply_to`` objects out.

:meth:`ZenohFrontend.open` opens the session and the info queryable
``{prefix}/servers/{id}/info`` (answered from the server's ``info`` callable in every
state); :meth:`serve` declares the observation subscriber ``{prefix}/robots/*/obs``, the
``{prefix}/robots/*/infer`` queryable and the liveliness token
``{prefix}/alive/servers/{id}``. Each message goes to the intake with the robot id its
key names; a refused one is answered with its :class:`Error` (on the robot's errors key,
or as the query's error reply; a key naming no valid robot is counted and logged only). An
admitted frame carries its ``reply_to``: the query (``infer``), or the robot's actions and
errors keys (streamed). zenoh's callback threads never raise.

Robots leaving: with a ``robot_gone`` callback, :meth:`serve` also watches the robots'
liveliness tokens ``{prefix}/alive/robots/*`` (each ``PolicyClient`` declares its robot's
for its lifetime) and calls ``robot_gone(robot_id)`` when one disappears (the server ends
the robot's zenoh claim). zenoh runs each subscriber's callbacks on its own thread, so a
frame the robot sent just before it closed can finish admission after the token's
deletion was seen; a frame for that robot admitted within :data:`GONE_GRACE_S` of the
deletion (and before a new token of the id appears) calls ``robot_gone`` again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import zenoh
from gendp_client.session import SessionConfig, open_session
from gendp_protocols.codec import decode, encode
from gendp_protocols.errors import MALFORMED, NOT_READY, ProtocolError
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk, Error, FieldsDebug, Observation, ServerInfo
from gendp_server.service.intake import Intake
from gendp_server.service.worker import InferenceWorker

log = logging.getLogger("gendp_server.service.zenoh")

Accept = Callable[[str, str], bool]
"""``accept(robot_id, "obs" | "infer")``: False when another replica serves the robot."""
RobotGone = Callable[[str], None]
"""``robot_gone(robot_id)``: the robot's zenoh liveliness token disappeared."""

GONE_GRACE_S = 2.0
"""How long after a robot's token disappeared a frame of it admitted late (sent before the
robot closed, admitted after the deletion was seen) still counts as gone."""
MAX_GONE = 4096
"""Most recently gone robots remembered for :data:`GONE_GRACE_S` (memory bound)."""


class _QueryReply:
    """Answer one ``infer`` query; dropping the query (after the answer) finalizes it."""

    transport = "zenoh"

    def __init__(self, query: zenoh.Query, keys: Keys) -> None:
        self.query: zenoh.Query | None = query
        self.keys = keys

    def chunk(self, chunk: ActionChunk) -> None:
        key, payload = self.keys.infer(chunk.robot_id), encode(chunk)
        if self.query is not None:
            self.query.reply(key, payload)
            self.query = None

    def error(self, error: Error) -> None:
        payload = encode(error)
        if self.query is not None:
            self.query.reply_err(payload)
            self.query = None


class _RobotReply:
    """Answer a streamed frame on its robot's ``actions`` / ``errors`` keys."""

    transport = "zenoh"

    def __init__(self, frontend: ZenohFrontend, robot_id: str) -> None:
        self.frontend = frontend
        self.robot_id = robot_id

    def chunk(self, chunk: ActionChunk) -> None:
        self.frontend.put(self.frontend.keys.actions(self.robot_id), encode(chunk))

    def error(self, error: Error) -> None:
        self.frontend.put(self.frontend.keys.errors(self.robot_id), encode(error))


def decode_observation(payload: bytes, max_bytes: int) -> Observation:
    return decode(payload, expect=Observation, max_bytes=max_bytes)


class ZenohFrontend:
    """The zenoh side of one server (``server_id`` under ``keys``)."""

    def __init__(
        self,
        session_config: SessionConfig,
        keys: Keys,
        server_id: str,
        info: Callable[[], ServerInfo],
    ) -> None:
        self.session_config = session_config
        self.keys = keys
        self.server_id = server_id
        self.info = info
        self.session: zenoh.Session | None = None
        self.intake: Intake | None = None
        self.worker: InferenceWorker | None = None
        self.accept: Accept | None = None
        self.robot_gone: RobotGone | None = None
        self._gone: OrderedDict[str, float] = OrderedDict()
        """Robot id -> when its token disappeared (monotonic), for :data:`GONE_GRACE_S`."""
        self._gone_lock = threading.Lock()
        self._info_queryable: Any = None
        self._intake_entities: list[Any] = []
        self._token: Any = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._pub_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> zenoh.Session:
        """Open the session and answer info queries from now on."""
        self.session = open_session(self.session_config)
        self._info_queryable = self.session.declare_queryable(
            self.keys.server_info(self.server_id), self._on_info
        )
        return self.session

    def serve(
        self,
        intake: Intake,
        worker: InferenceWorker,
        streaming: bool = True,
        request: bool = True,
        accept: Accept | None = None,
        robot_gone: RobotGone | None = None,
    ) -> None:
        """Take observations (``streaming``) and ``infer`` queries (``request``), watch the
        robots' liveliness tokens (with ``robot_gone``), then declare the server's
        liveliness token."""
        assert self.session is not None, "open() first"
        self.intake, self.worker, self.accept = intake, worker, accept
        self.robot_gone = robot_gone
        if robot_gone is not None:
            self._intake_entities.append(
                self.session.liveliness().declare_subscriber(
                    self.keys.all_alive_robots(), self._on_robot_liveliness
                )
            )
        if streaming:
            self._intake_entities.append(
                self.session.declare_subscriber(self.keys.all_obs(), self._on_obs)
            )
        if request:
            self._intake_entities.append(
                self.session.declare_queryable(self.keys.all_infer(), self._on_infer)
            )
        self._token = self.session.liveliness().declare_token(
            self.keys.alive_server(self.server_id)
        )

    def stop_intake(self) -> None:
        """No new observations or queries (the worker may still answer what it has)."""
        for entity in self._intake_entities:
            _undeclare(entity)
        self._intake_entities.clear()

    def withdraw_token(self) -> None:
        if self._token is not None:
            _undeclare(self._token)
            self._token = None

    def close(self) -> None:
        """Undeclare everything and close the session."""
        self.stop_intake()
        self.withdraw_token()
        if self._info_queryable is not None:
            _undeclare(self._info_queryable)
            self._info_queryable = None
        with self._pub_lock:
            for p in self._publishers.values():
                _undeclare(p)
            self._publishers.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    # ------------------------------------------------------------------ out
    def put(self, key: str, payload: bytes) -> None:
        session = self.session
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

    def put_fields(self, debug: FieldsDebug) -> None:
        """Publish a chunk's FieldsDebug on its robot's ``fields`` key."""
        self.put(self.keys.fields(debug.robot_id), encode(debug))

    def _put_error(self, error: Error) -> None:
        if not error.robot_id:
            return  # the key named no valid robot: counted and logged by the intake
        try:
            self.put(self.keys.errors(error.robot_id), encode(error))
        except Exception:
            log.exception("error_put_failed")

    # ------------------------------------------------------------------ in
    def _key_robot(self, key: str, what: str) -> str | None:
        """The robot id the key names, or None when another replica serves it."""
        robot_id = self.keys.robot_id_of(key)
        if self.accept is not None and not self.accept(robot_id, what):
            return None
        return robot_id

    def _on_obs(self, sample: zenoh.Sample) -> None:
        received = time.time_ns()
        try:
            robot_id = self._key_robot(str(sample.key_expr), "obs")
            if robot_id is None or self.intake is None:
                return
            result = self.intake.admit(
                sample.payload.to_bytes(),
                robot_id,
                decode_observation,
                "stream",
                "zenoh",
                _RobotReply(self, robot_id),
                received,
            )
            if isinstance(result, Error):
                self._put_error(result)
            else:
                self._gone_again(robot_id)
        except Exception:  # never raise into zenoh
            log.exception("obs_callback_failed")

    def _on_infer(self, query: zenoh.Query) -> None:
        received = time.time_ns()
        try:
            robot_id = self._key_robot(str(query.key_expr), "infer")
            if robot_id is None:
                return  # the owner answers; dropping the query finalizes our part unanswered
            if self.intake is None or self.worker is None:
                raise ProtocolError("", "server is not ready", NOT_READY)
            payload = query.payload.to_bytes() if query.payload is not None else None
            reply = _QueryReply(query, self.keys)
            result = self.intake.admit(
                payload, robot_id, decode_observation, "request", "zenoh", reply, received
            )
            if isinstance(result, Error):
                reply.error(result)
                return
            assert result.session is not None and result.frame is not None
            self._gone_again(robot_id)
            self.worker.submit_request(result.session, result.frame)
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
                    code=MALFORMED,
                    field="payload",
                    message=f"{type(e).__name__}: {e}",
                    server_id=self.server_id,
                ),
            )

    def _on_robot_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            robot_id = self.keys.alive_robot_id_of(str(sample.key_expr))
            now = time.monotonic()
            with self._gone_lock:
                if sample.kind != zenoh.SampleKind.DELETE:
                    self._gone.pop(robot_id, None)  # a (new) token of this id: alive again
                    return
                self._gone[robot_id] = now
                self._gone.move_to_end(robot_id)
                while self._gone and (
                    len(self._gone) > MAX_GONE
                    or now - next(iter(self._gone.values())) > GONE_GRACE_S
                ):
                    self._gone.popitem(last=False)
            if self.robot_gone is not None:
                self.robot_gone(robot_id)
        except ValueError:
            log.debug("liveliness key names no valid robot: %s", sample.key_expr)
        except Exception:  # never raise into zenoh
            log.exception("robot_liveliness_callback_failed")

    def _gone_again(self, robot_id: str) -> None:
        """A frame of ``robot_id`` was just admitted: if its token disappeared less than
        :data:`GONE_GRACE_S` ago, the frame was sent before the robot left (see the module
        docstring), so the robot counts as gone once more."""
        if self.robot_gone is None:
            return
        with self._gone_lock:
            gone = self._gone.get(robot_id)
        if gone is not None and time.monotonic() - gone < GONE_GRACE_S:
            self.robot_gone(robot_id)

    def _on_info(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys.server_info(self.server_id), encode(self.info()))
        except Exception:
            log.exception("info_reply_failed")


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
