"""Arm bases from touched board points (``gendp-robot calibrate --touch-points N``).

The operator drives each puppet with its leader (the puppet mirrors the leader at the
control rate, joint limits and per-step limit applied; no workspace box, since the tip
must reach the table) and places the gripper tip on N known ChArUco corners. The tip in
the base frame is the forward kinematics of the puppet joints (the ``ee`` point, the
middle of the finger pads, moved ``tip_offset_m`` along the gripper); a rigid fit
(Kabsch) of base-frame tips to world-frame corners gives ``T_world_base`` and its RMS
residual, which must stay under a threshold for the base to be saved.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from gendp_protocols.robot import vx300s

from gendp_robot.arms.bus import DynamixelError
from gendp_robot.arms.rig import ArmRig
from gendp_robot.calibration import BoardConfig, base_from_touch_points
from gendp_robot.config import RobotConfig
from gendp_robot.control_loop import RateLoop
from gendp_robot.safety import CommandLimiter

log = logging.getLogger(__name__)

TouchPrompt = Callable[[str, int, np.ndarray], None]
"""``prompt(arm name, point index, point (3,) world m)`` returns once the tip is there."""


def board_touch_points(board: BoardConfig, T_world_board: np.ndarray, n: int = 4) -> np.ndarray:
    """(n, 3) world points: the chessboard corner grid's four outer corners, then its
    centre and edge midpoints (n <= 8)."""
    nx, ny = board.squares_x - 2, board.squares_y - 2  # last interior corner index
    s = board.square_m
    grid = [(0, 0), (nx, 0), (nx, ny), (0, ny), (nx / 2, ny / 2), (nx / 2, 0), (nx, ny / 2)]
    grid.append((0, ny / 2))
    if not 3 <= n <= len(grid):
        raise ValueError(f"touch points: need 3..{len(grid)}, got {n}")
    # board corner (i, j) sits at ((i + 1) s, (j + 1) s) from the board origin
    pts = np.array([[(i + 1) * s, (j + 1) * s, 0.0] for i, j in grid[:n]])
    T = np.asarray(T_world_board, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


class LeaderMirror:
    """The puppets follow the leaders on a thread until ``stop()``."""

    def __init__(self, config: RobotConfig, rig: ArmRig) -> None:
        self.rig = rig
        self.limiter = CommandLimiter(config.safety, len(config.arms))
        self.command: np.ndarray | None = None
        self.loop = RateLoop(config.control.rate_hz, self._tick)
        self._thread = threading.Thread(target=self.loop.run, name="mirror", daemon=True)

    def _tick(self, _t_ns: int, _k: int) -> bool:
        try:
            leader = self.rig.read_leaders()
            if self.command is None:
                self.command = self.rig.read_puppets()
        except DynamixelError:
            return True  # hold: the servos keep their goal
        self.command = self.limiter.limit(leader, self.command).command
        try:
            self.rig.write_puppets(self.command)
        except DynamixelError:
            pass
        return True

    def __enter__(self) -> LeaderMirror:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.loop.stop()
        self._thread.join(2.0)


@dataclass
class TouchResult:
    T_world_base: np.ndarray  # (4, 4)
    residual_m: float  # RMS over the points
    tips_in_base: np.ndarray  # (N, 3)


def tip_in_base(q6: np.ndarray, tip_offset_m: float = 0.0) -> np.ndarray:
    T = vx300s.forward_kinematics(np.asarray(q6, dtype=np.float64))
    return T[:3, 3] + tip_offset_m * T[:3, 0]


def touch_arm_base(
    rig: ArmRig,
    arm: int,
    arm_name: str,
    points_world: np.ndarray,
    prompt: TouchPrompt,
    tip_offset_m: float = 0.0,
    reads: int = 5,
) -> TouchResult:
    tips = []
    for k, p in enumerate(points_world):
        prompt(arm_name, k, p)
        q = np.median([rig.puppets[arm].read_state() for _ in range(reads)], axis=0)
        tips.append(tip_in_base(q[:6], tip_offset_m))
    tips = np.array(tips)
    T = base_from_touch_points(tips, points_world)
    fitted = tips @ T[:3, :3].T + T[:3, 3]
    residual = float(np.sqrt(np.mean(np.sum((fitted - points_world) ** 2, axis=1))))
    return TouchResult(T, residual, tips)


def terminal_touch_prompt(arm_name: str, k: int, point: np.ndarray) -> None:
    input(
        f"{arm_name}: with the leader, put the puppet's gripper tip on board point {k} at "
        f"world {np.round(point, 3).tolist()} m, then press Enter "
    )
