"""Device hardware clock -> host clock.

A frame reaches the host some latency after its exposure, so ``host_receive - device_time``
is the clock offset plus a positive, jittery latency. The minimum over a sliding window is
the offset plus the smallest latency seen; it follows slow drift between the clocks and
ignores frames that were late. A backward jump of the device clock (a reset) starts over.
"""

from __future__ import annotations

from collections import deque


class ClockOffsetEstimator:
    """``host_ns = device_ms * 1e6 + offset_ns``, offset from the windowed minimum."""

    def __init__(self, window: int = 90, reset_jump_ms: float = 1000.0) -> None:
        self.window = window
        self.reset_jump_ms = reset_jump_ms
        self._samples: deque[int] = deque(maxlen=window)
        self._last_device_ms: float | None = None
        self.resets = 0

    def update(self, device_ms: float, host_receive_ns: int) -> int:
        """Add one frame; returns its capture time on the host clock (ns)."""
        if self._last_device_ms is not None and (
            device_ms < self._last_device_ms
            or device_ms - self._last_device_ms > self.reset_jump_ms
        ):
            self._samples.clear()
            self.resets += 1
        self._last_device_ms = device_ms
        device_ns = round(device_ms * 1e6)
        self._samples.append(host_receive_ns - device_ns)
        return device_ns + self.offset_ns

    @property
    def offset_ns(self) -> int:
        if not self._samples:
            raise RuntimeError("no samples yet")
        return min(self._samples)

    def to_host_ns(self, device_ms: float) -> int:
        return round(device_ms * 1e6) + self.offset_ns
