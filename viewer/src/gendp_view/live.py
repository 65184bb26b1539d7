"""Live view: zenoh subscriptions -> a viewer thread -> rerun.

The zenoh callbacks only copy the payload and stamp its arrival time; decoding and
logging happen on one viewer thread. Per key the viewer keeps a bounded backlog that
drops the oldest entry when full: the latest observation and fields win (they are
large and only the newest matters), chunks and errors queue a little so that latency
series and error events are not lost to a short stall. Nothing ever blocks zenoh.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import zenoh
from gendp_protocols.codec import decode
from gendp_protocols.errors import ProtocolError
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk, Error, FieldsDebug, Observation

from gendp_view.view_logger import ViewLogger

ERROR_WAIT_NS = 1_000_000_000
"""How long an Error may wait for the observation it names (it arrives on another stream)."""

STREAMS = ("obs", "fields", "actions", "errors")
"""Kinds the live view subscribes to, in the order a viewer pass handles them."""

DEFAULT_BACKLOG: dict[str, int] = {"obs": 1, "fields": 1, "actions": 32, "errors": 64}

_EXPECT = {"obs": Observation, "fields": FieldsDebug, "actions": ActionChunk, "errors": Error}


@dataclass(frozen=True)
class Received:
    payload: bytes
    received_time_ns: int


class LatestSlots:
    """Per-stream bounded backlogs (oldest dropped) with a wake-up for the consumer."""

    def __init__(self, backlog: dict[str, int]) -> None:
        self._queues: dict[str, deque[Received]] = {k: deque(maxlen=n) for k, n in backlog.items()}
        self._cond = threading.Condition()
        self.dropped: dict[str, int] = dict.fromkeys(backlog, 0)
        self.received: dict[str, int] = dict.fromkeys(backlog, 0)

    def put(self, stream: str, item: Received) -> None:
        with self._cond:
            q = self._queues[stream]
            if len(q) == q.maxlen:
                self.dropped[stream] += 1
            q.append(item)
            self.received[stream] += 1
            self._cond.notify()

    def take_all(self, timeout_s: float) -> list[tuple[str, Received]]:
        """Everything waiting, in ``STREAMS`` order; waits up to ``timeout_s`` for some."""
        with self._cond:
            if not any(self._queues.values()):
                self._cond.wait(timeout_s)
            out = [
                (s, self._queues[s].popleft()) for s in STREAMS for _ in range(len(self._queues[s]))
            ]
        return out


class LiveView:
    """Subscribes to one robot's obs, actions, errors and fields keys and logs them.

    ``session``: an open zenoh session (the caller owns it). Call :meth:`close` (or use
    as a context manager) to stop; whatever arrived before is logged first.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        logger: ViewLogger,
        keys: Keys | None = None,
        backlog: dict[str, int] | None = None,
    ) -> None:
        self.keys = keys or Keys()
        self.robot_id = robot_id
        self.logger = logger
        self.slots = LatestSlots(backlog or DEFAULT_BACKLOG)
        self.logged: dict[str, int] = dict.fromkeys(STREAMS, 0)
        self.decode_errors = 0
        self._stop = threading.Event()
        self.key_exprs = {
            "obs": self.keys.obs(robot_id),
            "fields": self.keys.fields(robot_id),
            "actions": self.keys.actions(robot_id),
            "errors": self.keys.errors(robot_id),
        }
        self._deferred: list[tuple[Error, int]] = []
        self._thread = threading.Thread(target=self._run, name="gendp-view", daemon=True)
        self._thread.start()
        self._subscribers = [
            session.declare_subscriber(key, self._callback(stream))
            for stream, key in self.key_exprs.items()
        ]

    def _callback(self, stream: str):
        slots = self.slots

        def on_sample(sample: zenoh.Sample) -> None:
            slots.put(stream, Received(sample.payload.to_bytes(), time.time_ns()))

        return on_sample

    def _run(self) -> None:
        while True:
            stopping = self._stop.is_set()
            batch = self.slots.take_all(timeout_s=0.05)
            for stream, item in batch:
                self._handle(stream, item)
            self._log_deferred_errors(force=stopping)
            if stopping and not batch:
                return

    def _log_deferred_errors(self, force: bool) -> None:
        """Errors wait (up to ERROR_WAIT_NS) for the observation they name to arrive on its
        own stream, so they land at its capture time rather than at their arrival."""
        now = time.time_ns()
        keep: list[tuple[Error, int]] = []
        for err, t in self._deferred:
            known = self.logger.capture_time_of(err.seq) is not None
            if known or force or now - t >= ERROR_WAIT_NS:
                self.logger.log_error(err, received_time_ns=t)
                self.logged["errors"] += 1
            else:
                keep.append((err, t))
        self._deferred = keep

    def _handle(self, stream: str, item: Received) -> None:
        try:
            msg = decode(item.payload, expect=_EXPECT[stream])
        except ProtocolError as e:
            self.decode_errors += 1
            self.logger.log_viewer_warning(f"undecodable {stream} payload: {e}")
            return
        t = item.received_time_ns
        try:
            if stream == "obs":
                self.logger.log_observation(msg, received_time_ns=t)
            elif stream == "fields":
                self.logger.log_fields(msg)
            elif stream == "actions":
                self.logger.log_chunk(msg, received_time_ns=t)
            elif msg.seq is not None and self.logger.capture_time_of(msg.seq) is None:
                self._deferred.append((msg, t))
                return
            else:
                self.logger.log_error(msg, received_time_ns=t)
        except (ValueError, ImportError) as e:  # one bad message must not stop the view
            self.decode_errors += 1
            self.logger.log_viewer_warning(f"cannot show {stream} message: {e}")
            return
        self.logged[stream] += 1

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop subscribing, log what already arrived, flush the recording."""
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers = []
        self._stop.set()
        self._thread.join(timeout_s)
        self.logger.rec.flush()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
