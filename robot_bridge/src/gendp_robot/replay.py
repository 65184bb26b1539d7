"""Replay a recorded episode's actions on the puppets through the same safe executor."""

from __future__ import annotations

import numpy as np
from gendp_protocols.messages import ActionChunk

from gendp_robot import clock
from gendp_robot.executor import SafeExecutor


def approach_and_follow(
    present: np.ndarray,
    actions: np.ndarray,
    dt: float,
    approach_s: float = 1.0,
    robot_id: str = "replay",
    lead_s: float = 0.1,
) -> tuple[ActionChunk, int]:
    """One chunk (and the number of approach steps): a linear approach from ``present`` (J,) to ``actions[0]`` over ``approach_s``,
    then the recorded ``actions`` (T, J) every ``dt`` seconds, starting ``lead_s`` from now."""
    n = max(int(np.ceil(approach_s / dt)), 1)
    ramp = (
        present[None]
        + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (actions[0] - present)[None]
    )
    steps = np.concatenate([ramp, actions], axis=0).astype(np.float32)
    now = clock.time_ns()
    return ActionChunk(
        robot_id=robot_id,
        episode_id="replay",
        obs_seq=0,
        obs_capture_time_ns=now,
        start_time_ns=now + round(lead_s * 1e9),
        dt=dt,
        actions=steps,
        action_space="joint_pos",
    ), n


def replay_actions(
    executor: SafeExecutor, actions: np.ndarray, dt: float, approach_s: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Execute (T, J) actions; returns the puppet states (T, J) read at each action's time
    and those times (T,) ns. The executor must be started (scheduler without expiry)."""
    present = executor.present_state()
    if present is None:
        raise RuntimeError("executor has no arm state: start() it first")
    chunk, n_ramp = approach_and_follow(present, actions, dt, approach_s)
    if not executor.admit_now(chunk):
        raise RuntimeError(f"replay chunk refused: {executor.refusals.snapshot()}")
    times = np.array([chunk.action_time_ns(n_ramp + i) for i in range(len(actions))])
    states = []
    for t in times:
        # Read half a step after the action's time, so the servo has had time to follow.
        wait = (t - clock.time_ns()) * 1e-9 + dt / 2
        if wait > 0:
            clock.sleep(wait)
        states.append(executor.present_state())
    return np.stack(states), times
