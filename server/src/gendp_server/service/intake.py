"""Admission of observations, the same for every transport.

:class:`Intake` takes one message as bytes, with the robot id its transport names (the
zenoh key's robot, the gRPC call's ``gendp-robot-id``), and either admits it into the
robot's session or returns the :class:`Error` to answer it with. In order:

1. readiness (``not_ready``), the payload size (``too_large``);
2. decode (the transport's decoder: msgpack or protobuf; total decoded bytes bounded);
3. the robot ids: the transport's and the body's follow the one id rule
   (:func:`gendp_protocols.keys.check_robot_id`), agree, and are on the allow-list;
4. the checks against the checkpoint (:func:`~gendp_server.service.validation.check_observation`:
   cameras, image size, intrinsics, depth, proprio sizes, capture time skew, staleness);
5. the transport's own hooks (identity, transport claims), then the session: a new episode,
   the robot cap (``resource_exhausted``), the history.

Every message is counted once (``frames_received``), every refusal once by its code
(``frames_rejected_{code}``, or ``frames_dropped_stale``) and logged; an error carries the
frame's ``seq`` whenever the message could be read that far. The intake knows no
transport: frontends turn its result into their replies.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from gendp_protocols.errors import (
    INVALID_FIELD,
    MALFORMED,
    NOT_READY,
    STALE,
    TOO_LARGE,
    UNKNOWN_ROBOT,
    ProtocolError,
)
from gendp_protocols.keys import check_robot_id
from gendp_protocols.messages import Error, Observation
from gendp_server.service.logs import log_event
from gendp_server.service.metrics import ServiceMetrics
from gendp_server.service.pipeline import PipelineSpec
from gendp_server.service.sessions import Frame, ReplyTo, RobotSession, SessionRegistry
from gendp_server.service.validation import check_observation

log = logging.getLogger("gendp_server.service.intake")

Decoder = Callable[[bytes, int], Observation]
"""``decoder(payload, max_bytes)`` -> Observation, raising ProtocolError naming the field."""
Hook = Callable[[Observation, str], None]
"""``hook(obs, transport)`` after the checks; raises ProtocolError to refuse the frame."""


@dataclass(frozen=True)
class IntakeLimits:
    """The settings admission needs (from :class:`~gendp_server.service.config.ServerSettings`)."""

    max_message_bytes: int
    max_obs_age_s: float
    max_future_skew_s: float | None = 5.0
    allow_nan_depth: bool = False
    robots: frozenset[str] | None = None
    """Allowed robot ids; None allows any."""

    @classmethod
    def of(cls, settings: Any) -> IntakeLimits:
        return cls(
            max_message_bytes=settings.max_message_bytes,
            max_obs_age_s=settings.max_obs_age_s,
            max_future_skew_s=settings.max_future_skew_s,
            allow_nan_depth=settings.allow_nan_depth,
            robots=frozenset(settings.robots) if settings.robots is not None else None,
        )


@dataclass
class Admitted:
    """An accepted observation, in its robot's session (``frame`` is its history entry)."""

    obs: Observation
    session: RobotSession | None
    """Set for requests (the worker's job is built from it); None for streamed frames."""
    frame: Frame | None
    decode_ms: float


class Intake:
    """Admission for one server (see the module docstring)."""

    def __init__(
        self,
        limits: IntakeLimits,
        spec: PipelineSpec,
        registry: SessionRegistry,
        metrics: ServiceMetrics,
        server_id: str,
        is_open: Callable[[], bool],
        hooks: Sequence[Hook] = (),
    ) -> None:
        self.limits = limits
        self.spec = spec
        self.registry = registry
        self.metrics = metrics
        self.server_id = server_id
        self.is_open = is_open
        self.hooks = list(hooks)

    # ------------------------------------------------------------------ errors
    def error(
        self,
        code: str,
        field: str,
        message: str,
        robot_id: str = "",
        seq: int | None = None,
        episode_id: str | None = None,
    ) -> Error:
        return Error(
            code=code,
            field=field,
            message=message,
            robot_id=robot_id,
            seq=seq,
            server_id=self.server_id,
            episode_id=episode_id or "",
        )

    def refuse(self, robot_id: str, e: ProtocolError, seq: int | None = None) -> Error:
        """Count, log and build the Error for a refused frame."""
        if e.code == STALE:
            self.metrics.frames_dropped.labels("stale").inc()
        elif e.code != NOT_READY:
            self.metrics.frames_rejected.labels(e.code).inc()
        seq = e.seq if seq is None else seq
        log_event(
            log,
            "rejected",
            logging.WARNING,
            robot_id=robot_id[:128],
            code=e.code,
            field=e.field,
            detail=e.detail[:500],
            seq=seq,
        )
        return self.error(e.code, e.field, e.detail, robot_id, seq, e.episode_id)

    # ------------------------------------------------------------------ admission
    def admit(
        self,
        payload: bytes | None,
        transport_robot: str | None,
        decoder: Decoder,
        mode: Literal["stream", "request"],
        transport: str,
        reply_to: ReplyTo | None = None,
        received_ns: int | None = None,
        call_check: Callable[[Observation], None] | None = None,
    ) -> Admitted | Error:
        """Admit one message (see the module docstring). ``transport_robot`` is the robot id
        the transport names (None: the body's own); ``reply_to`` (where the answer goes)
        goes with the frame to the worker; ``call_check`` is this call's own check (the
        caller's identity) run with the hooks. Never raises."""
        received_ns = time.time_ns() if received_ns is None else received_ns
        self.metrics.frames_received.inc()
        robot = transport_robot if transport_robot is not None and _valid(transport_robot) else ""
        obs: Observation | None = None
        try:
            obs, decode_ms = self._check(payload, transport_robot, decoder, transport, call_check)
            robot = obs.robot_id
            if mode == "stream":
                superseded, new_episode = self.registry.receive(
                    obs, received_ns, decode_ms, reply_to
                )
                if superseded:
                    self.metrics.frames_dropped.labels("superseded").inc()
                admitted = Admitted(obs, None, None, decode_ms)
            else:
                session, frame, new_episode = self.registry.add_request_frame(
                    obs, received_ns, decode_ms, reply_to
                )
                admitted = Admitted(obs, session, frame, decode_ms)
        except ProtocolError as e:
            if obs is not None and e.episode_id is None:
                e.episode_id = obs.episode_id
            return self.refuse(robot, e, obs.seq if obs is not None else None)
        except Exception as e:  # a bug or an input nobody foresaw: still an answer
            log.exception("intake_failed")
            return self.refuse(
                robot,
                ProtocolError("payload", f"{type(e).__name__}: {e}", MALFORMED),
                obs.seq if obs is not None else None,
            )
        self.metrics.stage_seconds.labels("decode").observe(decode_ms * 1e-3)
        self.metrics.history_bytes.labels(obs.robot_id).set(self._history_bytes(obs.robot_id))
        if new_episode:
            self.metrics.episodes.inc()
            self.metrics.sessions.set(len(self.registry))
            log_event(log, "episode", robot_id=obs.robot_id, episode_id=obs.episode_id, seq=obs.seq)
        return admitted

    def _history_bytes(self, robot_id: str) -> int:
        session = self.registry.session(robot_id)
        return session.history_bytes() if session is not None else 0

    def _check(
        self,
        payload: bytes | None,
        transport_robot: str | None,
        decoder: Decoder,
        transport: str,
        call_check: Callable[[Observation], None] | None,
    ) -> tuple[Observation, float]:
        t = time.perf_counter()
        lim = self.limits
        if not self.is_open():
            raise ProtocolError("", "server is not ready", NOT_READY)
        if payload is None:
            raise ProtocolError("payload", "the message carries no Observation", MALFORMED)
        if len(payload) > lim.max_message_bytes:
            raise ProtocolError(
                "payload",
                f"{len(payload)} bytes exceed the limit of {lim.max_message_bytes}",
                TOO_LARGE,
            )
        if transport_robot is not None and _valid(transport_robot):
            # A new robot beyond max_robots is refused before its frame is decoded, so a
            # flood of new ids costs the robots already served next to nothing (its seq
            # stays unknown: reading it would mean decoding the frame).
            self.registry.check_room(transport_robot)
        obs = decoder(payload, lim.max_message_bytes)
        try:
            if call_check is not None:  # the caller's identity first: who may send this
                call_check(obs)
            if transport_robot is not None:
                _check_id(transport_robot)
            _check_id(obs.robot_id)
            if transport_robot is not None and obs.robot_id != transport_robot:
                raise ProtocolError(
                    "robot_id",
                    f"{obs.robot_id!r} does not match the {transport} robot id {transport_robot!r}",
                    INVALID_FIELD,
                )
            if lim.robots is not None and obs.robot_id not in lim.robots:
                raise ProtocolError(
                    "robot_id",
                    f"robot {obs.robot_id!r} is not served by this server",
                    UNKNOWN_ROBOT,
                )
            check_observation(
                obs,
                self.spec,
                obs.robot_id,
                None,
                lim.max_obs_age_s,
                lim.allow_nan_depth,
                max_future_s=lim.max_future_skew_s,
            )
            for hook in self.hooks:
                hook(obs, transport)
        except ProtocolError as e:
            e.seq = obs.seq
            e.episode_id = obs.episode_id
            raise
        return obs, (time.perf_counter() - t) * 1e3


def _valid(robot_id: str) -> bool:
    try:
        check_robot_id(robot_id)
    except ValueError:
        return False
    return True


def _check_id(robot_id: str) -> None:
    try:
        check_robot_id(robot_id)
    except ValueError as e:
        raise ProtocolError("robot_id", str(e), INVALID_FIELD) from None
