"""Emergency stop: a latch set by a signal (SIGINT, SIGUSR1), a key, or code.

The control loop that sees it holds the arms for ``hold_s`` and then disables torque.
"""

from __future__ import annotations

import logging
import signal
import threading
import time

log = logging.getLogger(__name__)


class EStop:
    def __init__(self, hold_s: float = 0.5) -> None:
        self.hold_s = hold_s
        self._event = threading.Event()
        self.reason = ""
        self.time_ns: int | None = None

    def trigger(self, reason: str) -> None:
        if not self._event.is_set():
            self.reason = reason
            self.time_ns = time.time_ns()
            self._event.set()
            log.error("EMERGENCY STOP: %s", reason)

    @property
    def triggered(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._event.wait(timeout_s)

    def install_signal_handlers(self) -> None:
        """SIGINT (Ctrl-C) and SIGUSR1 trigger the stop (main thread only)."""

        def handler(signum: int, _frame: object) -> None:
            self.trigger(f"signal {signal.Signals(signum).name}")

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGUSR1, handler)
