"""Part labels from the simulator: which named part every pixel of a camera shows.

Ground truth for training and evaluating descriptors (what a "pencil tip" is on an
instance never seen), never policy input: label images are not part of any
:class:`~gendp_protocols.Observation` and never travel to the server.

The label ids of a task are one table, :func:`part_table` (built from the task's
``parts``): ``0 background`` (nothing hit), ``1 table``, ``2 robot`` (every link of every
arm), then the task's parts in the order the task lists them. Objects name their parts
on their visual shapes (``objects.py`` gives every visual a part name); a part no shape
can carry (the sharpener's hole is the inside of the same wall boxes) is labelled
geometrically by :meth:`gendp_sim.tasks.base.Task.refine_part_labels`.

SAPIEN 3's ``Segmentation`` picture is uint32 (H, W, 4): [0] the render shape's
``per_scene_id``, [1] the entity's; 0 where nothing was hit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import sapien

COMMON_PARTS = ("background", "table", "robot")
"""Label ids 0, 1, 2 of every task."""
BACKGROUND, TABLE, ROBOT = 0, 1, 2


@dataclass(frozen=True)
class PartTable:
    """The label ids of one task: ``names[i]`` is label ``i``; ``objects`` groups the
    task's parts by object (``{"pencil": ("pencil_body", "pencil_tip", ...)}``)."""

    task: str
    names: tuple[str, ...]
    objects: dict[str, tuple[str, ...]]

    def __post_init__(self) -> None:
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"part names of {self.task}: duplicates in {self.names}")
        if len(self.names) > 255:
            raise ValueError(f"part names of {self.task}: {len(self.names)} do not fit uint8")

    def id(self, part: str) -> int:
        try:
            return self.names.index(part)
        except ValueError:
            raise KeyError(f"{self.task}: no part {part!r} (parts: {self.names})") from None

    def ids_of(self, name: str) -> tuple[int, ...]:
        """Label ids of a part name or of every part of an object name."""
        if name in self.objects:
            return tuple(self.id(p) for p in self.objects[name])
        return (self.id(name),)

    def to_dict(self) -> dict[str, object]:
        """JSON-able: ``{"names": [...], "objects": {...}}`` (ids are list positions)."""
        return {"names": list(self.names), "objects": {k: list(v) for k, v in self.objects.items()}}


def part_table(task: str | type) -> PartTable:
    """The label table of a task (a name from ``gendp_sim.tasks.TASKS`` or a Task class)."""
    if isinstance(task, str):
        from gendp_sim.tasks import TASKS

        if task not in TASKS:
            raise ValueError(f"task: unknown {task!r} (known: {', '.join(TASKS)})")
        task = TASKS[task]
    parts = tuple(p for group in task.parts.values() for p in group)
    return PartTable(task.name, COMMON_PARTS + parts, dict(task.parts))


def reference_pixels(
    table: PartTable,
    labels: list[np.ndarray],
    depths: list[np.ndarray],
    channels: dict[str, str],
    min_pixels: int = 4,
    per_camera: int = 1,
    inset_px: float = 2.0,
) -> dict[str, dict[int, list[tuple[float, float]]]]:
    """Where to pick each channel's reference descriptor, right by construction: per
    channel (name -> part or object of ``table``) and camera index, pixels of the part's
    mask among pixels with depth. ``per_camera=1``: the pixel deepest inside the mask
    (largest distance to its border). More: up to that many pixels spread evenly over the
    mask's interior (at least ``inset_px`` from its border where the part is that wide,
    else its deepest pixels), the deepest first; their mean descriptor is the part's
    average look, not one spot's. Cameras that see fewer than ``min_pixels`` of the part
    are skipped; a channel no camera sees raises ``ValueError``."""
    import cv2

    picks: dict[str, dict[int, list[tuple[float, float]]]] = {}
    for name, part in channels.items():
        ids = list(table.ids_of(part))
        for i, (lab, depth) in enumerate(zip(labels, depths)):
            mask = np.isin(lab, ids) & (np.asarray(depth) > 0)
            if mask.sum() < min_pixels:
                continue
            inner = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
            v, u = np.unravel_index(int(np.argmax(inner)), inner.shape)
            chosen = [(float(u), float(v))]
            if per_camera > 1:
                core = inner >= min(inset_px, float(inner.max()))
                ys, xs = np.nonzero(core)
                take = np.unique(np.linspace(0, len(xs) - 1, per_camera - 1).round().astype(int))
                chosen += [(float(xs[k]), float(ys[k])) for k in take if (xs[k], ys[k]) != (u, v)]
            picks.setdefault(name, {})[i] = chosen
        if name not in picks:
            raise ValueError(f"{table.task}: the reference part {part!r} is seen in no camera")
    return picks


REFERENCE_SEEDS = (0, 1, 2, 3)
"""Train seeds whose first frames references are picked on (the demo's rule)."""
REFERENCE_PIXELS_PER_CAMERA = 64
"""Label-picked pixels per part and camera (the part's interior, spread evenly): the
reference is the part's mean look over 4 instances x 4 cameras, not one pixel's. Measured
on hang_mug's committed demo backbone, unseen instances, its 15 mm points
(docs/separation-report/): the handle channel's AUC 0.945 with one pixel per camera of
seed 0, 0.972 with this rule (both uncalibrated; 0.971 with the mean over every handle
pixel of the train demonstrations)."""


def reference_views(
    task: str,
    width: int,
    height: int,
    channels: dict[str, str],
    seeds: tuple[int, ...] = REFERENCE_SEEDS,
    per_camera: int = REFERENCE_PIXELS_PER_CAMERA,
):
    """Render the first frame of each train-split ``seed`` of ``task`` and pick each
    channel's reference pixels in it (:func:`reference_pixels`). Returns ``(images, names,
    picks)``: (H, W, 3) uint8 colour images, their names (``seed{S}/{camera}``), and picks
    {channel: {image index: [(x, y), ...]}}, the input of ``make_references``. A channel
    no camera of any seed sees raises ``ValueError``."""
    from gendp_sim.env import SimEnv

    env = SimEnv(task, width, height)
    images: list[np.ndarray] = []
    names: list[str] = []
    picks: dict[str, dict[int, list[tuple[float, float]]]] = {}
    for seed in seeds:
        env.reset(seed=seed, split="train")
        obs, labels = env.observe_labelled()
        for name, part in channels.items():
            try:
                cams = reference_pixels(
                    env.part_table(), labels, [c.depth for c in obs.cameras], {name: part},
                    per_camera=per_camera,
                )[name]  # fmt: skip
            except ValueError:
                continue  # hidden in this scene; another seed may show it
            for i, uv in cams.items():
                picks.setdefault(name, {})[len(images) + i] = uv
        images += [c.color for c in obs.cameras]
        names += [f"seed{seed}/{c.name}" for c in obs.cameras]
    missing = [f"{n!r} ({p})" for n, p in channels.items() if n not in picks]
    if missing:
        raise ValueError(
            f"{task}: the reference part(s) {', '.join(missing)} are seen in no camera of "
            f"train seeds {list(seeds)}"
        )
    return images, names, picks


Refine = Callable[[np.ndarray, np.ndarray, np.ndarray], None]
"""``refine(labels (H, W) uint8, entity_ids (H, W) uint32, world (H, W, 3))``, in place."""


class PartLabeler:
    """Maps a camera's ``Segmentation`` picture to a uint8 part-label image (H, W).

    Built for one scene after its objects are placed (ids are per scene): every render
    shape whose name is a part of ``table`` gets that part; shapes without a part name
    take their entity's label (the ground is ``table``, robot links ``robot``); anything
    else is ``background``. ``refine`` then relabels pixels geometrically.
    """

    def __init__(
        self,
        scene: sapien.Scene,
        table: PartTable,
        ground: sapien.Entity | None = None,
        robot_entities: list[sapien.Entity] | None = None,
        refine: Refine | None = None,
    ) -> None:
        self.table = table
        self.refine = refine
        shape_ids: dict[int, int] = {}
        entity_ids: dict[int, int] = {}
        if ground is not None:
            entity_ids[ground.per_scene_id] = TABLE
        for e in robot_entities or []:
            entity_ids[e.per_scene_id] = ROBOT
        known = set(table.names[len(COMMON_PARTS) :])
        for entity in scene.entities:
            body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
            if body is None:
                continue
            for shape in body.render_shapes:
                if shape.name in known:
                    shape_ids[shape.per_scene_id] = table.id(shape.name)
        self._shape_lut = _lut(shape_ids)
        self._entity_lut = _lut(entity_ids)

    def label(self, segmentation: np.ndarray, world: np.ndarray | None = None) -> np.ndarray:
        """segmentation: (H, W, 4) uint32; world: (H, W, 3) float world points of the
        pixels (needed by ``refine``). Returns (H, W) uint8 label ids."""
        shape = segmentation[..., 0].astype(np.int64)
        entity = segmentation[..., 1].astype(np.int64)
        by_shape = self._shape_lut[np.minimum(shape, len(self._shape_lut) - 1)]
        by_entity = self._entity_lut[np.minimum(entity, len(self._entity_lut) - 1)]
        labels = np.where(by_shape > 0, by_shape, by_entity).astype(np.uint8)
        if self.refine is not None:
            if world is None:
                raise ValueError("PartLabeler.label: this task's refine needs world points")
            self.refine(labels, segmentation[..., 1], world)
        return labels


def _lut(mapping: dict[int, int]) -> np.ndarray:
    """Lookup array: lut[id] = label for mapped ids, 0 elsewhere (one spare slot at the
    end catches ids above the largest mapped one)."""
    lut = np.zeros(max(mapping, default=0) + 2, dtype=np.uint8)
    for k, v in mapping.items():
        lut[k] = v
    return lut


ORACLE_BACKGROUND = 128
"""Grey of an oracle image everywhere but the channels' parts (the rgb-centred origin)."""
ORACLE_COLORS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))
"""Colour of the oracle image on channel k's part: a primary, so that in the rgb-centred
backbone's space (``colour / 255 - 0.5``) channel k's pixels have cosine 1 with channel k's
reference and -1/3 (clamped to 0) with every other channel's and with the grey background."""


def oracle_lut(table: PartTable, channels: dict[str, str]) -> np.ndarray:
    """(256, 3) uint8 colour of every label id in an oracle image of ``channels``
    (``Task.reference_channels``: channel name -> part or object name)."""
    if len(channels) > len(ORACLE_COLORS):
        raise ValueError(f"oracle images: {len(channels)} channels, at most {len(ORACLE_COLORS)}")
    lut = np.full((256, 3), ORACLE_BACKGROUND, np.uint8)
    for color, part in zip(ORACLE_COLORS, channels.values()):
        lut[list(table.ids_of(part))] = color
    return lut


def oracle_image(labels: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """The privileged colour image of a part-label image: each reference channel's part
    in its primary colour, everything else grey (`oracle_lut`). Served in place of the
    camera's colour with the ``rgb`` backbone and references taken on such images, the
    semantic channels are the true part labels: the ablation's upper bound, never a
    policy input otherwise."""
    return lut[labels]
