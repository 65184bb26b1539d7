"""Per-robot state: the latest pending observation and the observation history.

Every accepted observation enters its robot's ring of recent frames (enough to cover the
policy's observation window); only the newest waits to be served (latest wins: a newer
frame replaces an unserved one, which is counted as superseded). When a step is served,
its history is sampled from the ring at the policy's observation interval; each frame's
features are computed at most once and reused by later steps (its images are released
then).

The ring is bounded whatever the timestamps say: frames further than the window from the
newest arrival (older, or newer after a clock stepped back) leave it, and so do the oldest
beyond ``max_frames`` or ``max_bytes``. At most ``max_robots`` robots have a session; a new
robot id beyond that is refused with ``resource_exhausted`` until an idle one expires.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

from gendp_protocols.errors import RESOURCE_EXHAUSTED, ProtocolError
from gendp_protocols.messages import ActionChunk, CommittedPrefix, Error, Observation
from gendp_server.service.pipeline import FrameFeatures


class ReplyTo(Protocol):
    """Where the answer to one frame goes: a zenoh query, the robot's zenoh keys, a gRPC
    call or stream. The worker calls exactly one of the two, at most once."""

    transport: str
    """``zenoh`` or ``grpc`` (replica ownership applies to zenoh robots)."""

    def chunk(self, chunk: ActionChunk) -> None: ...
    def error(self, error: Error) -> None: ...


@dataclass(eq=False)
class Frame:
    """One accepted observation; ``obs`` is released once ``features`` exist."""

    seq: int
    capture_time_ns: int
    received_ns: int
    obs: Observation | None
    features: FrameFeatures | None = None
    decode_ms: float = 0.0
    reply_to: ReplyTo | None = None
    """Where this frame's answer goes, until the worker takes the frame (:meth:`take_reply`)."""
    prefix: CommittedPrefix | None = None
    """The observation's committed prefix (protocol 1.2), kept after ``obs`` is released."""

    def take_reply(self) -> ReplyTo | None:
        """Hand the reply over to the job serving this frame (the history keeps no transport
        object alive: a zenoh query is finalized when its job is done with it)."""
        reply_to, self.reply_to = self.reply_to, None
        return reply_to

    @property
    def nbytes(self) -> int:
        """Bytes this frame holds: its images until featurized, then its features."""
        if self.obs is not None:
            return sum(c.color.nbytes + c.depth.nbytes for c in self.obs.cameras)
        f = self.features
        if f is None:
            return 0
        return f.points.nbytes + f.semantic.nbytes + f.policy_input.nbytes


@dataclass(eq=False)
class RobotSession:
    robot_id: str
    episode_id: str
    created_ns: int = field(default_factory=time.time_ns)
    last_seen_ns: int = field(default_factory=time.time_ns)
    ring: deque[Frame] = field(default_factory=deque)
    pending: Frame | None = None
    busy: bool = False
    """A step of this robot is being computed."""
    episodes: int = 1
    period_ns: float = 0.0
    """Smoothed time between this robot's observations (0 until the second one)."""
    last_served_ns: int = field(default_factory=time.time_ns)
    """When a step of this robot was last taken (round-robin order); a new robot joins the
    back of the round (as if served when it arrived), so a flood of new ids cannot jump
    ahead of a robot already being served."""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def history_bytes(self) -> int:
        with self.lock:
            return sum(f.nbytes for f in self.ring)

    def expected_soon(self, now_ns: int, slack_ns: float) -> bool:
        """Whether this robot's next observation is due within ``slack_ns`` (it streams at a
        steady period and its last frame was less than about a period ago)."""
        return self.period_ns > 0 and now_ns - self.last_seen_ns < 1.5 * self.period_ns + slack_ns

    def history_for(self, current: Frame, obs_horizon: int, interval_s: float) -> list[Frame]:
        """``obs_horizon`` frames, oldest first, ending with ``current``.

        Frame ``k`` steps back is the one nearest ``current - k * interval`` among the
        older frames (already computed frames win ties within a third of the interval);
        at the start of an episode the oldest available frame is repeated.
        """
        with self.lock:
            older = [f for f in self.ring if f.capture_time_ns < current.capture_time_ns]
        chosen = [current]
        interval_ns = interval_s * 1e9
        for k in range(1, obs_horizon):
            if not older:
                chosen.append(chosen[-1])
                continue
            target = current.capture_time_ns - k * interval_ns

            def cost(f: Frame, target: float = target) -> float:
                bonus = interval_ns / 3 if f.features is not None else 0.0
                return abs(f.capture_time_ns - target) - bonus

            best = min(older, key=cost)
            # never go forward in time relative to the frame already picked
            if best.capture_time_ns > chosen[-1].capture_time_ns:
                best = chosen[-1]
            chosen.append(best)
        chosen.reverse()
        return chosen


class SessionRegistry:
    """All robot sessions, and the condition the inference worker waits on."""

    def __init__(
        self,
        obs_horizon: int,
        obs_interval_s: float,
        idle_s: float,
        max_robots: int | None = None,
        max_frames: int = 64,
        max_bytes: int | None = None,
    ) -> None:
        self.obs_horizon = obs_horizon
        self.obs_interval_s = obs_interval_s
        self.idle_ns = int(idle_s * 1e9)
        # keep a frame slightly older than the oldest history step
        self.window_ns = int(((obs_horizon - 1) * obs_interval_s + obs_interval_s) * 1e9)
        self.max_robots = max_robots
        self.max_frames = max(max_frames, obs_horizon)
        self.max_bytes = max_bytes
        self.sessions: dict[str, RobotSession] = {}
        self.cond = threading.Condition()

    def receive(
        self,
        obs: Observation,
        received_ns: int,
        decode_ms: float,
        reply_to: ReplyTo | None = None,
    ) -> tuple[bool, bool]:
        """Add an accepted streamed observation (it becomes the robot's pending frame; a
        ``history_only`` one only joins the history: never pending, no reply kept).
        Returns (superseded an unserved frame, new episode). Raises
        ProtocolError ``resource_exhausted`` for a new robot beyond ``max_robots``."""
        if obs.history_only:
            reply_to = None
        frame = _frame_of(obs, received_ns, decode_ms, reply_to)
        with self.cond:
            session, new_episode = self._session_for(obs, received_ns)
            self._append(session, frame)
            if obs.history_only:
                return False, new_episode
            superseded = session.pending is not None
            session.pending = frame
            self.cond.notify_all()
        return superseded, new_episode

    def add_request_frame(
        self,
        obs: Observation,
        received_ns: int,
        decode_ms: float,
        reply_to: ReplyTo | None = None,
    ) -> tuple[RobotSession, Frame, bool]:
        """Add the observation of an ``infer`` request to its robot's history (not pending).
        Returns (session, frame, new episode); raises like :meth:`receive`."""
        frame = _frame_of(obs, received_ns, decode_ms, reply_to)
        with self.cond:
            session, new_episode = self._session_for(obs, received_ns)
            self._append(session, frame)
        return session, frame, new_episode

    def _append(self, session: RobotSession, frame: Frame) -> None:
        """Add ``frame`` (the newest arrival) and trim the ring to the window, the frame
        count and the byte limit; ``frame`` itself always stays."""
        t = frame.capture_time_ns
        with session.lock:
            kept = [f for f in session.ring if abs(f.capture_time_ns - t) <= self.window_ns]
            kept.append(frame)
            del kept[: max(0, len(kept) - self.max_frames)]
            if self.max_bytes is not None:
                sizes = [f.nbytes for f in kept]
                total = sum(sizes)
                drop = 0
                while total > self.max_bytes and drop < len(kept) - 1:
                    total -= sizes[drop]
                    drop += 1
                del kept[:drop]
            session.ring = deque(kept)

    def check_room(self, robot_id: str) -> None:
        """ProtocolError ``resource_exhausted`` when ``robot_id`` has no session and the
        registry holds ``max_robots`` already. Cheap (no lock: a hint for the intake to
        refuse a flood before decoding it; :meth:`receive` checks again under the lock)."""
        if (
            self.max_robots is not None
            and robot_id not in self.sessions
            and len(self.sessions) >= self.max_robots
        ):
            raise ProtocolError(
                "robot_id",
                f"the server already tracks {self.max_robots} robots (max_robots); "
                "try again when an idle one has expired",
                RESOURCE_EXHAUSTED,
            )

    def _session_for(self, obs: Observation, now_ns: int) -> tuple[RobotSession, bool]:
        session = self.sessions.get(obs.robot_id)
        new_episode = False
        if session is None:
            self.check_room(obs.robot_id)
            session = RobotSession(obs.robot_id, obs.episode_id)
            self.sessions[obs.robot_id] = session
            new_episode = True
        elif session.episode_id != obs.episode_id:
            with session.lock:
                session.ring.clear()
            session.pending = None
            session.episode_id = obs.episode_id
            session.episodes += 1
            new_episode = True
        if not new_episode:
            gap = now_ns - session.last_seen_ns
            session.period_ns = (
                gap if session.period_ns == 0 else 0.8 * session.period_ns + 0.2 * gap
            )
        session.last_seen_ns = now_ns
        return session, new_episode

    def take_pending(self, max_n: int, exclude: set[str]) -> list[tuple[RobotSession, Frame]]:
        """Up to ``max_n`` pending frames of robots not busy, round robin (the robot served
        longest ago first, then the oldest wait); call with ``cond`` held. Marks those
        robots busy."""
        ready = [
            s
            for s in self.sessions.values()
            if s.pending is not None and not s.busy and s.robot_id not in exclude
        ]
        ready.sort(key=lambda s: (s.last_served_ns, s.pending.received_ns))  # type: ignore[union-attr]
        out = []
        now = time.time_ns()
        for s in ready[:max_n]:
            frame, s.pending = s.pending, None
            s.busy = True
            s.last_served_ns = now
            out.append((s, frame))  # type: ignore[arg-type]
        return out

    def session(self, robot_id: str) -> RobotSession | None:
        return self.sessions.get(robot_id)

    def release(self, robot_ids: list[str]) -> None:
        with self.cond:
            for r in robot_ids:
                s = self.sessions.get(r)
                if s is not None:
                    s.busy = False
            self.cond.notify_all()

    def expire_idle(self, now_ns: int) -> list[str]:
        """Forget robots silent for longer than ``idle_s``; returns their ids."""
        with self.cond:
            gone = [
                r
                for r, s in self.sessions.items()
                if not s.busy and now_ns - s.last_seen_ns > self.idle_ns
            ]
            for r in gone:
                del self.sessions[r]
        return gone

    def __len__(self) -> int:
        return len(self.sessions)


def _frame_of(
    obs: Observation, received_ns: int, decode_ms: float, reply_to: ReplyTo | None
) -> Frame:
    """The session's record of one accepted observation."""
    return Frame(
        obs.seq,
        obs.capture_time_ns,
        received_ns,
        obs,
        decode_ms=decode_ms,
        reply_to=reply_to,
        prefix=obs.committed_prefix,
    )
