"""Hang Mug: pick a mug standing on the table and hang it by its handle on a mug tree.

Success (strict, judged on the settled end state): the branch passes through the
handle's opening (geometrically, from the instance), the mug touches neither the table
nor the gripper. GenDP's looser criterion (``gendp_criterion``: the mug's centre within
0.1 m of the pole in xy and 0.1 m < z < 0.3 m, at any step) is reported beside it.
The expert pinches the rim top-down on the side opposite the
handle, lifts the mug, turns it so the handle's hole faces along the branch, threads
the hole onto the branch from beyond its tip (moving along the tilted branch line),
lowers the handle onto the branch and lets go, all from ground-truth poses.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import sapien

from gendp_sim.objects import MugSpec, MugTreeSpec, build_mug, build_mug_tree
from gendp_sim.poses import pose, rot_z
from gendp_sim.tasks.base import Task, WaypointMotion, entity_pose, split_of_instance_seed

PAD_BELOW_RIM = 0.012
"""The ee (pad centre) sits this far below the rim when pinching it."""


@dataclass(frozen=True)
class MugInstance:
    seed: int
    mug: MugSpec
    tree: MugTreeSpec


class HangMug(Task):
    name = "hang_mug"
    max_steps = 240
    parts = {
        "mug": ("mug_body", "mug_handle"),
        "mug_tree": ("tree_pole", "tree_base", "tree_branch"),
    }
    reference_channels = {"mug_handle": "mug_handle", "branch": "tree_branch"}

    def make_instance(self, instance_seed: int) -> MugInstance:
        rng = np.random.default_rng([instance_seed, 11])
        split = split_of_instance_seed(instance_seed)
        return MugInstance(
            instance_seed, MugSpec.sample(rng, split), MugTreeSpec.sample(rng, split)
        )

    def build(self, scene: sapien.Scene, instance: MugInstance, rng: np.random.Generator) -> None:
        handle_yaw = rng.uniform(-0.7, 0.7)  # the handle points away from the robot (+x)
        p = [rng.uniform(-0.12, -0.06), rng.uniform(-0.15, -0.08), 0.0]
        self.mug = build_mug(scene, instance.mug)
        self.mug.set_pose(sapien.Pose(pose(rot_z(handle_yaw), p).astype(np.float32)))
        branch_yaw = -np.pi / 2 + rng.uniform(-0.35, 0.35)  # the branch points at the mug side
        t = [rng.uniform(-0.1, -0.04), rng.uniform(0.1, 0.15), 0.0]
        self.tree = build_mug_tree(scene, instance.tree)
        self.tree.set_pose(sapien.Pose(pose(rot_z(branch_yaw), t).astype(np.float32)))

    def mug_center(self) -> np.ndarray:
        T = entity_pose(self.mug)
        return T[:3, 3] + T[:3, 2] * self.instance.mug.height / 2

    def manipulated(self) -> sapien.Entity:
        return self.mug

    def handle_around_branch(self) -> bool:
        """Whether the branch's axis passes through the handle's opening: the branch
        segment crosses the handle's plane (the mug's x-z plane) at a point inside the
        polygon of the handle's centre line closed along the mug wall."""
        T_mug_tree = np.linalg.inv(entity_pose(self.mug)) @ entity_pose(self.tree)
        a, b = (
            T_mug_tree[:3, :3] @ p + T_mug_tree[:3, 3] for p in self.instance.tree.branch_segment()
        )
        if a[1] * b[1] > 0 or a[1] == b[1]:
            return False
        s = a[1] / (a[1] - b[1])
        hit = a + s * (b - a)
        return _inside_polygon(hit[[0, 2]], self.instance.mug.handle_path())

    def off_table(self) -> bool:
        """The mug touches neither the table nor the tree's base plate (bottom above it)."""
        return bool(entity_pose(self.mug)[2, 3] > 0.02) and not self.touches(
            self.mug, self.cell.ground
        )

    def success(self) -> bool:
        """Strict: handle around the branch, off the table, no finger or palm touching."""
        return (
            self.handle_around_branch() and self.off_table() and not self.gripper_touches(self.mug)
        )

    def end_checks(self) -> dict[str, bool]:
        return {
            "handle_around_branch": self.handle_around_branch(),
            "off_table": self.off_table(),
            "released": not self.gripper_touches(self.mug),
        }

    def gendp_criterion(self) -> bool:
        """GenDP's ``get_reward``: the mug's centre within 0.1 m of the tree's pole in xy
        and 0.1 m < z < 0.3 m (held in the hand counts)."""
        c = self.mug_center()
        pole = entity_pose(self.tree)[:3, 3]
        return bool(np.linalg.norm(c[:2] - pole[:2]) < 0.1 and 0.1 < c[2] < 0.3)

    milestones = ("lifted", "at_tree", "on_branch", "released")

    def reached(self) -> set[str]:
        """lifted: 3 cm off the table; at_tree: GenDP's criterion holds (maybe in hand);
        on_branch: the handle around the branch; released: on the branch, off the table,
        no finger touching."""
        out = set()
        if entity_pose(self.mug)[2, 3] > 0.03:
            out.add("lifted")
        if self.gendp_criterion():
            out.add("at_tree")
        if self.handle_around_branch():
            out.add("on_branch")
            if self.success():
                out.add("released")
        return out

    def expert(self) -> Iterator[np.ndarray]:
        arm = self.cell.arms[0]
        mug, tree = self.instance.mug, self.instance.tree
        T_m = entity_pose(self.mug)
        d = T_m[:3, 0].copy()  # handle direction
        d[2] = 0
        d /= np.linalg.norm(d)
        rim = T_m[:3, 3] - d * (mug.radius - mug.wall / 2)
        down = np.array([0.0, 0.0, -1.0])
        R_grasp = np.stack([down, d, np.cross(down, d)], axis=1)
        grasp = pose(R_grasp, [rim[0], rim[1], mug.height - PAD_BELOW_RIM])
        motion = WaypointMotion(arm, 1.0)
        # high pre-grasp, then straight down: the joint-space move never sweeps the mug
        yield from motion.move(pose(R_grasp, grasp[:3, 3] + [0, 0, 0.15]), 30, 1.0)
        yield from motion.move_linear(grasp, 20)
        yield from motion.hold(10, 0.0)
        yield from motion.hold(4)
        yield from motion.move_linear(pose(R_grasp, grasp[:3, 3] + [0, 0, 0.12]), 15)

        # where the handle hole sits in the hand (ground truth), against the hand as it is
        # (not as planned: see InsertPencil.expert)
        T_ee_mug = np.linalg.inv(arm.ee_pose()) @ entity_pose(self.mug)
        hole_in_mug = np.array([mug.radius + mug.handle_reach / 2 - 0.001, 0, mug.height / 2, 1])
        T_tree = entity_pose(self.tree)
        b3 = T_tree[:3, :3] @ np.array([np.cos(tree.branch_tilt), 0, np.sin(tree.branch_tilt)])
        b = b3.copy()
        b[2] = 0
        b /= np.linalg.norm(b)
        start = T_tree[:3, :3] @ np.array([tree.pole_radius * 0.5, 0, tree.branch_height])
        start += T_tree[:3, 3]
        length = np.linalg.norm(tree.branch_tip() - [tree.pole_radius * 0.5, 0, tree.branch_height])
        # mug yaw at the tree: handle direction across the branch, gripper on the robot side
        best = None
        for sign in (1.0, -1.0):
            d_place = sign * np.cross([0, 0, 1.0], b)
            R_ee = np.stack([down, d_place, np.cross(down, d_place)], axis=1)
            ee_at = lambda s, R_ee=R_ee: _ee_for_hole(  # noqa: E731
                start + b3 * s, R_ee, T_ee_mug, hole_in_mug
            )
            reach = np.linalg.norm(ee_at(0.5 * length)[:2, 3] - arm.T_world_base[:2, 3])
            if best is None or reach < best[0]:
                best = (reach, ee_at)
        ee_at = best[1]
        yield from motion.move(ee_at(length + 0.05), 40)
        yield from motion.move_linear(ee_at(0.5 * length), 25)
        hole_half = (mug.handle_height - mug.handle_thickness) / 2
        lowered = ee_at(0.5 * length)
        lowered[2, 3] -= hole_half - tree.branch_radius - 0.003
        yield from motion.move_linear(lowered, 12)
        yield from motion.hold(8, 1.0)
        up = motion.T.copy()
        up[2, 3] += 0.07
        yield from motion.move_linear(up, 12)
        yield from motion.hold(15)


def _ee_for_hole(
    hole_world: np.ndarray, R_ee: np.ndarray, T_ee_mug: np.ndarray, hole_in_mug: np.ndarray
) -> np.ndarray:
    """ee pose (4, 4) with rotation R_ee that puts the mug's handle hole at hole_world."""
    hole_in_ee = (T_ee_mug @ hole_in_mug)[:3]
    return pose(R_ee, hole_world - R_ee @ hole_in_ee)


def _inside_polygon(point: np.ndarray, polygon: np.ndarray) -> bool:
    """Even-odd test: is ``point`` (2,) inside the closed ``polygon`` (N, 2)?"""
    x, y = point
    inside = False
    for (x0, y0), (x1, y1) in zip(polygon, np.roll(polygon, -1, axis=0)):
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside
