"""Recording a simulated (or real) evaluation rollout to an ``.rrd`` file.

Meant for ``gendp_sim``'s evaluation loop, which imports it only when the viewer is
installed::

    from gendp_view.rollout import RolloutRecording

    with RolloutRecording("reports/eval/ep0.rrd", name="mug_hang ep0") as view:
        view.observation(obs)          # every observation sent to the server
        view.chunk(chunk)              # every chunk received
        view.action(a, "joint_pos", t_ns, seq)   # what the robot executed
        view.finish(success=True)
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import rerun as rr
from gendp_protocols.messages import ActionChunk, Error, FieldsDebug, Observation

from gendp_view.sinks import Sink, open_recording
from gendp_view.view_logger import ViewLogger


class RolloutRecording:
    """A :class:`ViewLogger` writing one rollout to ``rrd_path`` (or to ``sink``)."""

    def __init__(
        self,
        rrd_path: str | Path | None = None,
        name: str = "rollout",
        sink: Sink | None = None,
        jpeg_quality: int | None = 90,
    ) -> None:
        if (rrd_path is None) == (sink is None):
            raise ValueError("give exactly one of rrd_path or sink")
        self.path = Path(rrd_path) if rrd_path is not None else None
        sink = sink or Sink("save", str(rrd_path))
        self.logger = ViewLogger(open_recording(sink, name), jpeg_quality=jpeg_quality)
        self._last_time_ns = 0
        self._last_seq: int | None = None

    def observation(self, obs: Observation) -> None:
        self._last_time_ns, self._last_seq = obs.capture_time_ns, obs.seq
        self.logger.log_observation(obs)

    def chunk(self, chunk: ActionChunk, received_time_ns: int | None = None) -> None:
        self.logger.log_chunk(chunk, received_time_ns=received_time_ns)

    def fields(self, fields: FieldsDebug) -> None:
        self.logger.log_fields(fields)

    def action(
        self, action: np.ndarray, action_space: str | None, time_ns: int, seq: int | None = None
    ) -> None:
        self.logger.log_action(action, action_space, time_ns, seq)

    def error(self, error: Error) -> None:
        self.logger.log_error(error, received_time_ns=time.time_ns())

    def finish(self, success: bool | None = None, note: str = "") -> None:
        """Log the outcome as a text event at the last observation's time."""
        self.logger.set_time(self._last_time_ns, self._last_seq)
        outcome = {True: "success", False: "failure", None: "ended"}[success]
        self.logger.rec.log(
            "rollout", rr.TextLog(f"rollout {outcome}{': ' + note if note else ''}", level="INFO")
        )

    def close(self) -> None:
        self.logger.rec.flush()
        self.logger.rec.disconnect()

    def __enter__(self) -> RolloutRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def log_rollout(
    rrd_path: str | Path,
    observations: Iterable[Observation],
    chunks: Iterable[ActionChunk] = (),
    success: bool | None = None,
    name: str = "rollout",
) -> Path:
    """Write an already collected rollout (observations and chunks) to ``rrd_path``."""
    with RolloutRecording(rrd_path, name=name) as view:
        for obs in observations:
            view.observation(obs)
        for chunk in chunks:
            view.chunk(chunk)
        view.finish(success)
    return Path(rrd_path)
