"""Safe execution of action chunks on the puppet arms at the control rate (50 Hz).

Chunks arrive on any thread (``submit``); an admission thread passes them through the
:class:`~gendp_robot.safety.ChunkGate` (GenDP's 0.1 m gate, IK for "ee_pose") into the
client's :class:`~gendp_client.scheduling.ActionScheduler`. Every control tick reads the
puppets, asks the scheduler for the action at that time (linear interpolation between
chunk steps), clamps it (:class:`~gendp_robot.safety.CommandLimiter`) and writes it.
No chunk, a stale or expired chunk, or a lost server: the arms hold their last command.
Emergency stop (:mod:`gendp_robot.estop`): the safe stop moves the arms to their sleep
pose and turns torque off there; a hard stop turns torque off at once.
A failed read is retried, then counted and the last command held (the servos keep their
goal); ``max_consecutive_bus_errors`` in a row request the safe stop. Every
``hardware_error_poll_every`` ticks and after a failed read the servos' Hardware Error
Status is read; a latched error stops the run naming the motor (``hardware_fault``).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from gendp_client.scheduling import ActionScheduler, IncompatibleChunk
from gendp_protocols.messages import ActionChunk

from gendp_robot.arms.bus import DynamixelError
from gendp_robot.arms.rig import ArmRig
from gendp_robot.config import ControlConfig, SafetyConfig
from gendp_robot.control_loop import RateLoop
from gendp_robot.estop import EStop
from gendp_robot.safety import ChunkGate, CommandLimiter, RefusalLog
from gendp_robot.stopping import BusGuard, HardwareErrorPoller, StopSequence

log = logging.getLogger(__name__)


class SafeExecutor:
    """Runs the control loop on its own thread (``start``/``stop``) or inline (``run``)."""

    def __init__(
        self,
        rig: ArmRig,
        scheduler: ActionScheduler,
        gate: ChunkGate,
        limiter: CommandLimiter,
        refusals: RefusalLog,
        estop: EStop,
        rate_hz: float = 50.0,
        server_alive: Callable[[], bool] | None = None,
        horizon: int | None = None,
        control: ControlConfig | None = None,
        safety: SafetyConfig | None = None,
    ) -> None:
        control = control or ControlConfig(rate_hz=rate_hz)
        safety = safety or SafetyConfig()
        self.rig = rig
        self.scheduler = scheduler
        self.gate = gate
        self.limiter = limiter
        self.refusals = refusals
        self.estop = estop
        self.server_alive = server_alive
        self.horizon = horizon
        self.loop = RateLoop(rate_hz, self._tick)
        self.command: np.ndarray | None = None
        self._state_lock = threading.Lock()
        self._history: deque[tuple[int, np.ndarray]] = deque(maxlen=100)
        self._inbox: queue.Queue[ActionChunk | None] = queue.Queue()
        self._admission: threading.Thread | None = None
        self._thread: threading.Thread | None = None
        self.admitted = 0
        self.executed_ticks = 0
        self.guard = BusGuard(
            estop, refusals, control.bus_read_retries, control.max_consecutive_bus_errors
        )
        self.poller = HardwareErrorPoller(rig.puppets, estop, control.hardware_error_poll_every)
        self.stopper = StopSequence(rig, estop, safety, rate_hz, refusals)
        self.paused: str | None = None  # e.g. a stalled camera: hold until cleared

    @property
    def bus_errors(self) -> int:
        return self.guard.errors

    @property
    def torque_disabled(self) -> bool:
        return self.stopper.torque_disabled

    @property
    def hardware_fault(self) -> str | None:
        return self.poller.fault

    # ------------------------------------------------------------------ chunks
    def submit(self, chunk: ActionChunk) -> None:
        """Queue a chunk for admission (safe to call from zenoh callbacks)."""
        self._inbox.put(chunk)

    def admit_now(self, chunk: ActionChunk) -> bool:
        """Gate and schedule one chunk on the calling thread; True if admitted."""
        if self.horizon is not None and len(chunk.actions) > self.horizon:
            chunk = chunk.model_copy(update={"actions": chunk.actions[: self.horizon]})
        q_now = self.present_state()
        if q_now is None:
            self.refusals.refuse("no_state", f"chunk obs_seq {chunk.obs_seq}: arms not read yet")
            return False
        admitted = self.gate.admit(chunk, q_now)
        if admitted is None:
            return False
        try:
            self.scheduler.add(admitted)
        except IncompatibleChunk as e:
            self.refusals.refuse("incompatible", f"chunk obs_seq {chunk.obs_seq}: {e}")
            return False
        self.admitted += 1
        return True

    def _admit_forever(self) -> None:
        while True:
            chunk = self._inbox.get()
            if chunk is None:
                return
            try:
                self.admit_now(chunk)
            except Exception:  # noqa: BLE001 - one bad chunk must not stop admission
                log.exception("admission of chunk obs_seq %s failed", chunk.obs_seq)
                self.refusals.refuse("admission_error", f"chunk obs_seq {chunk.obs_seq}")

    # ------------------------------------------------------------------ state
    def present_state(self) -> np.ndarray | None:
        """(7A,) the newest puppet reading."""
        with self._state_lock:
            return None if not self._history else self._history[-1][1].copy()

    def state_at(self, t_ns: int) -> np.ndarray | None:
        """(7A,) the puppet reading closest in time to ``t_ns`` (for observations)."""
        with self._state_lock:
            if not self._history:
                return None
            return min(self._history, key=lambda h: abs(h[0] - t_ns))[1].copy()

    # ------------------------------------------------------------------ loop
    def _write(self, q: np.ndarray) -> None:
        try:
            self.rig.write_puppets(q)
        except DynamixelError as e:
            self.guard.errors += 1
            self.refusals.refuse("bus_error", str(e))

    def _tick(self, t_ns: int, k: int) -> bool:
        q = self.guard.read(self.rig.read_puppets)
        self.poller.tick(k, self.guard)
        if q is not None:
            with self._state_lock:
                self._history.append((t_ns, q))
        if self.command is None:
            if q is None:
                return True  # nothing commanded yet: the servos hold on their own
            self.command = q.copy()  # hold where the arm is
        if self.estop.triggered:
            if self.stopper.started_ns is None:
                self.scheduler.reset()
            self.command, keep_going = self.stopper.tick(t_ns, self.command, q)
            return keep_going
        if q is None:
            self._write(self.command)  # a missed reading: hold the last command
            return True
        if self.server_alive is not None and not self.server_alive():
            self.scheduler.reset()
            self.refusals.hold("server_lost")
            self._write(self.command)
            return True
        if self.paused is not None:
            self.refusals.hold(self.paused)
            self._write(self.command)
            return True
        target = self.scheduler.action_at(t_ns)
        if target is None:
            self.refusals.hold(self.scheduler.last_hold_reason or "no_chunk")
        else:
            result = self.limiter.limit(target.astype(np.float64), self.command)
            for reason in result.clamped:
                self.refusals.clamp(reason, f"tick {k}: command clamped")
            self.command = result.command
            self.executed_ticks += 1
            self.refusals.moving()
        self._write(self.command)
        return True

    def start(self) -> None:
        """Admission thread and control thread; waits for the first arm reading."""
        self._admission = threading.Thread(
            target=self._admit_forever, name="admission", daemon=True
        )
        self._admission.start()
        self._thread = threading.Thread(target=self.loop.run, name="control", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 2.0
        while self.present_state() is None and time.monotonic() < deadline:
            time.sleep(0.005)

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def stop(self) -> None:
        self.loop.stop()
        self.join(2.0)
        self._inbox.put(None)
        if self._admission is not None:
            self._admission.join(2.0)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()
