"""Teleoperated recording: leaders drive the puppets at 50 Hz; episodes go to the episode store.

Keys: ``s`` start an episode (or stop it: success), ``f`` stop and mark it failed, ``d``
discard it, ``x`` emergency stop, ``q`` quit (an open episode is discarded).
Every ``record_every`` control periods (by time) the newest camera frames, the puppet state and the
leader command (the action, ALOHA convention) are appended; the writes run on a writer
thread so a slow disk never stalls the control loop.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np
from gendp_protocols.episodes import EpisodeStore, EpisodeWriter

from gendp_robot.arms.rig import ArmRig
from gendp_robot.cameras.capture import CameraRig
from gendp_robot.config import RobotConfig
from gendp_robot.control_loop import RateLoop
from gendp_robot.estop import EStop
from gendp_robot.keys import KeyReader
from gendp_robot.observation import make_observation
from gendp_robot.safety import CommandLimiter, RefusalLog

log = logging.getLogger(__name__)


@dataclass
class RecordingSummary:
    finished: list[tuple[str, bool | None]] = field(default_factory=list)  # (id, success)
    discarded: int = 0
    steps: int = 0


class _WriterThread:
    """Serializes appends / finish / discard of the open episode off the control thread."""

    def __init__(self) -> None:
        self.q: queue.Queue = queue.Queue()
        self.thread = threading.Thread(target=self._run, name="episode-writer", daemon=True)
        self.thread.start()
        self.error: BaseException | None = None

    def _run(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            fn, args = item
            try:
                fn(*args)
            except BaseException as e:  # noqa: BLE001 - surfaced to the control loop
                self.error = e
                log.exception("episode write failed")
            finally:
                self.q.task_done()

    def submit(self, fn, *args) -> None:
        self.q.put((fn, args))

    def close(self) -> None:
        self.q.join()
        self.q.put(None)
        self.thread.join(5.0)


class TeleopRecorder:
    def __init__(
        self,
        config: RobotConfig,
        rig: ArmRig,
        cameras: CameraRig,
        store: EpisodeStore,
        keys: KeyReader,
        estop: EStop,
        T_world_base: np.ndarray,
        task: str = "",
    ) -> None:
        self.config = config
        self.rig = rig
        self.cameras = cameras
        self.store = store
        self.keys = keys
        self.estop = estop
        self.T_world_base = T_world_base
        self.task = task
        self.refusals = RefusalLog()
        self.limiter = CommandLimiter(config.safety, len(config.arms))
        self.loop = RateLoop(config.control.rate_hz, self._tick)
        self.summary = RecordingSummary()
        self._writer_thread = _WriterThread()
        self._episode: EpisodeWriter | None = None
        self._episode_id = ""
        self._seq = 0
        self._record_period_ns = round(1e9 * config.control.record_every / config.control.rate_hz)
        self._next_record_ns = 0
        self._command: np.ndarray | None = None
        self._estop_seen_ns: int | None = None
        self.torque_disabled = False

    @property
    def recording(self) -> bool:
        return self._episode is not None

    # --------------------------------------------------------------- episodes
    def start_episode(self) -> None:
        if self._episode is not None:
            return
        self._episode_id = (
            f"{self.config.robot_id}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
        )
        meta = {
            "episode_id": self._episode_id,
            "robot_id": self.config.robot_id,
            "source": "teleop",
            "task": self.task,
            "action_space": "joint_pos",
            "control_hz": self.config.control.rate_hz,
            "record_hz": self.config.control.rate_hz / self.config.control.record_every,
            "cameras": [c.name for c in self.config.cameras],
            "arms": [a.name for a in self.config.arms],
        }
        self._episode = self.store.begin_episode(meta)
        self._seq = 0
        self._next_record_ns = 0
        log.info("episode %s: recording", self._episode_id)

    def stop_episode(self, success: bool | None) -> None:
        if self._episode is None:
            return
        self._writer_thread.submit(self._episode.finish, success)
        self.summary.finished.append((self._episode_id, success))
        log.info(
            "episode %s: finished (success=%s, %d steps)", self._episode_id, success, self._seq
        )
        self._episode = None

    def discard_episode(self) -> None:
        if self._episode is None:
            return
        self._writer_thread.submit(self._episode.discard)
        self.summary.discarded += 1
        log.info("episode %s: discarded", self._episode_id)
        self._episode = None

    def _handle_key(self, key: str) -> bool:
        """False to end the session."""
        if key == "s":
            if self.recording:
                self.stop_episode(True)
            else:
                self.start_episode()
        elif key == "f":
            self.stop_episode(False)
        elif key == "d":
            self.discard_episode()
        elif key == "x":
            self.estop.trigger("key x")
        elif key == "q":
            self.discard_episode()
            return False
        return True

    # --------------------------------------------------------------- loop
    def _tick(self, t_ns: int, k: int) -> bool:
        if self._writer_thread.error is not None:
            raise RuntimeError("episode writer failed") from self._writer_thread.error
        while (key := self.keys.get()) is not None:
            if not self._handle_key(key):
                return False
        puppet = self.rig.read_puppets()
        if self._command is None:
            self._command = puppet.copy()
        if self.estop.triggered:
            self.discard_episode()
            if self._estop_seen_ns is None:
                self._estop_seen_ns = t_ns
            if (t_ns - self._estop_seen_ns) * 1e-9 >= self.estop.hold_s:
                self.rig.set_puppet_torque(False)
                self.torque_disabled = True
                return False
            self.rig.write_puppets(self._command)
            return True
        leader = self.rig.read_leaders()
        result = self.limiter.limit(leader, self._command)
        for reason in result.clamped:
            self.refusals.clamp(reason, f"teleop tick {k}")
        self._command = result.command
        self.rig.write_puppets(self._command)
        if self._episode is not None and t_ns >= self._next_record_ns:
            # On time, not on tick count: a skipped (overrun) tick must not drop a frame.
            self._next_record_ns += self._record_period_ns
            if self._next_record_ns <= t_ns:
                self._next_record_ns = t_ns + self._record_period_ns
            obs = make_observation(
                self.config.robot_id,
                self._episode_id,
                self._seq,
                self.cameras.frames(),
                puppet,
                self.T_world_base,
                demo_action=leader,
            )
            self._writer_thread.submit(self._episode.append, obs, leader.astype(np.float32))
            self._seq += 1
            self.summary.steps += 1
        return True

    def run(self, duration_s: float | None = None, autostart: bool = False) -> RecordingSummary:
        """Record until ``q``, e-stop or ``duration_s``. ``autostart``: begin an episode at
        once and, if it is still open when the time is up, finish it with success unknown
        (headless use). Otherwise an open episode is discarded."""
        completed = False
        try:
            if autostart:
                self.start_episode()
            self.loop.run(duration_s)
            completed = True
        finally:
            if self._episode is not None:
                if autostart and completed and not self.estop.triggered:
                    self.stop_episode(None)
                else:
                    self.discard_episode()
            self._writer_thread.close()
        return self.summary
