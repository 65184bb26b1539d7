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
    def sample(rng: np.random.Generator, split: str = "train") -> PencilSpec:
        r = PENCIL_RANGES[split]
        return PencilSpec(
            length=float(rng.uniform(*r["length"])),
            radius=float(rng.uniform(*r["radius"])),
            tip_length=float(rng.uniform(*r["tip_length"])),
            color=random_color(rng),
            eraser=bool(rng.random() < 0.5),
        )


PENCIL_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "train": {"length": (0.13, 0.16), "radius": (0.0052, 0.0065), "tip_length": (0.015, 0.022)},
    "test": {"length": (0.165, 0.19), "radius": (0.004, 0.0048), "tip_length": (0.024, 0.032)},
}
"""Pencil parameter ranges (m) per split; the unseen (test) pencils are longer, thinner
and have longer tips than any training pencil (disjoint ranges)."""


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
        sapien.Pose([body_center, 0, 0]),
        spec.radius,
        body_half,
        _mat(spec.color),
        name="pencil_body",
    )
    # sharpened tip as stepped cones: wood then graphite
    steps = 4
    wood = (0.85, 0.7, 0.5, 1.0)
    for k in range(steps):
        seg = spec.tip_length / steps
        x = half - spec.tip_length + (k + 0.5) * seg
        r = spec.radius * (1 - (k + 0.5) / steps) + 0.0008
        color = (0.15, 0.15, 0.15, 1.0) if k == steps - 1 else wood
        b.add_cylinder_visual(sapien.Pose([x, 0, 0]), r, seg / 2, _mat(color), name="pencil_tip")
    b.add_cylinder_collision(
        sapien.Pose([half - spec.tip_length / 2, 0, 0]),
        spec.radius * 0.45,
        spec.tip_length / 2,
        material=phys,
        density=700,
    )
    if spec.eraser:
        b.add_cylinder_visual(
            sapien.Pose([-half + 0.006, 0, 0]),
            spec.radius * 1.02,
            0.006,
            _mat(spec.eraser_color),
            name="pencil_eraser",
        )
    b.set_name(name)
    return b.build(name=name)


# ----------------------------------------------------------------------- sharpener


@dataclass(frozen=True)
class SharpenerSpec:
    """A block with a square vertical hole through it (the pencil goes in the hole).

    The footprint is ``2 outer_half`` (x) by ``2 outer_half_y`` (y): square in the
    training split, oblong in the unseen split.
    """

    outer_half: float
    height: float
    hole_half: float
    color: tuple[float, ...]
    round_outer: bool
    outer_half_y: float = 0.0
    """0 means square (``outer_half``)."""

    @property
    def half_y(self) -> float:
        return self.outer_half_y or self.outer_half

    @staticmethod
    def sample(rng: np.random.Generator, split: str = "train") -> SharpenerSpec:
        r = SHARPENER_RANGES[split]
        outer = float(rng.uniform(*r["outer_half"]))
        return SharpenerSpec(
            outer_half=outer,
            height=float(rng.uniform(*r["height"])),
            hole_half=float(rng.uniform(*r["hole_half"])),
            color=random_color(rng),
            round_outer=bool(rng.random() < 0.5),
            outer_half_y=outer * float(rng.uniform(*r["aspect"])),
        )


SHARPENER_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "train": {
        "outer_half": (0.03, 0.036),
        "aspect": (1.0, 1.0),
        "height": (0.06, 0.07),
        "hole_half": (0.0135, 0.015),
    },
    "test": {
        "outer_half": (0.038, 0.044),
        "aspect": (1.3, 1.6),
        "height": (0.05, 0.058),
        "hole_half": (0.0125, 0.0133),
    },
}
"""Sharpener ranges (m) per split: unseen ones are lower, wider, oblong (footprint
aspect 1.3-1.6) with a smaller hole."""


SHARPENER_PARTS = ("sharpener_body", "sharpener_body", "sharpener_hole")
"""Part names of the wall, rim and funnel plate of each side (visual shape names)."""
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
    hole, height, c = spec.hole_half, spec.height, FUNNEL_M
    plate = 0.002
    normal = np.array([np.sqrt(0.5), 0.0, -np.sqrt(0.5)])  # into the wall
    for ang in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2):
        R = rot_z(ang)
        # extent along this side's outward normal, and along the side
        outer, lateral = (
            (spec.outer_half, spec.half_y)
            if ang in (0.0, np.pi)
            else (spec.half_y, spec.outer_half)
        )
        parts = [
            (
                R,
                [(hole + outer) / 2, 0, (height - c) / 2],
                [(outer - hole) / 2, lateral, (height - c) / 2],
            ),
            (
                R,
                [(hole + c + outer) / 2, 0, height - c / 2],
                [(outer - hole - c) / 2, lateral, c / 2],
            ),
            (
                R @ rot_y(np.pi / 4),
                np.array([hole + c / 2, 0, height - c / 2]) + plate * normal,
                [plate, hole + c, c * np.sqrt(0.5)],
            ),
        ]
        # the wall and rim are body (the hole's inner faces are labelled geometrically,
        # InsertPencil.refine_part_labels); the funnel plate is the hole's mouth
        for (R_part, centre, half), part in zip(parts, SHARPENER_PARTS):
            T = pose(R_part, R @ np.asarray(centre, dtype=np.float64))
            b.add_box_collision(_spose(T), half, material=phys)
            b.add_box_visual(_spose(T), half, mat, name=part)
        if spec.round_outer:  # a visual flourish: posts on the corners
            corner = R @ np.array([outer, lateral, height / 2])
            b.add_cylinder_visual(
                _spose(pose(rot_y(np.pi / 2), corner)),
                0.006,
                height / 2,
                mat,
                name="sharpener_body",
            )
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
    def sample(rng: np.random.Generator, split: str = "train") -> MugSpec:
        r = MUG_RANGES[split]
        return MugSpec(
            radius=float(rng.uniform(*r["radius"])),
            height=float(rng.uniform(*r["height"])),
            wall=0.005,
            handle_shape=str(rng.choice(MUG_HANDLE_SHAPES[split])),
            handle_height=float(rng.uniform(*r["handle_height"])),
            handle_reach=float(rng.uniform(*r["handle_reach"])),
            handle_thickness=float(rng.uniform(*r["handle_thickness"])),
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
        if self.handle_shape == "d":  # flat top and bottom, a pointed outer side
            return np.array(
                [[x0, z0 - h], [x0 + 0.6 * r, z0 - h], [x0 + r, z0], [x0 + 0.6 * r, z0 + h],
                 [x0, z0 + h]], dtype=np.float64,
            )  # fmt: skip
        return np.array(
            [[x0, z0 - h], [x0 + r, z0 - h], [x0 + r, z0 + h], [x0, z0 + h]], dtype=np.float64
        )


MUG_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "train": {
        "radius": (0.034, 0.04),
        "height": (0.075, 0.095),
        "handle_height": (0.05, 0.062),
        "handle_reach": (0.032, 0.04),
        "handle_thickness": (0.006, 0.008),
    },
    "test": {
        "radius": (0.041, 0.046),
        "height": (0.07, 0.09),
        "handle_height": (0.052, 0.06),
        "handle_reach": (0.034, 0.04),
        "handle_thickness": (0.0065, 0.0085),
    },
}
"""Mug ranges (m) per split: unseen mugs are wider than any training mug."""
MUG_HANDLE_SHAPES = {"train": ("round", "square"), "test": ("d",)}
"""Handle shapes per split: the unseen split has only the D-shaped handle."""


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
        b.add_box_visual(_spose(T), half, _mat(color), name="mug_body")
    bottom = pose(rot_y(np.pi / 2), [0, 0, spec.wall / 2])
    b.add_cylinder_collision(
        _spose(bottom), spec.radius - 0.001, spec.wall / 2, material=phys, density=500
    )
    b.add_cylinder_visual(
        _spose(bottom), spec.radius - 0.001, spec.wall / 2, _mat(spec.color), name="mug_body"
    )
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
        b.add_capsule_visual(
            _spose(T), spec.handle_thickness / 2, length / 2, _mat(spec.color), name="mug_handle"
        )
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
    def sample(rng: np.random.Generator, split: str = "train") -> MugTreeSpec:
        r = TREE_RANGES[split]
        return MugTreeSpec(
            pole_height=float(rng.uniform(*r["pole_height"])),
            pole_radius=float(rng.uniform(*r["pole_radius"])),
            branch_height=float(rng.uniform(*r["branch_height"])),
            branch_length=float(rng.uniform(*r["branch_length"])),
            branch_radius=float(rng.uniform(*r["branch_radius"])),
            branch_tilt=float(rng.uniform(*r["branch_tilt"])),
            color=random_color(rng, sat=(0.2, 0.6), val=(0.35, 0.7)),
        )

    def branch_segment(self) -> tuple[np.ndarray, np.ndarray]:
        """(start, tip) (3,) of the branch's axis in the tree frame."""
        return np.array([self.pole_radius * 0.5, 0.0, self.branch_height]), self.branch_tip()

    def branch_tip(self) -> np.ndarray:
        """Branch tip (3,) in the tree frame (branch towards +x)."""
        return np.array(
            [
                self.pole_radius + self.branch_length * np.cos(self.branch_tilt),
                0.0,
                self.branch_height + self.branch_length * np.sin(self.branch_tilt),
            ]
        )


TREE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "train": {
        "pole_height": (0.27, 0.31),
        "pole_radius": (0.011, 0.015),
        "branch_height": (0.2, 0.23),
        "branch_length": (0.09, 0.11),
        "branch_radius": (0.005, 0.0065),
        "branch_tilt": (0.35, 0.5),
    },
    "test": {
        "pole_height": (0.23, 0.26),
        "pole_radius": (0.011, 0.015),
        "branch_height": (0.17, 0.195),
        "branch_length": (0.09, 0.11),
        "branch_radius": (0.005, 0.0065),
        "branch_tilt": (0.25, 0.33),
    },
}
"""Mug tree ranges (m, rad) per split: unseen trees are shorter, with lower and flatter
branches."""


def build_mug_tree(scene: sapien.Scene, spec: MugTreeSpec, name: str = "mug_tree") -> sapien.Entity:
    """Static tree: origin at the pole foot on the table, branch towards +x."""
    b = scene.create_actor_builder()
    phys = scene.create_physical_material(0.6, 0.6, 0.0)
    mat = _mat(spec.color)
    pole = pose(rot_y(-np.pi / 2), [0, 0, spec.pole_height / 2])
    b.add_cylinder_collision(_spose(pole), spec.pole_radius, spec.pole_height / 2, material=phys)
    b.add_cylinder_visual(
        _spose(pole), spec.pole_radius, spec.pole_height / 2, mat, name="tree_pole"
    )
    base = pose(rot_y(-np.pi / 2), [0, 0, 0.006])
    b.add_cylinder_collision(_spose(base), 0.07, 0.006, material=phys)
    b.add_cylinder_visual(_spose(base), 0.07, 0.006, mat, name="tree_base")
    start, tip = spec.branch_segment()
    c = (start + tip) / 2
    half = float(np.linalg.norm(tip - start)) / 2
    T = pose(rot_y(-spec.branch_tilt), c)
    b.add_capsule_collision(_spose(T), spec.branch_radius, half, material=phys)
    b.add_capsule_visual(_spose(T), spec.branch_radius, half, mat, name="tree_branch")
    b.set_name(name)
    return b.build_static(name=name)
