"""Teleoperated recording: leaders drive the puppets at 50 Hz; episodes go to the episode store.

Start (ALOHA's): puppets and leaders move to the start pose at a bounded speed, the
leaders go limp, and the puppets follow only once the operator closes every leader gripper.

Keys: ``s`` start an episode (or stop it: success), ``f`` stop and mark it failed, ``d``
discard it, ``x`` or space: safe stop (a second press: hard stop), ``q`` quit (an open
episode is discarded). A dropped status packet is retried and the last command held;
only ``max_consecutive_bus_errors`` misses in a row stop the session. A recorded leader
gripper outside [0, 1] by more than ``safety.gripper_range_margin`` discards the episode
(the gripper mapping is wrong: run ``gendp-robot calibrate-grippers``).
Every ``record_every`` control periods (by time) one step is appended, for the instant
``record_delay_ns`` (two frame periods of the slowest camera) before the tick: each camera's
frame nearest that instant (`CameraRig.frames(at_ns=...)`), and the puppet state and the
leader reading (the action, ALOHA convention) of the control tick nearest it, from the
loop's recent readings. The steps lie on a regular grid (the policy's ``dt``
apart) and each step's pictures, state and action show one instant, as Diffusion Policy's
real-robot recorder aligns its streams. The newest frames are tens of milliseconds older
than the tick that would record them (exposure, USB, the frame period); stored beside
the tick's leader, each step taught the policy an action already under way in its
picture (what the dress rehearsal found). The writes run on a writer thread so a slow
disk never stalls the control loop.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from gendp_protocols.episodes import EpisodeStore, EpisodeWriter

from gendp_robot.arms.bus import DynamixelError
from gendp_robot.arms.rig import ArmRig
from gendp_robot.cameras.capture import CameraRig, StaleCameraError
from gendp_robot.config import START_POSE_RAD, RobotConfig
from gendp_robot.control_loop import RateLoop
from gendp_robot.estop import EStop
from gendp_robot.keys import KeyReader
from gendp_robot.observation import make_observation
from gendp_robot.safety import ARM_DIM, CommandLimiter, RefusalLog
from gendp_robot.stopping import BusGuard, HardwareErrorPoller, StopSequence

log = logging.getLogger(__name__)

GRIPPER = ARM_DIM - 1  # index of the normalized gripper in an arm's state


@dataclass
class RecordingSummary:
    finished: list[tuple[str, bool | None]] = field(default_factory=list)  # (id, success)
    discarded: int = 0
    steps: int = 0
    out_of_range: list[str] = field(default_factory=list)  # why episodes were refused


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
        self.limiter = CommandLimiter(config.safety, len(config.arms), T_world_base)
        self.loop = RateLoop(config.control.rate_hz, self._tick)
        self.summary = RecordingSummary()
        self._writer_thread = _WriterThread()
        self._episode: EpisodeWriter | None = None
        self._episode_id = ""
        self._seq = 0
        self._record_period_ns = round(1e9 * config.control.record_every / config.control.rate_hz)
        self._next_record_ns = 0
        self._command: np.ndarray | None = None
        slowest = min((c.fps for c in config.cameras), default=30)
        self.record_delay_ns = round(2e9 / slowest)
        # (t_ns, puppet, leader) of the following ticks: a second beyond the record delay
        self._readings: deque[tuple[int, np.ndarray, np.ndarray]] = deque(
            maxlen=max(1, round(config.control.rate_hz * (1.0 + self.record_delay_ns * 1e-9)))
        )
        c = config.control
        self.guard = BusGuard(
            estop, self.refusals, c.bus_read_retries, c.max_consecutive_bus_errors
        )
        self.poller = HardwareErrorPoller(
            rig.puppets + rig.leaders, estop, c.hardware_error_poll_every
        )
        self.stopper = StopSequence(rig, estop, config.safety, c.rate_hz, self.refusals)
        self.phase = "start_pose" if c.teleop_start_pose else "follow"
        self._leader_command: np.ndarray | None = None
        self._settle_ticks = 0
        self._start_step = config.safety.stop_speed_rad_s / c.rate_hz
        self._start_pose = np.tile(np.append(np.asarray(START_POSE_RAD), 0.0), len(config.arms))
        self._margin = config.safety.gripper_range_margin

    @property
    def torque_disabled(self) -> bool:
        return self.stopper.torque_disabled

    @property
    def hardware_fault(self) -> str | None:
        return self.poller.fault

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
        elif key in ("x", " "):
            self.estop.trigger(f"key {key!r}")
        elif key == "q":
            self.discard_episode()
            return False
        return True

    # --------------------------------------------------------------- loop
    def _towards(self, command: np.ndarray, target: np.ndarray) -> np.ndarray:
        """One bounded step of the 6 joints per arm toward ``target`` (grippers stay)."""
        delta = np.clip(target - command, -self._start_step, self._start_step)
        delta.reshape(-1, ARM_DIM)[:, GRIPPER] = 0.0
        return command + delta

    def _start_pose_tick(self, leader: np.ndarray | None) -> bool:
        """Puppets and leaders (torque on) to the start pose; then the leaders go limp."""
        if self._leader_command is None:
            if leader is None:
                self.stopper.write(self._command)
                return True
            self.rig.set_leader_torque(True)
            self._leader_command = leader.copy()
            log.info("teleop: moving puppets and leaders to the start pose")
        target = self._start_pose.copy()
        target.reshape(-1, ARM_DIM)[:, GRIPPER] = self._command.reshape(-1, ARM_DIM)[:, GRIPPER]
        self._command = self._towards(self._command, target)
        lead_target = self._start_pose.copy()
        lead_target.reshape(-1, ARM_DIM)[:, GRIPPER] = self._leader_command.reshape(-1, ARM_DIM)[
            :, GRIPPER
        ]
        self._leader_command = self._towards(self._leader_command, lead_target)
        self.stopper.write(self._command)
        try:
            self.rig.write_leaders(self._leader_command)
        except DynamixelError as e:
            self.refusals.refuse("bus_error", str(e))
        arrived = np.abs(self._command - target).max() < 1e-9 and (
            np.abs(self._leader_command - lead_target).max() < 1e-9
        )
        self._settle_ticks = self._settle_ticks + 1 if arrived else 0
        if self._settle_ticks >= round(0.3 * self.config.control.rate_hz):
            self.rig.set_leader_torque(False)
            self.phase = "wait_grip"
            log.info("teleop: at the start pose; close the leader grippers to start")
        return True

    def _check_grippers(self, leader: np.ndarray) -> str | None:
        grippers = leader.reshape(-1, ARM_DIM)[:, GRIPPER]
        for arm, g in zip(self.config.arms, grippers):
            if g < -self._margin or g > 1.0 + self._margin:
                return (
                    f"arm {arm.name}: leader gripper reads {g:.2f} (normalized, 0 closed .. 1 "
                    f"open): the gripper limits in the robot config do not fit this leader. "
                    f"Run `gendp-robot --config ROBOT.yaml calibrate-grippers` (or set preset "
                    f"aloha1 / aloha2)"
                )
        return None

    def readings_at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(puppet, leader) of the following tick nearest ``t_ns`` (the step's instant)."""
        _, puppet, leader = min(self._readings, key=lambda r: abs(r[0] - t_ns))
        return puppet, leader

    def _tick(self, t_ns: int, k: int) -> bool:
        if self._writer_thread.error is not None:
            raise RuntimeError("episode writer failed") from self._writer_thread.error
        while (key := self.keys.get()) is not None:
            if not self._handle_key(key):
                return False
        puppet = self.guard.read(self.rig.read_puppets)
        self.poller.tick(k, self.guard)
        if self._command is None:
            if puppet is None:
                return True
            self._command = puppet.copy()
        if self.estop.triggered:
            self.discard_episode()
            self._command, keep_going = self.stopper.tick(t_ns, self._command, puppet)
            return keep_going
        leader = self.guard.read(self.rig.read_leaders)
        if self.phase == "start_pose":
            return self._start_pose_tick(leader)
        if leader is None or puppet is None:
            self.stopper.write(self._command)  # a missed reading: hold the last command
            return True
        if self.phase == "wait_grip":
            self.stopper.write(self._command)
            if np.all(
                leader.reshape(-1, ARM_DIM)[:, GRIPPER] < self.config.control.teleop_grip_to_start
            ):
                self.phase = "follow"
                log.info("teleop: leader grippers closed, the puppets follow")
            return True
        self._readings.append((t_ns, puppet, leader))
        result = self.limiter.limit(leader, self._command)
        for reason in result.clamped:
            self.refusals.clamp(reason, f"teleop tick {k}")
        self._command = result.command
        self.stopper.write(self._command)
        if self._episode is not None and t_ns >= self._next_record_ns:
            # the step's instant: its slot on the recording grid, two frames back
            at_ns = (self._next_record_ns or t_ns) - self.record_delay_ns
            try:
                frames = self.cameras.frames(at_ns=at_ns)
            except StaleCameraError as e:
                self.refusals.clamp("camera_stale", f"not recording this step: {e}")
                return True
            puppet, leader = self.readings_at(at_ns)
            problem = self._check_grippers(leader)
            if problem is not None:
                log.error("episode %s refused: %s", self._episode_id, problem)
                self.summary.out_of_range.append(problem)
                self.discard_episode()
                return True
            # On time, not on tick count: a skipped (overrun) tick must not drop a frame.
            self._next_record_ns += self._record_period_ns
            if self._next_record_ns <= t_ns:
                self._next_record_ns = t_ns + self._record_period_ns
            action = leader.copy()
            action.reshape(-1, ARM_DIM)[:, GRIPPER] = np.clip(
                action.reshape(-1, ARM_DIM)[:, GRIPPER], 0.0, 1.0
            )
            obs = make_observation(
                self.config.robot_id,
                self._episode_id,
                self._seq,
                frames,
                puppet,
                self.T_world_base,
                demo_action=action,
            ).model_copy(update={"capture_time_ns": at_ns})  # the step's instant
            self._writer_thread.submit(self._episode.append, obs, action.astype(np.float32))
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
