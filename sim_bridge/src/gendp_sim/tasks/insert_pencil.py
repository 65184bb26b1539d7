"""Insert Pencil: pick a pencil lying on the table and stand it, tip down, in a sharpener.

Success (strict, judged on the settled end state): the pencil stands tip down (axis
within ~37 degrees of vertical) with its lower end inside the hole's walls (inside the
footprint, below the funnel) and no finger touches it. GenDP's looser criterion
(``gendp_criterion``: centre above 0.05 m and upright, at any step) is reported beside
it. The expert grasps the pencil top-down with the pencil along the
gripper's z axis, lifts it, turns the gripper to point horizontally (which stands the
pencil up, tip down), moves it over the hole from ground-truth poses, lowers and lets go.
The hole is generous (13.5-15 mm half-width for 5-6.5 mm pencils, walls 60-70 mm high, a
45-degree funnel 10 mm deep on top, so a pencil standing in it leans at most ~31 degrees) and the pads grip firmly.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import sapien

from gendp_sim.objects import (
    FUNNEL_M,
    PencilSpec,
    SharpenerSpec,
    build_pencil,
    build_sharpener,
)
from gendp_sim.poses import pose, rot_z
from gendp_sim.tasks.base import Task, WaypointMotion, entity_pose, split_of_instance_seed

GRASP_EE_HEIGHT = 0.027
"""ee height for the top-down grasp (pad tips ~3 mm above the table)."""
UPRIGHT_COS = 0.8
"""Upright: the pencil axis within acos(0.8) ~ 37 degrees of vertical (GenDP's threshold)."""


@dataclass(frozen=True)
class PencilInstance:
    seed: int
    pencil: PencilSpec
    sharpener: SharpenerSpec


class InsertPencil(Task):
    name = "insert_pencil"
    max_steps = 200
    parts = {
        "pencil": ("pencil_body", "pencil_tip", "pencil_eraser"),
        "sharpener": ("sharpener_body", "sharpener_hole"),
    }
    reference_channels = {"pencil": "pencil", "sharpener": "sharpener"}
    place_offset: tuple[float, float] = (0.0, 0.0)
    """xy error (m) the expert adds where it lowers the tip (to test how forgiving it is)."""

    def make_instance(self, instance_seed: int) -> PencilInstance:
        rng = np.random.default_rng([instance_seed, 7])
        split = split_of_instance_seed(instance_seed)
        return PencilInstance(
            instance_seed, PencilSpec.sample(rng, split), SharpenerSpec.sample(rng, split)
        )

    def build(
        self, scene: sapien.Scene, instance: PencilInstance, rng: np.random.Generator
    ) -> None:
        spec = instance.pencil
        tip_yaw = np.pi + rng.uniform(-0.6, 0.6)  # the tip points back towards the robot
        p = [rng.uniform(-0.13, -0.05), rng.uniform(-0.16, -0.08), spec.radius + 0.0005]
        self.pencil = build_pencil(scene, spec)
        self.pencil.set_pose(sapien.Pose(pose(rot_z(tip_yaw), p).astype(np.float32)))
        s = [rng.uniform(-0.12, -0.04), rng.uniform(0.06, 0.14), 0.0]
        self.sharpener = build_sharpener(scene, instance.sharpener)
        self.sharpener.set_pose(
            sapien.Pose(pose(rot_z(rng.uniform(-0.4, 0.4)), s).astype(np.float32))
        )

    def refine_part_labels(
        self, labels: np.ndarray, entity_ids: np.ndarray, world: np.ndarray
    ) -> None:
        """The hole: sharpener pixels inside the funnel's top opening in xy (the inner
        faces of the walls are the same boxes as the body)."""
        from gendp_sim.labels import part_table

        table = part_table(type(self))
        on = entity_ids == self.sharpener.per_scene_id
        if not on.any():
            return
        T_inv = np.linalg.inv(entity_pose(self.sharpener))
        local = world[on] @ T_inv[:3, :3].T + T_inv[:3, 3]
        opening = self.instance.sharpener.hole_half + FUNNEL_M + 0.001
        inside = np.abs(local[:, :2]).max(axis=1) < opening
        sub = labels[on]
        sub[inside] = table.id("sharpener_hole")
        labels[on] = sub

    # --------------------------------------------------------------- checks
    milestones = ("lifted", "upright", "in_hole", "released")

    def manipulated(self) -> sapien.Entity:
        return self.pencil

    def pencil_axis(self) -> np.ndarray:
        """Unit vector (3,) from the pencil's back end to its tip (world)."""
        return entity_pose(self.pencil)[:3, 0]

    def lower_end_in_sharpener(self) -> np.ndarray:
        """The pencil's lower end (3,) in the sharpener frame (hole centre on the table)."""
        T = entity_pose(self.pencil)
        axis = T[:3, 0]
        lower_end = T[:3, 3] - np.sign(axis[2]) * axis * self.instance.pencil.length / 2
        return (np.linalg.inv(entity_pose(self.sharpener)) @ np.append(lower_end, 1.0))[:3]

    def hole_checks(self) -> dict[str, bool]:
        """The parts of :meth:`in_hole`: ``tip_down`` (upright, tip first: the axis within
        ~37 degrees of vertical), ``in_footprint`` (the lower end inside the hole's walls
        in xy), ``below_funnel`` (the lower end between the hole's floor and the funnel)."""
        local = self.lower_end_in_sharpener()
        spec = self.instance.sharpener
        return {
            "tip_down": bool(self.pencil_axis()[2] < -UPRIGHT_COS),
            "in_footprint": bool(np.all(np.abs(local[:2]) < spec.hole_half)),
            "below_funnel": bool(-0.005 < local[2] < spec.height - FUNNEL_M),
        }

    def in_hole(self) -> bool:
        """Tip down and upright (axis within ~37 degrees of vertical), the lower end
        inside the hole's walls: within its footprint and below the funnel."""
        return all(self.hole_checks().values())

    def end_checks(self) -> dict[str, bool]:
        return {**self.hole_checks(), "released": not self.gripper_touches(self.pencil)}

    def success(self) -> bool:
        """Strict: in the hole (:meth:`in_hole`) and no finger or palm touches the pencil."""
        return self.in_hole() and not self.gripper_touches(self.pencil)

    def gendp_criterion(self) -> bool:
        """GenDP's ``get_reward``: centre above 0.05 m and the axis within ~37 degrees
        of vertical (either way up); no hole test, no release."""
        T = entity_pose(self.pencil)
        return bool(T[2, 3] > 0.05 and abs(T[2, 0]) > UPRIGHT_COS)

    def reached(self) -> set[str]:
        """lifted: 2 cm off the table; upright: lifted and standing; in_hole: the lower
        end inside the hole's walls (maybe still in the hand); released: in the hole
        with no finger touching it."""
        T = entity_pose(self.pencil)
        lifted = T[2, 3] > self.instance.pencil.radius + 0.02
        out = {"lifted"} if lifted else set()
        if lifted and abs(T[2, 0]) > UPRIGHT_COS:
            out.add("upright")
        if self.in_hole():
            out.add("in_hole")
            if not self.gripper_touches(self.pencil):
                out.add("released")
        return out

    # --------------------------------------------------------------- expert
    def expert(self) -> Iterator[np.ndarray]:
        arm = self.cell.arms[0]
        spec = self.instance.pencil
        T_p = entity_pose(self.pencil)
        tip_dir = T_p[:3, 0].copy()
        tip_dir[2] = 0
        tip_dir /= np.linalg.norm(tip_dir)
        # top-down grasp: gripper x down, gripper z along the pencil towards its back end
        x_g = np.array([0.0, 0.0, -1.0])
        z_g = -tip_dir
        R_grasp = np.stack([x_g, np.cross(z_g, x_g), z_g], axis=1)
        grasp_pt = T_p[:3, 3] - tip_dir * 0.18 * spec.length
        grasp = pose(R_grasp, [grasp_pt[0], grasp_pt[1], GRASP_EE_HEIGHT])
        motion = WaypointMotion(arm, 1.0)
        yield from motion.move(pose(R_grasp, grasp[:3, 3] + [0, 0, 0.1]), 30, 1.0)
        yield from motion.move_linear(grasp, 15)
        yield from motion.hold(10, 0.0)
        yield from motion.hold(4)
        yield from motion.move_linear(pose(R_grasp, grasp[:3, 3] + [0, 0, 0.17]), 18)
        # from the ground truth: where the pencil sits in the hand, against the hand as it
        # is (the arm trails its plan by however its drives lag: 2 steps in the sim, about
        # 1 through the rig's servos; against the plan the aim would be off by the lag)
        T_ee_pencil = np.linalg.inv(arm.ee_pose()) @ entity_pose(self.pencil)
        hole = entity_pose(self.sharpener)[:3, 3]
        h = hole - arm.T_world_base[:3, 3]
        h[2] = 0
        h /= np.linalg.norm(h)
        R_place = np.stack([h, np.cross([0, 0, 1.0], h), [0, 0, 1.0]], axis=1)
        lower_end_in_ee = T_ee_pencil[:3, :3] @ [spec.length / 2, 0, 0] + T_ee_pencil[:3, 3]

        def ee_for_tip(z: float) -> np.ndarray:
            target = np.array([hole[0] + self.place_offset[0], hole[1] + self.place_offset[1], z])
            return pose(R_place, target - R_place @ lower_end_in_ee)

        above = self.instance.sharpener.height + 0.03
        yield from motion.move(ee_for_tip(above), 35)
        yield from motion.move_linear(ee_for_tip(0.008), 20)
        yield from motion.hold(8, 1.0)
        back = motion.T.copy()
        back[:3, 3] -= 0.07 * h  # slide the open fingers off the pencil, then rise
        yield from motion.move_linear(back, 12)
        back[2, 3] += 0.05
        yield from motion.move_linear(back, 8)
        yield from motion.hold(4)
