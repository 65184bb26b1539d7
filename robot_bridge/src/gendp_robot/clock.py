"""The bridge's one clock: every stamp, deadline and paced sleep of ``gendp-robot`` reads it.

On hardware it is the host's clocks (:class:`HostClock`, the default): ``time_ns`` is
``time.time_ns()`` (capture stamps, chunk times, the scheduler, the server's frame-age
check), ``monotonic`` is ``time.perf_counter()`` (loop deadlines and durations). A
simulated robot installs its own (the rehearsal rig's simulated time at a real-time
factor other than 1), so that the 50 Hz executor, the capture threads, the request
cadence and the scheduler run on simulated seconds while the machine runs slower than the
simulation needs: then ``sleep`` and :func:`wait` pace by that clock.

Pure time-outs that only guard against a hang (a device that never answers) stay on the
host's clocks; anything that decides what the robot does, or is reported as timing, uses
this module.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from typing import Protocol


class Clock(Protocol):
    def time_ns(self) -> int: ...

    def monotonic(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...

    def wait(self, event: threading.Event, timeout_s: float | None) -> bool: ...


class HostClock:
    """The host's clocks: what the bridge runs on at a real robot."""

    def time_ns(self) -> int:
        return time.time_ns()

    def monotonic(self) -> float:
        return time.perf_counter()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def wait(self, event: threading.Event, timeout_s: float | None) -> bool:
        return event.wait(timeout_s)


HOST = HostClock()
_current: Clock = HOST
_lock = threading.Lock()


def current() -> Clock:
    return _current


def install(clock: Clock) -> Clock:
    """Make ``clock`` the bridge's clock (process-wide); returns the one it replaces."""
    global _current
    with _lock:
        previous, _current = _current, clock
    return previous


@contextlib.contextmanager
def use(clock: Clock) -> Iterator[Clock]:
    """``clock`` for the length of the block (then the previous one again)."""
    previous = install(clock)
    try:
        yield clock
    finally:
        install(previous)


def time_ns() -> int:
    return _current.time_ns()


def monotonic() -> float:
    return _current.monotonic()


def sleep(seconds: float) -> None:
    _current.sleep(seconds)


def wait(event: threading.Event, timeout_s: float | None) -> bool:
    """``event.wait(timeout_s)`` with the time-out on this clock."""
    return _current.wait(event, timeout_s)
