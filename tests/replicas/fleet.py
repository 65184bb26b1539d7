"""Robots streaming to a set of server replicas on loopback, recording every chunk.

Used by ``tests/replicas`` and ``bench/failover.py``. Each robot has its own zenoh session
(peer, scouting off) connected to every replica's endpoint, a :class:`PolicyClient`, and a
thread publishing synthetic 4-camera frames at ``rate_hz``. Besides what the client
delivers (first chunk per observation), a raw subscriber on the robot's ``actions`` key
records *every* chunk that arrives, so duplicates from two replicas would be seen.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from gendp_client.policy_client import PolicyClient
from gendp_client.session import SessionConfig, open_session
from gendp_protocols.codec import decode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk

from tests.e2e.server_fixture import FrameSource

REPLICA_IMAGE = (96, 128)


@dataclass(frozen=True)
class Arrival:
    """One chunk as it arrived: ``t`` is ``time.monotonic()`` at arrival."""

    t: float
    server_id: str
    episode_id: str
    obs_seq: int


class StreamingRobot:
    def __init__(
        self,
        robot_id: str,
        endpoints: list[str],
        rate_hz: float = 10.0,
        image_size: tuple[int, int] = REPLICA_IMAGE,
        keys: Keys = Keys(),
    ) -> None:
        self.robot_id = robot_id
        self.period_s = 1.0 / rate_hz
        self.frames = FrameSource(robot_id, image_size=image_size, episode_id=f"{robot_id}-ep")
        self._lock = threading.Lock()
        self.raw: list[Arrival] = []
        """Every chunk on the actions key (duplicates included)."""
        self.delivered: list[Arrival] = []
        """What PolicyClient delivered through ``on_chunk``."""
        self.switches: list[tuple[float, str, str]] = []
        self.server_down_at: dict[str, float] = {}
        """When this robot's client saw each server's liveliness token go (monotonic)."""
        self.session = open_session(SessionConfig(mode="peer", listen=[], connect=endpoints))
        self._raw_sub = self.session.declare_subscriber(keys.actions(robot_id), self._on_raw)
        self.client = PolicyClient(
            self.session,
            robot_id,
            keys=keys,
            on_chunk=self._on_chunk,
            on_server_switch=self._on_switch,
            on_server=self._on_server,
        )
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"robot-{robot_id}", daemon=True)

    def _on_raw(self, sample: object) -> None:
        chunk = decode(sample.payload.to_bytes(), expect=ActionChunk)  # type: ignore[attr-defined]
        a = Arrival(time.monotonic(), chunk.server_id, chunk.episode_id, chunk.obs_seq)
        with self._lock:
            self.raw.append(a)

    def _on_chunk(self, chunk: ActionChunk) -> None:
        a = Arrival(time.monotonic(), chunk.server_id, chunk.episode_id, chunk.obs_seq)
        with self._lock:
            self.delivered.append(a)

    def _on_switch(self, old: str, new: str) -> None:
        with self._lock:
            self.switches.append((time.monotonic(), old, new))

    def _on_server(self, server_id: str, alive: bool) -> None:
        if not alive:
            with self._lock:
                self.server_down_at[server_id] = time.monotonic()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.client.publish(self.frames.next())
            except Exception:  # session closing
                return
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def start(self) -> StreamingRobot:
        self._thread.start()
        return self

    def arrivals(self, since: float = 0.0, raw: bool = True) -> list[Arrival]:
        with self._lock:
            return [a for a in (self.raw if raw else self.delivered) if a.t >= since]

    def first_from(self, server_id: str, since: float) -> float | None:
        """Arrival time of the first chunk from ``server_id`` at or after ``since``."""
        for a in self.arrivals(since):
            if a.server_id == server_id:
                return a.t
        return None

    def duplicates(self) -> list[tuple[str, int]]:
        """(episode_id, obs_seq) keys that arrived more than once on the wire."""
        seen: set[tuple[str, int]] = set()
        dup = []
        for a in self.arrivals():
            key = (a.episode_id, a.obs_seq)
            if key in seen:
                dup.append(key)
            seen.add(key)
        return dup

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.client.close()
        try:
            self._raw_sub.undeclare()
        except Exception:
            pass
        self.session.close()


def wait_for(predicate: object, timeout_s: float, poll_s: float = 0.05) -> bool:
    """Poll ``predicate()`` until true or ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(poll_s)
    return bool(predicate())  # type: ignore[operator]


def replica_args(peer_endpoints: list[str], assign: dict[str, str] | None = None) -> list[str]:
    """``gendp-server serve`` flags of one replica that connects to the others."""
    args = ["--replicas", "--no-grpc", "--torch-threads", "1", "--num-inference-steps", "2"]
    for e in peer_endpoints:
        args += ["--connect", e]
    for robot, server in (assign or {}).items():
        args += ["--assign", f"{robot}={server}"]
    return args
