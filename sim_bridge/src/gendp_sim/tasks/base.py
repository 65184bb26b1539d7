"""The base task: instances split by seed, scene building, success check, scripted expert.

A new task copies :class:`~gendp_sim.tasks.insert_pencil.InsertPencil`: give it a
``name``, an instance dataclass with ``sample(rng)``, ``build`` (add the objects at
randomized poses), ``success`` and ``expert`` (a generator of ee-pose actions, written
with :class:`WaypointMotion` from ground-truth poses).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import sapien
from gendp_protocols.rotations import ee_action_from_pose

from gendp_sim.poses import interpolate_pose
from gendp_sim.scene import Workcell

SPLITS = ("train", "test")
TEST_SEED_OFFSET = 100_000
"""Instance seeds: train instances use 0..n_train-1, unseen test instances start here."""


def split_name(split: str) -> str:
    """Accept ``seen``/``unseen`` as aliases of ``train``/``test``."""
    alias = {"seen": "train", "unseen": "test"}.get(split, split)
    if alias not in SPLITS:
        raise ValueError(f"split: expected train|test|seen|unseen, got {split!r}")
    return alias


class Task(ABC):
    """A table-top task with procedurally generated object instances."""

    name: ClassVar[str]
    n_arms: ClassVar[int] = 1
    max_steps: ClassVar[int] = 300
    n_train_instances: ClassVar[int] = 3
    n_test_instances: ClassVar[int] = 2
    home_q: ClassVar[np.ndarray] = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
    """ALOHA's start pose (the gym-aloha keyframe) for every arm."""

    def __init__(self) -> None:
        self.cell: Workcell | None = None
        self.instance: Any = None

    # ------------------------------------------------------------ instances
    @abstractmethod
    def make_instance(self, instance_seed: int) -> Any:
        """The object instance (a frozen dataclass) generated from its seed."""

    def instance_seeds(self, split: str) -> list[int]:
        split = split_name(split)
        if split == "train":
            return list(range(self.n_train_instances))
        return [TEST_SEED_OFFSET + i for i in range(self.n_test_instances)]

    def instances(self, split: str) -> list[Any]:
        return [self.make_instance(s) for s in self.instance_seeds(split)]

    def instance_for_episode(self, split: str, seed: int) -> tuple[int, Any]:
        """(instance index within the split, instance) of an episode seed: seed mod count."""
        seeds = self.instance_seeds(split)
        i = seed % len(seeds)
        return i, self.make_instance(seeds[i])

    # ------------------------------------------------------------ episode
    def reset(self, cell: Workcell, instance: Any, rng: np.random.Generator) -> None:
        """Build the objects of ``instance`` at random poses and put the arms home."""
        self.cell, self.instance = cell, instance
        for arm in cell.arms:
            arm.set_state(self.home_q + rng.uniform(-0.03, 0.03, 6), 1.0)
        self.build(cell.scene, instance, rng)
        cell.settle(25)

    @abstractmethod
    def build(self, scene: sapien.Scene, instance: Any, rng: np.random.Generator) -> None:
        """Add the task's objects for this instance at randomized initial poses."""

    @abstractmethod
    def success(self) -> bool:
        """Whether the task is achieved in the current state."""

    @abstractmethod
    def expert(self) -> Iterator[np.ndarray]:
        """Scripted expert: yields one ee-pose action (10 per arm) per control step."""

    def meta(self) -> dict[str, Any]:
        """JSON-able description of the current instance (stored with episodes)."""
        from dataclasses import asdict

        return {"task": self.name, "instance": asdict(self.instance)}


class WaypointMotion:
    """Helper for experts: interpolated moves of one arm's ee from its last commanded pose."""

    def __init__(self, T_start: np.ndarray, gripper: float = 1.0):
        self.T = np.asarray(T_start, dtype=np.float64).copy()
        self.gripper = float(gripper)

    def move(
        self, T_target: np.ndarray, steps: int, gripper: float | None = None
    ) -> Iterator[np.ndarray]:
        """Yield ``steps`` actions moving to T_target (smoothstep timing), gripper ramped."""
        T0, g0 = self.T.copy(), self.gripper
        g1 = g0 if gripper is None else float(gripper)
        for k in range(1, steps + 1):
            s = k / steps
            s = s * s * (3 - 2 * s)
            self.T = interpolate_pose(T0, T_target, s)
            self.gripper = (1 - s) * g0 + s * g1
            yield ee_action_from_pose(self.T[None], np.array([self.gripper]))

    def hold(self, steps: int, gripper: float | None = None) -> Iterator[np.ndarray]:
        yield from self.move(self.T.copy(), steps, gripper)


def entity_pose(entity: sapien.Entity) -> np.ndarray:
    """World pose (4, 4) float64 of an entity."""
    return entity.get_pose().to_transformation_matrix().astype(np.float64)
