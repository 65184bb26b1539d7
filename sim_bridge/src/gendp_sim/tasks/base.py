"""The base task: instances split by seed, scene building, success checks, scripted expert.

A new task copies :class:`~gendp_sim.tasks.insert_pencil.InsertPencil`: give it a
``name``, an instance dataclass made from the split's parameter ranges, ``build`` (add
the objects at randomized poses), ``success`` (the strict end state: released, in
place), ``gendp_criterion`` (the paper's looser per-step check), ``expert`` (a generator
of ee-pose actions, written with :class:`WaypointMotion` from ground-truth poses), and
``milestones`` with ``reached`` (the stages on the way to success, for failure analysis).

Success is judged by :meth:`Task.judge_end_state` after the episode: the scene settles
for ``SETTLE_STEPS`` control steps with the arm holding its targets, the strict check
must hold, then it must still hold after ``SETTLE_STEPS`` more (nothing slides out).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import sapien
from gendp_protocols.robot import vx300s
from gendp_protocols.rotations import ee_action_from_pose

from gendp_sim.poses import interpolate_pose
from gendp_sim.robot import SimArm
from gendp_sim.scene import Workcell

if TYPE_CHECKING:
    from gendp_sim.labels import PartLabeler

SPLITS = ("train", "test")
SETTLE_STEPS = 5
"""Control steps of settling (arm holding its targets) per judging window."""
TOUCH_SEPARATION_M = 0.001
"""A contact pair closer than this (or pushing) counts as touching."""
EARLY_END_STEPS = 25
"""A rollout may end early once the strict check has held for this many consecutive
control steps (1 s) with the object at rest; the end state is then judged as usual."""
REST_SPEED_M_S = 0.01
"""An object moving slower than this (linear, m/s) is at rest."""
TEST_SEED_OFFSET = 100_000
"""Instance seeds: train instances use 0..n_train-1, unseen test instances start here."""
HOME_JITTER_RAD = 0.03
"""Each episode's arms start within this of the task's home pose, per joint (rad, uniform
from the episode's seed): no two takes start alike. The rehearsal's scripted operator takes
the leaders as far off the start pose."""


def split_of_instance_seed(instance_seed: int) -> str:
    """``train`` or ``test``: which split's parameter ranges an instance seed draws from."""
    return "test" if instance_seed >= TEST_SEED_OFFSET else "train"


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
    n_train_instances: ClassVar[int] = 1000
    n_test_instances: ClassVar[int] = 1000
    """Procedural splits: instance i of a split is drawn from the split's parameter
    ranges (disjoint between train and test) with its own seed."""
    home_q: ClassVar[np.ndarray] = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
    """ALOHA's start pose (the gym-aloha keyframe) for every arm."""
    parts: ClassVar[dict[str, tuple[str, ...]]] = {}
    """The task's objects and their semantic parts, in label-id order after the common
    ``background``, ``table``, ``robot`` (:func:`gendp_sim.labels.part_table`); each part
    name is the name of the objects' visual shapes that show it."""
    reference_channels: ClassVar[dict[str, str]] = {}
    """The semantic channels a policy for the task uses and the part (or object) of
    :attr:`parts` each one should find: the demo picks its references there
    (:func:`gendp_sim.labels.reference_pixels`), the separation measurement scores it."""

    def __init__(self) -> None:
        self.cell: Workcell | None = None
        self.instance: Any = None

    # ------------------------------------------------------------ instances
    @abstractmethod
    def make_instance(self, instance_seed: int) -> Any:
        """The object instance (a frozen dataclass) generated from its seed, from the
        ranges of the split the seed belongs to (:func:`split_of_instance_seed`)."""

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
            arm.set_state(self.home_q + rng.uniform(-HOME_JITTER_RAD, HOME_JITTER_RAD, 6), 1.0)
        self.build(cell.scene, instance, rng)
        cell.settle(25)

    @abstractmethod
    def build(self, scene: sapien.Scene, instance: Any, rng: np.random.Generator) -> None:
        """Add the task's objects for this instance at randomized initial poses."""

    @abstractmethod
    def success(self) -> bool:
        """The strict check on the current state: the object released and in place.

        Meant for a settled scene; :meth:`judge_end_state` settles and calls it twice.
        """

    def end_checks(self) -> dict[str, bool]:
        """The parts of :meth:`success` on the current state, by name (all True exactly
        when it holds), so an evaluation can say which part of the end state a failed
        episode missed."""
        return {"success": self.success()}

    @abstractmethod
    def gendp_criterion(self) -> bool:
        """GenDP's sim check (its ``get_reward``) on the current state; an episode
        passes it when it held at any control step."""

    check_name: ClassVar[str] = "strict end state"

    def manipulated(self) -> sapien.Entity:
        """The object the task moves (whose contacts and rest are checked)."""
        raise NotImplementedError

    def gripper_touches(self, entity: sapien.Entity) -> bool:
        """Whether any finger or palm of any arm touches ``entity`` (SAPIEN contacts)."""
        grip = {
            link.entity.name
            for arm in self.cell.arms
            for link in arm.articulation.get_links()
            if link.get_name().endswith(("finger_link", "gripper_link"))
        }
        for c in self.cell.scene.get_contacts():
            names = {b.entity.name for b in c.bodies}
            if entity.name in names and names & grip and _touching(c):
                return True
        return False

    def touches(self, a: sapien.Entity, b: sapien.Entity) -> bool:
        """Whether entities ``a`` and ``b`` are in contact."""
        for c in self.cell.scene.get_contacts():
            names = [x.entity.name for x in c.bodies]
            if sorted(names) == sorted([a.name, b.name]) and _touching(c):
                return True
        return False

    def at_rest(self) -> bool:
        """Whether the manipulated object is (nearly) still."""
        body = self.manipulated().find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
        return float(np.linalg.norm(body.get_linear_velocity())) < REST_SPEED_M_S

    def judge_end_state(self) -> bool:
        """Settle, strict check, settle again, strict check: True if both hold."""
        ok = True
        for _ in range(2):
            for _ in range(SETTLE_STEPS):
                self.cell.settle(10)
            ok = self.success() and ok
        return ok

    milestones: ClassVar[tuple[str, ...]] = ()
    """Names of the stages an episode passes on its way to success, in order."""

    def reached(self) -> set[str]:
        """The milestones the current state shows (a subset of ``milestones``).

        Rollouts collect them over every control step, so an evaluation can tell where
        its failures stop (for example grasped but not inserted).
        """
        return set()

    @abstractmethod
    def expert(self) -> Iterator[np.ndarray]:
        """Scripted expert: yields one ee-pose action (10 per arm) per control step."""

    def meta(self) -> dict[str, Any]:
        """JSON-able description of the current instance (stored with episodes), with the
        task's part-label names (label id = position in the list)."""
        from dataclasses import asdict

        from gendp_sim.labels import part_table

        return {
            "task": self.name,
            "instance": asdict(self.instance),
            "part_labels": list(part_table(type(self)).names),
        }

    # ------------------------------------------------------------ part labels
    def part_labeler(self) -> PartLabeler:
        """The labeler of the current scene (build it after :meth:`reset`)."""
        from gendp_sim.labels import PartLabeler, part_table

        robot = [link.entity for arm in self.cell.arms for link in arm.articulation.get_links()]
        return PartLabeler(
            self.cell.scene,
            part_table(type(self)),
            ground=self.cell.ground,
            robot_entities=robot,
            refine=self.refine_part_labels,
        )

    def refine_part_labels(
        self, labels: np.ndarray, entity_ids: np.ndarray, world: np.ndarray
    ) -> None:
        """Relabel pixels in place from geometry where no visual shape carries the part.

        labels: (H, W) uint8; entity_ids: (H, W) the entity ``per_scene_id`` per pixel;
        world: (H, W, 3) world points. The base task has nothing to refine.
        """
        return None


class WaypointMotion:
    """Expert motions of one arm, planned from its last planned pose.

    ``move`` interpolates in joint space between IK solutions of the waypoints (the
    solution nearest the previous one, preferring a small forearm roll), so the arm
    never swings through a wrist flip; ``move_linear`` interpolates the ee pose in a
    straight line (for short approach and lift moves). Both yield ee-pose actions
    (FK of the planned joints), which the environment's IK follows continuously.
    """

    def __init__(self, arm: SimArm, gripper: float = 1.0):
        self.arm = arm
        self.q = arm.target.copy()
        self.T = arm.T_world_base @ vx300s.forward_kinematics(self.q)
        self.gripper = float(gripper)

    def _action(self) -> np.ndarray:
        return ee_action_from_pose(self.T[None], np.array([self.gripper]))

    def solve(self, T_target: np.ndarray) -> np.ndarray:
        """Joints (6,) for a world ee pose, nearest the planned joints (best effort)."""
        T_base = self.arm.T_base_world @ T_target
        candidates = vx300s.analytic_ik_candidates(T_base)
        if candidates:
            seed = min(candidates, key=lambda c: float(np.abs(c - self.q).sum() + 0.5 * abs(c[3])))
        else:
            seed = self.q
        q, _ = vx300s.inverse_kinematics(T_base, seed)  # best effort when out of reach
        return q

    def move(
        self, T_target: np.ndarray, steps: int, gripper: float | None = None
    ) -> Iterator[np.ndarray]:
        """Joint-space move to T_target in ``steps`` control steps (smoothstep timing)."""
        q0, q1 = self.q.copy(), self.solve(T_target)
        g0 = self.gripper
        g1 = g0 if gripper is None else float(gripper)
        for k in range(1, steps + 1):
            s = k / steps
            s = s * s * (3 - 2 * s)
            self.q = (1 - s) * q0 + s * q1
            self.T = self.arm.T_world_base @ vx300s.forward_kinematics(self.q)
            self.gripper = (1 - s) * g0 + s * g1
            yield self._action()

    def move_linear(
        self, T_target: np.ndarray, steps: int, gripper: float | None = None
    ) -> Iterator[np.ndarray]:
        """Straight-line ee move (geodesic rotation) to T_target."""
        T0, g0 = self.T.copy(), self.gripper
        g1 = g0 if gripper is None else float(gripper)
        for k in range(1, steps + 1):
            s = k / steps
            s = s * s * (3 - 2 * s)
            T = interpolate_pose(T0, T_target, s)
            q, _ = vx300s.inverse_kinematics(self.arm.T_base_world @ T, self.q)
            self.q = q  # best effort when out of reach; the success check tells
            self.T = self.arm.T_world_base @ vx300s.forward_kinematics(q)
            self.gripper = (1 - s) * g0 + s * g1
            yield self._action()

    def hold(self, steps: int, gripper: float | None = None) -> Iterator[np.ndarray]:
        yield from self.move_linear(self.T.copy(), steps, gripper)


def _touching(contact) -> bool:
    return any(p.separation < TOUCH_SEPARATION_M or np.any(p.impulse != 0) for p in contact.points)


def entity_pose(entity: sapien.Entity) -> np.ndarray:
    """World pose (4, 4) float64 of an entity."""
    return entity.get_pose().to_transformation_matrix().astype(np.float64)
