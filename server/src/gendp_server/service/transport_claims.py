"""One transport per robot id at a time: no session shared between zenoh and gRPC.

Sessions (history ring, episode, pending frame) are keyed by robot id alone, for every
transport. So that a frame arriving over the other transport can never enter a robot's
history, clear its episode or supersede its pending frame, admission asks
:meth:`TransportClaims.admit` after a frame has passed its checks: the first transport
that brings a valid frame for a robot id holds that id; frames for the id on the other
transport meanwhile are refused with ``conflict``, naming the transport that holds it.

A claim ends with its robot: the frontends call :meth:`TransportClaims.release` when the
robot's connection on the holding transport goes away (its zenoh liveliness token
``{prefix}/alive/robots/{id}`` disappears; the last gRPC ``Stream`` that brought frames
for it closes), so the robot may come back over the other transport at once. A release
names its transport and ends only a claim that transport holds: one transport's
disconnect never frees an id the other one holds. Where no such signal comes (a zenoh
publisher without a token, unary gRPC calls, a link that dies without closing), the claim
expires after the robot has been silent on it for ``idle_s`` (the session idle time,
after which the session itself is gone). Sessions stay keyed by robot id
(``sessions.py`` unchanged).
"""

from __future__ import annotations

import threading
import time

from gendp_protocols.errors import CONFLICT, ProtocolError

PRUNE_EVERY = 1024
"""Forget expired claims after this many admissions (memory bounded by live robots)."""


class TransportClaims:
    """Which transport holds each robot id right now."""

    def __init__(self, idle_s: float) -> None:
        self.idle_s = idle_s
        self._held: dict[str, tuple[str, float]] = {}
        self._lock = threading.Lock()
        self._admitted = 0

    def admit(self, robot_id: str, transport: str, now: float | None = None) -> None:
        """Claim or refresh ``robot_id`` for ``transport``; raise ``conflict`` while another
        transport holds it."""
        t = time.monotonic() if now is None else now
        with self._lock:
            held = self._held.get(robot_id)
            if held is not None and held[0] != transport and t - held[1] < self.idle_s:
                raise ProtocolError(
                    "robot_id",
                    f"robot {robot_id!r} is being served over {held[0]}; frames for it over "
                    f"{transport} are refused until that robot disconnects or has been "
                    f"silent for {self.idle_s:g} s",
                    CONFLICT,
                )
            self._held[robot_id] = (transport, t)
            self._admitted += 1
            if self._admitted % PRUNE_EVERY == 0:
                self._held = {
                    r: (tr, seen) for r, (tr, seen) in self._held.items() if t - seen < self.idle_s
                }

    def release(self, robot_id: str, transport: str, now: float | None = None) -> bool:
        """End ``robot_id``'s claim if ``transport`` holds it (its robot disconnected from
        that transport); a claim held by another transport is left as it is. Returns
        whether a live claim ended (False also for one that had expired already)."""
        t = time.monotonic() if now is None else now
        with self._lock:
            held = self._held.get(robot_id)
            if held is None or held[0] != transport:
                return False
            del self._held[robot_id]
            return t - held[1] < self.idle_s

    def holder(self, robot_id: str, now: float | None = None) -> str | None:
        """The transport holding ``robot_id``, or None."""
        t = time.monotonic() if now is None else now
        with self._lock:
            held = self._held.get(robot_id)
        return held[0] if held is not None and t - held[1] < self.idle_s else None
