"""SimEnv: one task in one workcell, stepped at 25 Hz, observed as protocol messages.

``reset(seed, split)`` builds a fresh scene, so an episode is a pure function of
(task, split, seed, actions): the instance is ``seed mod n_instances`` of the split
and the initial poses come from ``np.random.default_rng(seed)``.
The observation clock is simulated: ``capture_time_ns = t0 + step * CONTROL_DT``, with
``t0`` the wall time at reset, so timestamps advance at the control rate even when
rendering is slower than real time.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from gendp_protocols import Observation, Proprio

from gendp_sim.cameras import CameraSpec
from gendp_sim.labels import PartLabeler, PartTable, oracle_image, oracle_lut, part_table
from gendp_sim.scene import CONTROL_DT, Workcell
from gendp_sim.tasks import Task, make_task
from gendp_sim.tasks.base import split_name


class SimEnv:
    """A task episode in SAPIEN. ``action_space`` is ``ee_pose`` or ``joint_pos``."""

    def __init__(
        self,
        task: str | Task,
        width: int = 640,
        height: int = 480,
        render: bool = True,
        robot_id: str = "sim",
        cameras: list[CameraSpec] | None = None,
        oracle_images: bool = False,
    ):
        self.task = make_task(task) if isinstance(task, str) else task
        self.width, self.height, self.render = width, height, render
        self.robot_id = robot_id
        self.camera_specs = cameras
        self.cell: Workcell | None = None
        self.seed = 0
        self.split = "train"
        self.instance_index = 0
        self.episode_id = ""
        self.t0_ns = 0
        self.seq = 0
        self._labeler: tuple[Workcell, PartLabeler] | None = None
        self.oracle_images = oracle_images
        """Privileged (the ablation's upper bound): :meth:`observe` sends each camera's
        part labels coded as colour (:func:`gendp_sim.labels.oracle_image`) instead of
        its colour image."""

    # ------------------------------------------------------------ episode
    def reset(self, seed: int, split: str = "train") -> Observation | None:
        """New episode; returns the first observation (None without rendering)."""
        self.split, self.seed = split_name(split), int(seed)
        self.cell = Workcell(
            self.task.n_arms, self.width, self.height, self.render, self.camera_specs
        )
        self.instance_index, instance = self.task.instance_for_episode(self.split, self.seed)
        self.task.reset(self.cell, instance, np.random.default_rng(self.seed))
        self.cell.step_count = 0
        self.episode_id = f"{self.task.name}-{self.split}-{self.seed}"
        self.t0_ns = time.time_ns()
        self.seq = 0
        return self.observe() if self.render else None

    def step(self, action: np.ndarray, action_space: str = "ee_pose") -> None:
        self.cell.step(np.asarray(action, dtype=np.float64), action_space)

    @property
    def step_count(self) -> int:
        return self.cell.step_count

    @property
    def time_ns(self) -> int:
        return self.t0_ns + round(self.cell.step_count * CONTROL_DT * 1e9)

    def success(self) -> bool:
        return self.task.success()

    def meta(self) -> dict[str, Any]:
        return {
            **self.task.meta(),
            "split": self.split,
            "seed": self.seed,
            "instance_index": self.instance_index,
            "control_dt": CONTROL_DT,
            "robot": "vx300s",
            "n_arms": self.task.n_arms,
        }

    # ------------------------------------------------------------ observation
    def proprio(self) -> Proprio:
        arms = self.cell.arms
        return Proprio(
            joint_pos=np.concatenate([a.joint_state() for a in arms]),
            ee_pose=np.stack([a.ee_pose() for a in arms]),
            gripper=np.array([a.gripper_opening() for a in arms]),
            T_world_base=np.stack([a.T_world_base for a in arms]),
        )

    def observe(
        self,
        demo_action: np.ndarray | None = None,
        demo_action_space: str | None = None,
        capture_time_ns: int | None = None,
    ) -> Observation:
        """Render every camera and package the state as an :class:`Observation`.

        ``capture_time_ns`` overrides the simulated clock (closed loop stamps wall time).
        """
        if self.cell.rig is None:
            raise RuntimeError("observe: this SimEnv was created with render=False")
        if self.oracle_images:
            obs, labels = self.observe_labelled(demo_action, demo_action_space, capture_time_ns)
            lut = oracle_lut(self.part_table(), self.task.reference_channels)
            cams = [c.model_copy(update={"color": oracle_image(lab, lut)})
                    for c, lab in zip(obs.cameras, labels)]  # fmt: skip
            return obs.model_copy(update={"cameras": cams})
        t = self.time_ns if capture_time_ns is None else int(capture_time_ns)
        return self._observation(self.cell.rig.capture(t), t, demo_action, demo_action_space)

    def observe_labelled(
        self,
        demo_action: np.ndarray | None = None,
        demo_action_space: str | None = None,
        capture_time_ns: int | None = None,
    ) -> tuple[Observation, list[np.ndarray]]:
        """:meth:`observe` plus one part-label image (H, W) uint8 per camera, from the same
        render (ids: :meth:`part_table`). Ground truth for training and evaluating
        descriptors only: the labels are not in the Observation and must never be sent to
        a policy server."""
        if self.cell.rig is None:
            raise RuntimeError("observe_labelled: this SimEnv was created with render=False")
        if self._labeler is None or self._labeler[0] is not self.cell:
            self._labeler = (self.cell, self.task.part_labeler())
        t = self.time_ns if capture_time_ns is None else int(capture_time_ns)
        frames, labels = self.cell.rig.capture_labelled(self._labeler[1], t)
        return self._observation(frames, t, demo_action, demo_action_space), labels

    def part_table(self) -> PartTable:
        """The task's label ids and names (:func:`gendp_sim.labels.part_table`)."""
        return part_table(type(self.task))

    def _observation(
        self,
        frames: list,
        t: int,
        demo_action: np.ndarray | None,
        demo_action_space: str | None,
    ) -> Observation:
        obs = Observation(
            robot_id=self.robot_id,
            episode_id=self.episode_id,
            seq=self.seq,
            capture_time_ns=t,
            cameras=frames,
            proprio=self.proprio(),
            demo_action=None if demo_action is None else np.asarray(demo_action, np.float64),
            demo_action_space=demo_action_space,
        )
        self.seq += 1
        return obs

    def joint_action_for(self, ee_action: np.ndarray) -> np.ndarray:
        """The joint_pos action (7 per arm) an ee_pose action resolves to by IK."""
        targets = self.cell.joint_targets_from_action(ee_action, "ee_pose")
        return np.concatenate([np.append(q, g) for q, g in targets])
