"""A ChArUco board lying on the workcell's table, built from boxes, for ``calibrate``.

The board is the bridge's :class:`gendp_robot.calibration.BoardConfig` drawn cell by cell:
a white plate, and a thin black box for every run of black cells of OpenCV's own board
image (``generateImage`` at 8 cells per square: a 6-cell marker, 4x4 bits plus a 1-cell
border, centred in its square, needs ``marker_m = 0.75 * square_m``). No texture, so it
renders the same on any SAPIEN backend.

Board frame (OpenCV's): origin at the first chessboard corner, x along the squares, y
down the board image, z = x cross y into the table. Lying printed side up, board x is
world +x and board y is world -y.
"""

from __future__ import annotations

import numpy as np
from gendp_robot.calibration import BoardConfig

CELLS_PER_SQUARE = 8
PLATE_M = 0.001  # plate thickness; the print is on its top face
INK_M = 0.0004  # black boxes stand this much proud of the plate


def rehearsal_board() -> BoardConfig:
    """A 6 x 5 board of 6 cm squares (4.5 cm markers): large enough for 640x480 renders."""
    return BoardConfig(squares_x=6, squares_y=5, square_m=0.06, marker_m=0.045)


def board_image(cfg: BoardConfig) -> np.ndarray:
    """(rows, cols) bool, True = black, one entry per cell."""
    if abs(cfg.marker_m / cfg.square_m - 0.75) > 1e-9:
        raise ValueError("the rehearsal board needs marker_m = 0.75 * square_m (6 of 8 cells)")
    n = CELLS_PER_SQUARE
    img = cfg.board().generateImage(
        (cfg.squares_x * n, cfg.squares_y * n), marginSize=0, borderBits=1
    )
    return img < 128


def T_world_board_on_table(corner_xy: tuple[float, float]) -> np.ndarray:
    """The board's pose when its first corner (board origin) lies at ``corner_xy`` on the table
    (the print at the plate's top face)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [corner_xy[0], corner_xy[1], PLATE_M]
    return T


def build_board(scene, cfg: BoardConfig, T_world_board: np.ndarray):
    """Add the board as one static actor, visual only (a print lying on the table: the
    task's objects are neither pushed nor lifted by it); returns it."""
    import sapien

    cell = cfg.square_m / CELLS_PER_SQUARE
    black = sapien.render.RenderMaterial(base_color=[0.02, 0.02, 0.02, 1.0], roughness=0.9)
    white = sapien.render.RenderMaterial(base_color=[0.95, 0.95, 0.95, 1.0], roughness=0.9)
    img = board_image(cfg)
    rows, cols = img.shape
    # the first chessboard corner is the board's outer corner (no margin in the image)
    b = scene.create_actor_builder()
    w, h = cols * cell, rows * cell
    margin = cfg.square_m * 0.5
    # actor frame = board frame; board z points into the table, so "up" is -z
    b.add_box_visual(
        sapien.Pose([w / 2, h / 2, PLATE_M / 2]),
        half_size=[w / 2 + margin, h / 2 + margin, PLATE_M / 2],
        material=white,
    )
    for r in range(rows):
        c = 0
        while c < cols:
            if not img[r, c]:
                c += 1
                continue
            start = c
            while c < cols and img[r, c]:
                c += 1
            x0, x1 = start * cell, c * cell
            b.add_box_visual(
                sapien.Pose([(x0 + x1) / 2, (r + 0.5) * cell, -INK_M / 2]),
                half_size=[(x1 - x0) / 2, cell / 2, INK_M / 2],
                material=black,
            )
    actor = b.build_static(name="charuco_board")
    actor.set_pose(sapien.Pose(np.asarray(T_world_board, dtype=np.float32)))
    return actor
