"""Procedural task objects from primitive shapes (boxes, cylinders, capsules).

Every builder returns a built actor whose frame is documented in its docstring; the
shapes are convex primitives so contacts stay stable at dt = 0.004 s.
SAPIEN cylinders and capsules lie along their local x axis.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np
import sapien

from gendp_sim.poses import pose, rot_y, rot_z


def random_color(rng: np.random.Generator, sat=(0.5, 0.9), val=(0.5, 0.95)) -> tuple[float, ...]:
    h, s, v = rng.random(), rng.uniform(*sat), rng.uniform(*val)
    return (*colorsys.hsv_to_rgb(h, s, v), 1.0)


def _mat(color) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=list(color), roughness=0.7)


def _spose(T: np.ndarray) -> sapien.Pose:
    return sapien.Pose(np.asarray(T, dtype=np.float32))


# ---------------------------------------------------------------------------- pencil


@dataclass(frozen=True)
class PencilSpec:
    """A pencil: body length/radius, sharpened tip length, colours, eraser or not."""

    length: float
    radius: float
    tip_length: float
    color: tuple[float, ...]
    eraser: bool
    eraser_color: tuple[float, ...] = (0.9, 0.55, 0.6, 1.0)

    @staticmethod
    def sample(rng: np.random.Generator) -> PencilSpec:
        return PencilSpec(
            length=float(rng.uniform(0.13, 0.17)),
            radius=float(rng.uniform(0.005, 0.0065)),
            tip_length=float(rng.uniform(0.015, 0.028)),
            color=random_color(rng),
            eraser=bool(rng.random() < 0.5),
        )


def build_pencil(scene: sapien.Scene, spec: PencilSpec, name: str = "pencil") -> sapien.Entity:
    """Pencil actor: origin at the middle of its full length, +x towards the tip."""
    b = scene.create_actor_builder()
    phys = scene.create_physical_material(1.5, 1.5, 0.0)
    half = spec.length / 2
    body_half = half - spec.tip_length / 2
    body_center = -spec.tip_length / 2
    b.add_cylinder_collision(
        sapien.Pose([body_center, 0, 0]), spec.radius, body_half, material=phys, density=700
    )
    b.add_cylinder_visual(
        sapien.Pose([body_center, 0, 0]), spec.radius, body_half, _mat(spec.color)
    )
    # sharpened tip as stepped cones: wood then graphite
    steps = 4
    wood = (0.85, 0.7, 0.5, 1.0)
    for k in range(steps):
        seg = spec.tip_length / steps
        x = half - spec.tip_length + (k + 0.5) * seg
        r = spec.radius * (1 - (k + 0.5) / steps) + 0.0008
        color = (0.15, 0.15, 0.15, 1.0) if k == steps - 1 else wood
        b.add_cylinder_visual(sapien.Pose([x, 0, 0]), r, seg / 2, _mat(color))
    b.add_cylinder_collision(
        sapien.Pose([half - spec.tip_length / 2, 0, 0]),
        spec.radius * 0.45,
        spec.tip_length / 2,
        material=phys,
        density=700,
    )
    if spec.eraser:
        b.add_cylinder_visual(
            sapien.Pose([-half + 0.006, 0, 0]), spec.radius * 1.02, 0.006, _mat(spec.eraser_color)
        )
    b.set_name(name)
    return b.build(name=name)


# ----------------------------------------------------------------------- sharpener


@dataclass(frozen=True)
class SharpenerSpec:
    """A block with a square vertical hole through it (the pencil goes in the hole)."""

    outer_half: float
    height: float
    hole_half: float
    color: tuple[float, ...]
    round_outer: bool

    @staticmethod
    def sample(rng: np.random.Generator) -> SharpenerSpec:
        return SharpenerSpec(
            outer_half=float(rng.uniform(0.03, 0.04)),
            height=float(rng.uniform(0.06, 0.07)),
            hole_half=float(rng.uniform(0.0135, 0.015)),
            color=random_color(rng),
            round_outer=bool(rng.random() < 0.5),
        )


FUNNEL_M = 0.01
"""The hole's top edge is chamfered 45 degrees this deep and wide: a tip released up to
~1 cm off the hole slides in."""


def build_sharpener(
    scene: sapien.Scene, spec: SharpenerSpec, name: str = "sharpener"
) -> sapien.Entity:
    """Static holder: origin at the hole centre on the table, z up.

    Per side: the wall below the funnel, the rim outside it, and a 45-degree plate (the
    funnel) from the hole's edge ``FUNNEL_M`` below the top to ``FUNNEL_M`` outwards.
    """
    b = scene.create_actor_builder()
    phys = scene.create_physical_material(0.3, 0.3, 0.0)  # low friction: tips slide in
    mat = _mat(spec.color)
    hole, outer, height, c = spec.hole_half, spec.outer_half, spec.height, FUNNEL_M
    plate = 0.002
    normal = np.array([np.sqrt(0.5), 0.0, -np.sqrt(0.5)])  # into the wall
    for ang in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2):
        R = rot_z(ang)
        parts = [
            (
                R,
                [(hole + outer) / 2, 0, (height - c) / 2],
                [(outer - hole) / 2, outer, (height - c) / 2],
            ),
            (
                R,
                [(hole + c + outer) / 2, 0, height - c / 2],
                [(outer - hole - c) / 2, outer, c / 2],
            ),
            (
                R @ rot_y(np.pi / 4),
                np.array([hole + c / 2, 0, height - c / 2]) + plate * normal,
                [plate, hole + c, c * np.sqrt(0.5)],
            ),
        ]
        for R_part, centre, half in parts:
            T = pose(R_part, R @ np.asarray(centre, dtype=np.float64))
            b.add_box_collision(_spose(T), half, material=phys)
            b.add_box_visual(_spose(T), half, mat)
        if spec.round_outer:  # a visual flourish: posts on the corners
            corner = R @ np.array([outer, outer, height / 2])
            b.add_cylinder_visual(_spose(pose(rot_y(np.pi / 2), corner)), 0.006, height / 2, mat)
    b.set_name(name)
    return b.build_static(name=name)


# ---------------------------------------------------------------------------- mug


@dataclass(frozen=True)
class MugSpec:
    """A mug: body radius/height, wall thickness, handle (round or square) size, colours."""

    radius: float
    height: float
    wall: float
    handle_shape: str  # "round" | "square"
    handle_height: float
    handle_reach: float
    handle_thickness: float
    color: tuple[float, ...]
    stripe_color: tuple[float, ...] | None

    @staticmethod
    def sample(rng: np.random.Generator) -> MugSpec:
        return MugSpec(
            radius=float(rng.uniform(0.034, 0.042)),
            height=float(rng.uniform(0.075, 0.095)),
            wall=0.005,
            handle_shape=str(rng.choice(["round", "square"])),
            handle_height=float(rng.uniform(0.05, 0.062)),
            handle_reach=float(rng.uniform(0.032, 0.04)),
            handle_thickness=float(rng.uniform(0.006, 0.008)),
            color=random_color(rng),
            stripe_color=random_color(rng) if rng.random() < 0.5 else None,
        )

    def handle_path(self) -> np.ndarray:
        """Centre line (N, 2) of the handle in the mug's (x, z) plane, x outward from the wall."""
        z0 = self.height / 2
        h, r = self.handle_height / 2, self.handle_reach
        if self.handle_shape == "round":
            a = np.linspace(-np.pi / 2, np.pi / 2, 9)
            return np.stack([self.radius + r * np.cos(a), z0 + h * np.sin(a)], axis=1)
        x0 = self.radius - 0.002
        return np.array(
            [[x0, z0 - h], [x0 + r, z0 - h], [x0 + r, z0 + h], [x0, z0 + h]], dtype=np.float64
        )


def build_mug(scene: sapien.Scene, spec: MugSpec, name: str = "mug") -> sapien.Entity:
    """Mug actor: origin at the centre of the bottom, z up, handle towards +x."""
    b = scene.create_actor_builder()
    phys = scene.create_physical_material(1.2, 1.2, 0.0)
    n = 16
    seg_half = spec.radius * np.tan(np.pi / n) + 0.0015
    hz = spec.height / 2
    for k in range(n):
        a = 2 * np.pi * k / n
        T = pose(
            rot_z(a),
            [
                np.cos(a) * (spec.radius - spec.wall / 2),
                np.sin(a) * (spec.radius - spec.wall / 2),
                hz,
            ],
        )
        half = [spec.wall / 2, seg_half, hz]
        b.add_box_collision(_spose(T), half, material=phys, density=500)
        color = spec.stripe_color if (spec.stripe_color and k % 2) else spec.color
        b.add_box_visual(_spose(T), half, _mat(color))
    bottom = pose(rot_y(np.pi / 2), [0, 0, spec.wall / 2])
    b.add_cylinder_collision(
        _spose(bottom), spec.radius - 0.001, spec.wall / 2, material=phys, density=500
    )
    b.add_cylinder_visual(_spose(bottom), spec.radius - 0.001, spec.wall / 2, _mat(spec.color))
    path = spec.handle_path()
    for p, q in zip(path[:-1], path[1:]):
        d = q - p
        length = float(np.linalg.norm(d))
        ang = np.arctan2(d[1], d[0])
        c = (p + q) / 2
        T = pose(rot_y(-ang), [c[0], 0, c[1]])
        b.add_capsule_collision(
            _spose(T), spec.handle_thickness / 2, length / 2, material=phys, density=500
        )
        b.add_capsule_visual(_spose(T), spec.handle_thickness / 2, length / 2, _mat(spec.color))
    b.set_name(name)
    return b.build(name=name)


# ------------------------------------------------------------------------- mug tree


@dataclass(frozen=True)
class MugTreeSpec:
    """A pole on a base plate with one branch (a peg the mug handle hangs on)."""

    pole_height: float
    pole_radius: float
    branch_height: float
    branch_length: float
    branch_radius: float
    branch_tilt: float  # rad upwards
    color: tuple[float, ...]

    @staticmethod
    def sample(rng: np.random.Generator) -> MugTreeSpec:
        return MugTreeSpec(
            pole_height=float(rng.uniform(0.27, 0.31)),
            pole_radius=float(rng.uniform(0.011, 0.015)),
            branch_height=float(rng.uniform(0.2, 0.23)),
            branch_length=float(rng.uniform(0.09, 0.11)),
            branch_radius=float(rng.uniform(0.005, 0.0065)),
            branch_tilt=float(rng.uniform(0.35, 0.5)),
            color=random_color(rng, sat=(0.2, 0.6), val=(0.35, 0.7)),
        )

    def branch_tip(self) -> np.ndarray:
        """Branch tip (3,) in the tree frame (branch towards +x)."""
        return np.array(
            [
                self.pole_radius + self.branch_length * np.cos(self.branch_tilt),
                0.0,
                self.branch_height + self.branch_length * np.sin(self.branch_tilt),
            ]
        )


def build_mug_tree(scene: sapien.Scene, spec: MugTreeSpec, name: str = "mug_tree") -> sapien.Entity:
    """Static tree: origin at the pole foot on the table, branch towards +x."""
    b = scene.create_actor_builder()
    phys = scene.create_physical_material(0.6, 0.6, 0.0)
    mat = _mat(spec.color)
    pole = pose(rot_y(-np.pi / 2), [0, 0, spec.pole_height / 2])
    b.add_cylinder_collision(_spose(pole), spec.pole_radius, spec.pole_height / 2, material=phys)
    b.add_cylinder_visual(_spose(pole), spec.pole_radius, spec.pole_height / 2, mat)
    base = pose(rot_y(-np.pi / 2), [0, 0, 0.006])
    b.add_cylinder_collision(_spose(base), 0.07, 0.006, material=phys)
    b.add_cylinder_visual(_spose(base), 0.07, 0.006, mat)
    start = np.array([spec.pole_radius * 0.5, 0, spec.branch_height])
    tip = spec.branch_tip()
    c = (start + tip) / 2
    half = float(np.linalg.norm(tip - start)) / 2
    T = pose(rot_y(-spec.branch_tilt), c)
    b.add_capsule_collision(_spose(T), spec.branch_radius, half, material=phys)
    b.add_capsule_visual(_spose(T), spec.branch_radius, half, mat)
    b.set_name(name)
    return b.build_static(name=name)
