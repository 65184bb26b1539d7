"""What stands between a predicted action and the servos.

- :class:`ChunkGate` admits or refuses whole chunks: the GenDP safety gate (a step whose
  end effector jumps more than ``max_ee_jump_m`` from the present pose or from the previous
  step is refused), and IK failure for "ee_pose" chunks. Admitted chunks come out in the
  ALOHA joint layout, so the control loop only ever interpolates joints.
- :class:`CommandLimiter` clamps every 50 Hz command: joint limits (vx300s, less a margin),
  gripper to [0, 1], the largest change per control step, and the workspace: an arm whose
  end effector (forward kinematics of the command) would leave the world-frame box
  ``safety.workspace_min_m .. workspace_max_m`` (its z min is the table height plus a
  clearance) holds its joints, unless the step brings it back toward the box.
  :class:`ChunkGate` refuses chunks with a step outside the box (after IK for "ee_pose").
- :class:`RefusalLog` counts every refusal and clamp by reason and logs it.

Layouts: joints (J,) = per arm 6 joint radians + normalized gripper, J = 7 * arms.
"ee_pose" actions (10 * arms,) = per arm xyz (world) + 6D rotation + gripper.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np
from gendp_protocols.messages import ACTION_SPACES, ActionChunk
from gendp_protocols.robot import vx300s
from gendp_protocols.rotations import pose_from_ee_action

from gendp_robot.config import SafetyConfig

log = logging.getLogger(__name__)

ARM_DIM = ACTION_SPACES["joint_pos"]


class RefusalLog:
    """Counts refusals by reason. Logs every chunk refusal; a per-tick clamp at most once
    per ``clamp_log_interval_s`` per reason (with the running count); a hold when its
    reason changes (every held tick is still counted)."""

    def __init__(self, clamp_log_interval_s: float = 1.0) -> None:
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._last_hold: str | None = None
        self._clamp_log_interval_s = clamp_log_interval_s
        self._last_clamp_log: dict[str, float] = {}

    def refuse(self, reason: str, detail: str) -> None:
        with self._lock:
            self.counts[reason] += 1
        log.warning("refused (%s): %s", reason, detail)

    def clamp(self, reason: str, detail: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts[reason] += 1
            count = self.counts[reason]
            due = now - self._last_clamp_log.get(reason, -1e9) >= self._clamp_log_interval_s
            if due:
                self._last_clamp_log[reason] = now
        if due:
            log.info("clamped (%s): %s [%d so far]", reason, detail, count)

    def hold(self, reason: str) -> None:
        """One control tick held for ``reason`` (logged when the reason changes)."""
        with self._lock:
            self.counts[f"hold_{reason}"] += 1
            changed = reason != self._last_hold
            self._last_hold = reason
        if changed:
            log.warning("holding the arm: %s", reason)

    def moving(self) -> None:
        with self._lock:
            if self._last_hold is not None:
                log.info("executing again after holding (%s)", self._last_hold)
            self._last_hold = None

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


def ee_positions_from_joints(q: np.ndarray, T_world_base: np.ndarray) -> np.ndarray:
    """Joints (..., 7A) -> end-effector positions (..., A, 3) in the world frame."""
    q = np.asarray(q, dtype=np.float64)
    arms = q.shape[-1] // ARM_DIM
    per_arm = q.reshape(*q.shape[:-1], arms, ARM_DIM)[..., :6]
    T_base_ee = vx300s.forward_kinematics(per_arm)  # (..., A, 4, 4)
    T = np.einsum("aij,...ajk->...aik", T_world_base, T_base_ee)
    return T[..., :3, 3]


class ChunkGate:
    """Admits a chunk if no step jumps too far; converts "ee_pose" to joints by IK.

    ``T_world_base``: (A, 4, 4) arm bases in the world frame (from the calibration).
    """

    def __init__(self, safety: SafetyConfig, T_world_base: np.ndarray, refusals: RefusalLog):
        self.max_jump = safety.max_ee_jump_m
        self.box_lo = np.asarray(safety.workspace_min_m, dtype=np.float64)
        self.box_hi = np.asarray(safety.workspace_max_m, dtype=np.float64)
        self.T_world_base = np.asarray(T_world_base, dtype=np.float64).reshape(-1, 4, 4)
        self.T_base_world = np.linalg.inv(self.T_world_base)
        self.arms = len(self.T_world_base)
        self.refusals = refusals

    def _joints_from_ee(self, chunk: ActionChunk, q_now: np.ndarray) -> np.ndarray | None:
        """(H, 10A) ee actions -> (H, 7A) joints by warm-started IK; None if IK fails."""
        out = np.zeros((len(chunk.actions), ARM_DIM * self.arms))
        q_prev = q_now.reshape(self.arms, ARM_DIM)[:, :6].copy()
        for h, a in enumerate(chunk.actions):
            T_world_ee, grip = pose_from_ee_action(a)
            for arm in range(self.arms):
                q, ok = vx300s.inverse_kinematics(
                    self.T_base_world[arm] @ T_world_ee[arm], q_prev[arm], restarts=1
                )
                if not ok:
                    self.refusals.refuse(
                        "ik_failed",
                        f"chunk obs_seq {chunk.obs_seq} step {h} arm {arm}: pose unreachable",
                    )
                    return None
                q_prev[arm] = q
                out[h, arm * ARM_DIM : arm * ARM_DIM + 6] = q
                out[h, arm * ARM_DIM + 6] = grip[arm]
        return out

    def admit(self, chunk: ActionChunk, q_now: np.ndarray) -> ActionChunk | None:
        """The chunk as "joint_pos" (H, 7A), or None (refused, logged and counted).

        ``q_now`` (7A,): the present joint state (the arm's last command while moving).
        """
        want = ACTION_SPACES[chunk.action_space] * self.arms
        if chunk.actions.shape[1] != want:
            self.refusals.refuse(
                "wrong_dimension",
                f"chunk obs_seq {chunk.obs_seq}: {chunk.action_space} dimension "
                f"{chunk.actions.shape[1]}, this robot has {want}",
            )
            return None
        if chunk.action_space == "ee_pose":
            per_arm = chunk.actions.reshape(len(chunk.actions), self.arms, 10)
            ee = per_arm[..., :3].astype(np.float64)
            joints = self._joints_from_ee(chunk, q_now)
            if joints is None:
                return None
        else:
            joints = chunk.actions.astype(np.float64)
            ee = ee_positions_from_joints(joints, self.T_world_base)
        # The box is checked on the forward kinematics of the joints that will be executed
        # (for "ee_pose", the IK solution, not the requested pose).
        ee_fk = (
            ee
            if chunk.action_space == "joint_pos"
            else (ee_positions_from_joints(joints, self.T_world_base))
        )
        outside = np.any((ee_fk < self.box_lo) | (ee_fk > self.box_hi), axis=-1)  # (H, A)
        if outside.any():
            step, arm = (int(v) for v in np.argwhere(outside)[0])
            self.refusals.refuse(
                "workspace",
                f"chunk obs_seq {chunk.obs_seq}: arm {arm} step {step} end effector at "
                f"{np.round(ee_fk[step, arm], 3).tolist()} m is outside the workspace box "
                f"{self.box_lo.tolist()} .. {self.box_hi.tolist()}",
            )
            return None
        ee_now = ee_positions_from_joints(q_now, self.T_world_base)
        path = np.concatenate([ee_now[None], ee], axis=0)  # (H+1, A, 3)
        jumps = np.linalg.norm(np.diff(path, axis=0), axis=-1)  # (H, A)
        step, arm = np.unravel_index(int(np.argmax(jumps)), jumps.shape)
        if jumps[step, arm] > self.max_jump:
            where = "from the present pose" if step == 0 else f"between steps {step - 1} and {step}"
            self.refusals.refuse(
                "ee_jump",
                f"chunk obs_seq {chunk.obs_seq}: arm {arm} end effector jumps "
                f"{jumps[step, arm]:.3f} m {where} (limit {self.max_jump} m)",
            )
            return None
        return chunk.model_copy(
            update={"actions": joints.astype(np.float32), "action_space": "joint_pos"}
        )


@dataclass
class LimitResult:
    command: np.ndarray  # (J,)
    clamped: list[str]


def _box_violation(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(..., 3) positions -> (...,) metres outside the box (0 inside)."""
    return np.sum(np.maximum(lo - p, 0.0) + np.maximum(p - hi, 0.0), axis=-1)


class CommandLimiter:
    """Clamps a joint command to the joint limits, a maximum change per control step and
    (with ``T_world_base`` (A, 4, 4)) the workspace box."""

    def __init__(
        self, safety: SafetyConfig, arms: int, T_world_base: np.ndarray | None = None
    ) -> None:
        lo = vx300s.JOINT_LIMITS[:, 0] + safety.joint_limit_margin_rad
        hi = vx300s.JOINT_LIMITS[:, 1] - safety.joint_limit_margin_rad
        self.lower = np.tile(np.append(lo, 0.0), arms)
        self.upper = np.tile(np.append(hi, 1.0), arms)
        step = np.append(np.full(6, safety.max_joint_step_rad), safety.max_gripper_step)
        self.max_step = np.tile(step, arms)
        self.arms = arms
        self.T_world_base = None if T_world_base is None else np.asarray(T_world_base, float)
        self.box_lo = np.asarray(safety.workspace_min_m, dtype=np.float64)
        self.box_hi = np.asarray(safety.workspace_max_m, dtype=np.float64)

    def limit(self, target: np.ndarray, previous: np.ndarray) -> LimitResult:
        """``target`` and ``previous`` command (J,) -> the command to send and what was clamped."""
        clamped = []
        cmd = np.clip(target, self.lower, self.upper)
        if np.any(cmd != target):
            clamped.append("joint_limit")
        delta = cmd - previous
        capped = np.clip(delta, -self.max_step, self.max_step)
        if np.any(capped != delta):
            clamped.append("max_joint_step")
        cmd = previous + capped
        if self.T_world_base is not None:
            new = _box_violation(
                ee_positions_from_joints(cmd, self.T_world_base), self.box_lo, self.box_hi
            )
            if np.any(new > 0):
                old = _box_violation(
                    ee_positions_from_joints(previous, self.T_world_base), self.box_lo, self.box_hi
                )
                hold = (new > 0) & (new > old + 1e-9)  # outside and getting worse
                if hold.any():
                    per_arm = cmd.reshape(self.arms, ARM_DIM)
                    prev_arm = np.asarray(previous).reshape(self.arms, ARM_DIM)
                    per_arm[hold, :6] = prev_arm[hold, :6]
                    cmd = per_arm.reshape(-1)
                    clamped.append("workspace")
        return LimitResult(command=cmd, clamped=clamped)
