"""A picture of a task's instance splits: a grid of instances rendered from one camera.

``gendp-sim gallery --task insert_pencil --out sim_bridge/docs/insert_pencil_instances.png``
renders episode seeds 0..cols-1 of each split (instance i of the split, its initial
poses) with the robot at home. Rows of the training split carry a blue bar, rows of the
unseen split an orange one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gendp_sim.cameras import CameraSpec
from gendp_sim.env import SimEnv

GALLERY_CAMERAS = {
    "insert_pencil": CameraSpec("gallery", (0.1, 0.0, 0.3), (-0.09, 0.0, 0.05)),
    "hang_mug": CameraSpec("gallery", (0.3, 0.0, 0.42), (-0.08, 0.0, 0.12)),
}
"""Per task: in front of the robot, above the table, looking at the objects' region."""
SPLIT_BAR = {"train": (40, 110, 220), "test": (235, 140, 30)}


def instance_grid(
    task: str, rows_per_split: int = 2, cols: int = 6, width: int = 192, height: int = 144
) -> np.ndarray:
    """(rows * height, cols * width, 3) uint8: train rows first, then unseen rows."""
    env = SimEnv(task, width, height, cameras=[GALLERY_CAMERAS[task]])
    rows = []
    for split in ("train", "test"):
        for r in range(rows_per_split):
            tiles = []
            for c in range(cols):
                obs = env.reset(r * cols + c, split)
                tile = obs.cameras[0].color.copy()
                tile[:5] = SPLIT_BAR[split]
                tile[:, -1] = 255
                tiles.append(tile)
            rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def write_gallery(task: str, out: Path, **kwargs) -> Path:
    import imageio.v2 as imageio

    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(out, instance_grid(task, **kwargs))
    return out
