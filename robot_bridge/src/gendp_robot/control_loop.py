"""A fixed-rate loop on absolute deadlines, measuring its own timing.

Each tick is scheduled at ``t0 + k / rate``; a tick that starts late does not shift the
ones after it, and a tick more than one period late is skipped (counted as an overrun).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gendp_robot import clock


@dataclass
class LoopTiming:
    """Start lateness and period error of the ticks, in milliseconds."""

    ticks: int
    overruns: int
    rate_hz: float
    late_p50_ms: float
    late_p99_ms: float
    period_err_p50_ms: float
    period_err_p99_ms: float
    tick_p50_ms: float  # time spent inside the tick
    tick_p99_ms: float

    def line(self) -> str:
        return (
            f"{self.rate_hz:.2f} Hz over {self.ticks} ticks; start jitter p50 "
            f"{self.late_p50_ms:.3f} ms p99 {self.late_p99_ms:.3f} ms; period error p50 "
            f"{self.period_err_p50_ms:.3f} ms p99 {self.period_err_p99_ms:.3f} ms; tick p50 "
            f"{self.tick_p50_ms:.3f} ms p99 {self.tick_p99_ms:.3f} ms; {self.overruns} overruns"
        )


class RateLoop:
    """Calls ``tick(t_ns, k)`` at ``rate_hz`` until ``stop()`` or ``tick`` returns False."""

    def __init__(self, rate_hz: float, tick: Callable[[int, int], bool | None], window: int = 5000):
        self.period_s = 1.0 / rate_hz
        self.tick = tick
        self._stop = threading.Event()
        self._late: deque[float] = deque(maxlen=window)
        self._starts: deque[float] = deque(maxlen=window)
        self._busy: deque[float] = deque(maxlen=window)
        self.overruns = 0
        self.ticks = 0

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def run(self, duration_s: float | None = None) -> None:
        t0 = clock.monotonic()
        k = 0
        while not self._stop.is_set():
            deadline = t0 + k * self.period_s
            if duration_s is not None and deadline - t0 >= duration_s:
                break
            now = clock.monotonic()
            if deadline > now:
                clock.wait(self._stop, deadline - now)
                if self._stop.is_set():
                    break
            start = clock.monotonic()
            if start - deadline > self.period_s:  # fell a whole period behind: skip ahead
                self.overruns += 1
                k = int((start - t0) / self.period_s) + 1
                continue
            self._late.append(start - deadline)
            self._starts.append(start)
            keep_going = self.tick(clock.time_ns(), k)
            self._busy.append(clock.monotonic() - start)
            self.ticks += 1
            k += 1
            if keep_going is False:
                break

    def timing(self) -> LoopTiming:
        late = np.array(self._late) * 1e3
        starts = np.array(self._starts)
        busy = np.array(self._busy) * 1e3
        period_err = (
            np.abs(np.diff(starts) - self.period_s) * 1e3 if len(starts) > 1 else np.zeros(1)
        )
        rate = (len(starts) - 1) / (starts[-1] - starts[0]) if len(starts) > 1 else 0.0

        def pct(x: np.ndarray, p: float) -> float:
            return float(np.percentile(x, p)) if len(x) else float("nan")

        return LoopTiming(
            ticks=self.ticks,
            overruns=self.overruns,
            rate_hz=float(rate),
            late_p50_ms=pct(late, 50),
            late_p99_ms=pct(late, 99),
            period_err_p50_ms=pct(period_err, 50),
            period_err_p99_ms=pct(period_err, 99),
            tick_p50_ms=pct(busy, 50),
            tick_p99_ms=pct(busy, 99),
        )
