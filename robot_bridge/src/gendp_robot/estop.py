"""Emergency stop: a latch with two levels, set by signals, keys or code.

- **Safe stop** (the first Ctrl-C / SIGINT, SIGUSR1, the first ``x`` or space, a lost bus or
  a servo hardware error): the control loop stops following chunks or the leaders, holds
  for ``hold_s``, moves every puppet through the start pose to its sleep pose at a bounded
  joint speed with torque on, and turns torque off only once the arm rests there.
- **Hard stop** (a second press or signal while the safe stop runs, or SIGUSR2): torque off
  at once, wherever the arms are. A ViperX without torque falls onto the table; use it
  when the arm itself is the danger.
"""

from __future__ import annotations

import logging
import signal
import threading

from gendp_robot import clock

log = logging.getLogger(__name__)


class EStop:
    def __init__(self, hold_s: float = 0.2) -> None:
        self.hold_s = hold_s
        self._event = threading.Event()
        self._hard = threading.Event()
        self.reason = ""
        self.hard_reason = ""
        self.time_ns: int | None = None

    def trigger(self, reason: str) -> None:
        """An operator's stop: the first one is a safe stop, a second one a hard stop."""
        if self._event.is_set():
            self.trigger_hard(f"second stop ({reason})")
            return
        self.request_stop(reason)

    def request_stop(self, reason: str) -> None:
        """A safe stop that never escalates (for stops raised by code, e.g. bus errors)."""
        if not self._event.is_set():
            self.reason = reason
            self.time_ns = clock.time_ns()
            self._event.set()
            log.error(
                "STOP: %s. Moving the arms to their sleep pose; press again (or SIGUSR2) "
                "for torque off at once",
                reason,
            )

    def trigger_hard(self, reason: str) -> None:
        """Torque off at once, wherever the arms are."""
        if not self._event.is_set():
            self.reason = reason
            self.time_ns = clock.time_ns()
            self._event.set()
        if not self._hard.is_set():
            self.hard_reason = reason
            self._hard.set()
            log.error("HARD STOP: %s: torque off now", reason)

    @property
    def triggered(self) -> bool:
        return self._event.is_set()

    @property
    def hard(self) -> bool:
        return self._hard.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._event.wait(timeout_s)

    def install_signal_handlers(self) -> None:
        """SIGINT (Ctrl-C) and SIGUSR1: safe stop, then hard stop; SIGUSR2: hard stop."""

        def handler(signum: int, _frame: object) -> None:
            self.trigger(f"signal {signal.Signals(signum).name}")

        def hard(signum: int, _frame: object) -> None:
            self.trigger_hard(f"signal {signal.Signals(signum).name}")

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGUSR1, handler)
        signal.signal(signal.SIGUSR2, hard)
