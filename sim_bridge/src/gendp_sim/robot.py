"""The ViperX 300s arm in SAPIEN, built in code from the MJCF kinematics.

Links, joint offsets and axes come from :mod:`gendp_protocols.robot.vx300s` (the same
model the server and the real bridge use), visuals from the ``gym-aloha`` STL meshes
(mm, scale 0.001). Collisions are on the gripper only (palm box and flat finger pads),
which keeps grasping robust and the arm from snagging on the scene. Joints are driven
by per-joint PD drives with gravity compensation; the two finger slides mirror each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sapien
from gendp_protocols.robot import vx300s
from gendp_protocols.robot.mesh_points import gym_aloha_assets

ARM_STIFFNESS = 10000.0
ARM_DAMPING = 250.0
ARM_FORCE_LIMIT = 200.0
FINGER_STIFFNESS = 3000.0
FINGER_DAMPING = 150.0
FINGER_FORCE_LIMIT = 40.0
LINK_INERTIALS: dict[str, tuple[float, tuple[float, float, float], tuple[float, float, float]]] = {
    "shoulder_link": (0.798614, (0.000259233, -3.3552e-06, 0.0116129), (0.0012, 0.00114, 0.00094)),
    "upper_arm_link": (0.792592, (0.0206949, 0.0, 0.226459), (0.00911, 0.00893, 0.00076)),
    "upper_forearm_link": (0.322228, (0.105723, 0.0, 0.0), (0.00144, 0.00134, 0.000152)),
    "lower_forearm_link": (0.414823, (0.0513477, 0.00680462, 0.0), (0.00059, 0.00055, 0.000156)),
    "wrist_link": (0.115395, (0.046743, 0.0, 0.010565), (5.5e-05, 4.6e-05, 4.3e-05)),
    "gripper_link": (0.259661, (0.0395662, 0.0, 0.00400649), (0.00069, 0.00065, 0.00047)),
}
"""MJCF ``inertial`` mass (kg), centre of mass (m) and principal inertia (kg m^2) per link
(principal axes taken as the link axes; gripper_link includes the fixed gripper_prop)."""
ROBOT_IGNORE_GROUP = 1 << 1
"""Collision g2 bit shared by all robot shapes (with the same g3 id): no self-collision."""


def _pose_from_matrix(T: np.ndarray) -> sapien.Pose:
    return sapien.Pose(np.asarray(T, dtype=np.float32))


def _axis_frame(axis: np.ndarray) -> np.ndarray:
    """Quaternion (wxyz) of a frame whose x axis is ``axis`` (SAPIEN joints act along x)."""
    if np.allclose(axis, [1, 0, 0]):
        return np.array([1.0, 0, 0, 0])
    if np.allclose(axis, [0, 1, 0]):
        return np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # Rz(90): x -> y
    if np.allclose(axis, [0, 0, 1]):
        return np.array([np.cos(np.pi / 4), 0, -np.sin(np.pi / 4), 0])  # Ry(-90): x -> z
    raise ValueError(f"axis {axis} is not a coordinate axis")


@dataclass
class ArmMaterial:
    """Render colours of the arm."""

    body: tuple[float, float, float, float] = (0.12, 0.12, 0.13, 1.0)
    gripper: tuple[float, float, float, float] = (0.2, 0.2, 0.22, 1.0)


def build_vx300s(
    scene: sapien.Scene,
    T_world_base: np.ndarray,
    name: str = "left",
    robot_id: int = 1,
    colors: ArmMaterial | None = None,
) -> sapien.physx.PhysxArticulation:
    """Build one fixed-base arm at ``T_world_base`` (4, 4); returns the articulation.

    Active joints: the 6 of ``vx300s.JOINT_NAMES`` then ``left_finger``, ``right_finger``.
    """
    colors = colors or ArmMaterial()
    assets = gym_aloha_assets()
    body_mat = sapien.render.RenderMaterial(base_color=list(colors.body), roughness=0.6)
    grip_mat = sapien.render.RenderMaterial(base_color=list(colors.gripper), roughness=0.5)
    pad_phys = scene.create_physical_material(
        static_friction=2.0, dynamic_friction=2.0, restitution=0
    )
    builder = scene.create_articulation_builder()
    builder.set_initial_pose(_pose_from_matrix(T_world_base))

    def add_meshes(link: sapien.ArticulationBuilder, link_name: str, mat) -> None:
        for geom in vx300s.LINK_MESHES[link_name]:
            link.add_visual_from_file(
                str(assets / geom.file),
                pose=_pose_from_matrix(geom.pose),
                scale=(0.001, 0.001, 0.001),
                material=mat,
            )

    parent = builder.create_link_builder()
    parent.set_name(f"{name}/base_link")
    add_meshes(parent, "base_link", body_mat)
    for i, joint in enumerate(vx300s.JOINT_NAMES):
        link_name = vx300s.LINK_NAMES[i + 1]
        link = builder.create_link_builder(parent)
        link.set_name(f"{name}/{link_name}")
        link.set_joint_name(f"{name}/{joint}")
        q_axis = _axis_frame(vx300s.JOINT_AXES[i])
        link.set_joint_properties(
            "revolute",
            limits=[vx300s.JOINT_LIMITS[i].tolist()],
            pose_in_parent=sapien.Pose(vx300s.JOINT_OFFSETS[i], q_axis),
            pose_in_child=sapien.Pose([0, 0, 0], q_axis),
        )
        add_meshes(link, link_name, grip_mat if link_name == "gripper_link" else body_mat)
        mass, com, inertia = LINK_INERTIALS[link_name]
        link.set_mass_and_inertia(mass, sapien.Pose(com), list(inertia))
        parent = link
    # palm and finger carriage (gripper_link frame)
    parent.add_box_collision(sapien.Pose([0.045, 0, 0]), [0.028, 0.04, 0.03], material=pad_phys)
    lo, hi = vx300s.FINGER_JOINT_LIMITS
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = builder.create_link_builder(parent)
        finger.set_name(f"{name}/{side}_finger_link")
        finger.set_joint_name(f"{name}/{side}_finger")
        q_axis = _axis_frame(np.array([0, 1, 0]))
        limits = [lo, hi] if sign > 0 else [-hi, -lo]
        finger.set_joint_properties(
            "prismatic",
            limits=[limits],
            pose_in_parent=sapien.Pose([vx300s.FINGER_LINK_OFFSET_M, 0, 0], q_axis),
            pose_in_child=sapien.Pose([0, 0, 0], q_axis),
        )
        add_meshes(finger, f"{side}_finger_link", grip_mat)
        # flat pad: inner face at FINGER_PAD_INNER_M inward of the link, x 0.02..0.085
        inner = -sign * vx300s.FINGER_PAD_INNER_M
        half_y = 0.006
        finger.add_box_collision(
            sapien.Pose([0.0525, inner + sign * half_y, 0]),
            [0.0325, half_y, 0.012],
            material=pad_phys,
        )
        finger.set_mass_and_inertia(0.035, sapien.Pose(), [2e-5, 2e-5, 2e-5])
    robot = builder.build(fix_root_link=True)
    robot.set_name(name)
    for link in robot.get_links():
        for shape in link.get_collision_shapes():
            shape.set_collision_groups([1, 1, ROBOT_IGNORE_GROUP, robot_id])
    for j, joint in enumerate(robot.get_active_joints()):
        if j < 6:
            joint.set_drive_property(ARM_STIFFNESS, ARM_DAMPING, ARM_FORCE_LIMIT, "acceleration")
        else:
            joint.set_drive_property(FINGER_STIFFNESS, FINGER_DAMPING, FINGER_FORCE_LIMIT, "force")
        joint.set_friction(0.0)
    return robot


class SimArm:
    """One driven arm: joint targets, gripper opening, gravity compensation, state.

    ``T_world_base`` (4, 4) is where the arm base sits; all ee poses here are in the
    world frame and go through the shared ``vx300s`` model for FK and IK.
    """

    def __init__(self, scene: sapien.Scene, T_world_base: np.ndarray, name: str, robot_id: int):
        self.name = name
        self.T_world_base = np.asarray(T_world_base, dtype=np.float64)
        self.T_base_world = np.linalg.inv(self.T_world_base)
        self.articulation = build_vx300s(scene, self.T_world_base, name, robot_id)
        self.joints = self.articulation.get_active_joints()
        self.target = np.zeros(6)
        self.gripper_target = 1.0
        self.last_ik_converged = True

    # ---------------------------------------------------------------- state
    def set_state(self, q: np.ndarray, gripper: float) -> None:
        """Teleport to joint positions q (6,) and opening, and hold there."""
        qf = float(np.clip(vx300s.finger_position(gripper), *vx300s.FINGER_JOINT_LIMITS))
        full = np.concatenate([np.asarray(q, dtype=np.float64), [qf, -qf]])
        self.articulation.set_qpos(full.astype(np.float32))
        self.articulation.set_qvel(np.zeros(8, dtype=np.float32))
        self.target = np.asarray(q, dtype=np.float64).copy()
        self.gripper_target = float(gripper)
        self.apply_targets(self.target, self.gripper_target)

    def qpos(self) -> np.ndarray:
        """Arm joint positions (6,)."""
        return self.articulation.get_qpos()[:6].astype(np.float64)

    def gripper_opening(self) -> float:
        """Measured opening 0..1 from the finger slide positions."""
        q = self.articulation.get_qpos()
        qf = 0.5 * (float(q[6]) - float(q[7]))
        return float(
            (qf - vx300s.FINGER_CLOSED_M) / (vx300s.FINGER_OPEN_M - vx300s.FINGER_CLOSED_M)
        )

    def ee_pose(self) -> np.ndarray:
        """World ee pose (4, 4) by FK of the measured joints."""
        return self.T_world_base @ vx300s.forward_kinematics(self.qpos())

    def joint_state(self) -> np.ndarray:
        """ALOHA layout (7,): 6 joints + normalized gripper."""
        return np.concatenate([self.qpos(), [self.gripper_opening()]])

    # ---------------------------------------------------------------- control
    def apply_targets(self, q: np.ndarray, gripper: float) -> None:
        for j in range(6):
            self.joints[j].set_drive_target(float(q[j]))
        qf = float(vx300s.finger_position(np.clip(gripper, 0.0, 1.0)))
        self.joints[6].set_drive_target(qf)
        self.joints[7].set_drive_target(-qf)

    def joint_target_from_ee(self, T_world_ee: np.ndarray) -> np.ndarray:
        """IK from the current target as the seed; keeps the last target when it fails."""
        q, ok = vx300s.inverse_kinematics(self.T_base_world @ T_world_ee, self.target)
        self.last_ik_converged = ok
        return q

    def compensate_gravity(self) -> None:
        self.articulation.set_qf(
            self.articulation.compute_passive_force(gravity=True, coriolis_and_centrifugal=True)
        )
