"""The simulated workcell: table, arm(s), lights, cameras, the control loop.

Physics runs at ``PHYSICS_DT`` (0.004 s) with ``SUBSTEPS`` (10) per control step, so
the bridge is controlled at 25 Hz. Joint targets are interpolated linearly over the
substeps. The world frame has z up and the table top at z = 0.

Arms follow the ALOHA layout: the left arm first, based at ``(-0.469, 0, 0)`` facing
+x; a second (right) arm faces it from ``(0.469, 0, 0)``. A one-arm task uses the left
arm only and its action vector is that arm's part of the ALOHA layout: ``joint_pos`` is
7-D (6 joints + normalized gripper), ``ee_pose`` is 10-D (world xyz, 6D rotation,
gripper).
"""

from __future__ import annotations

import numpy as np
import sapien
from gendp_protocols import ACTION_SPACES
from gendp_protocols.rotations import pose_from_ee_action

from gendp_sim.cameras import CameraRig, CameraSpec, default_rig
from gendp_sim.poses import pose, rot_z
from gendp_sim.robot import SimArm

PHYSICS_DT = 0.004
SUBSTEPS = 10
CONTROL_DT = PHYSICS_DT * SUBSTEPS
ARM_BASES = (pose(rot_z(0.0), (-0.469, 0.0, 0.0)), pose(rot_z(np.pi), (0.469, 0.0, 0.0)))
ARM_NAMES = ("left", "right")
TABLE_COLOR = (0.55, 0.45, 0.35, 1.0)
MAX_JOINT_STEP_RAD = 0.25
"""Largest change of an arm joint target per control step (6.25 rad/s): a jumpy action
(an IK branch flip, a bad policy output) is spread over several steps instead of
whipping the arm."""


class Workcell:
    """One SAPIEN scene with the table, ``n_arms`` arms and (optionally) the cameras."""

    def __init__(
        self,
        n_arms: int = 1,
        width: int = 640,
        height: int = 480,
        render: bool = True,
        cameras: list[CameraSpec] | None = None,
    ):
        if n_arms not in (1, 2):
            raise ValueError(f"n_arms: expected 1 or 2, got {n_arms}")
        self.scene = sapien.Scene()
        self.scene.set_timestep(PHYSICS_DT)
        table_mat = sapien.render.RenderMaterial(base_color=list(TABLE_COLOR), roughness=0.9)
        phys = self.scene.create_physical_material(1.0, 1.0, 0.0)
        self.ground = self.scene.add_ground(0.0, render_material=table_mat, material=phys)
        self.scene.set_ambient_light([0.45, 0.45, 0.45])
        self.scene.add_directional_light([0.3, 0.4, -1.0], [0.7, 0.7, 0.7], shadow=False)
        self.scene.add_directional_light([-0.5, -0.2, -1.0], [0.35, 0.35, 0.35], shadow=False)
        self.arms = [SimArm(self.scene, ARM_BASES[i], ARM_NAMES[i], i + 1) for i in range(n_arms)]
        self.rig = (
            CameraRig(self.scene, cameras or default_rig(), width, height) if render else None
        )
        self.step_count = 0

    @property
    def n_arms(self) -> int:
        return len(self.arms)

    def action_dim(self, action_space: str) -> int:
        return ACTION_SPACES[action_space] * self.n_arms

    def joint_targets_from_action(
        self, action: np.ndarray, action_space: str
    ) -> list[tuple[np.ndarray, float]]:
        """Per arm (joint target (6,), gripper opening) for one action (D,)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.action_dim(action_space):
            raise ValueError(
                f"action: {action_space} for {self.n_arms} arm(s) needs "
                f"{self.action_dim(action_space)} values, got {a.shape[0]}"
            )
        if action_space == "joint_pos":
            per = a.reshape(self.n_arms, 7)
            raw = [(per[i, :6].copy(), float(per[i, 6])) for i in range(self.n_arms)]
        else:
            T, g = pose_from_ee_action(a)
            raw = [(arm.joint_target_from_ee(T[i]), float(g[i])) for i, arm in enumerate(self.arms)]
        out = []
        for arm, (q, grip) in zip(self.arms, raw):
            step = np.clip(q - arm.target, -MAX_JOINT_STEP_RAD, MAX_JOINT_STEP_RAD)
            out.append((arm.target + step, float(np.clip(grip, 0.0, 1.0))))
        return out

    def step(self, action: np.ndarray, action_space: str) -> None:
        """One control step: drive every arm toward the action over SUBSTEPS physics steps."""
        targets = self.joint_targets_from_action(action, action_space)
        starts = [(arm.target.copy(), arm.gripper_target) for arm in self.arms]
        for k in range(1, SUBSTEPS + 1):
            s = k / SUBSTEPS
            for arm, (q0, g0), (q1, g1) in zip(self.arms, starts, targets):
                arm.apply_targets((1 - s) * q0 + s * q1, (1 - s) * g0 + s * g1)
                arm.compensate_gravity()
            self.scene.step()
        for arm, (q1, g1) in zip(self.arms, targets):
            arm.target, arm.gripper_target = q1, g1
        self.step_count += 1

    def settle(self, steps: int = 10) -> None:
        """Physics steps holding the current targets (after placing objects)."""
        for _ in range(steps):
            for arm in self.arms:
                arm.compensate_gravity()
            self.scene.step()
