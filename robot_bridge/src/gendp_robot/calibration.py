"""ChArUco extrinsics of every camera and the arm bases in the world frame.

World frame = the board frame (origin at the board's first chessboard corner, x along the
squares, z out of the board) moved by ``T_world_board`` (identity unless the board is
placed at a known pose). Camera poses come from the detected ChArUco corners (OpenCV 5
``CharucoDetector`` + ``solvePnP``); an arm base comes either from the configuration
(a measured pose) or from touched points: the gripper centre placed on known board
points, its forward kinematics in the base frame, and a rigid fit (Kabsch).

The result is one YAML file (:class:`Calibration`) the bridge loads.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

_DICTS = {
    "4X4_50": cv2.aruco.DICT_4X4_50,
    "4X4_100": cv2.aruco.DICT_4X4_100,
    "5X5_100": cv2.aruco.DICT_5X5_100,
    "6X6_250": cv2.aruco.DICT_6X6_250,
}


class BoardConfig(BaseModel):
    """The printed board: squares (x, y), square and marker side in metres, aruco dictionary."""

    model_config = ConfigDict(extra="forbid")
    squares_x: int = Field(6, ge=3)
    squares_y: int = Field(5, ge=3)
    square_m: float = Field(0.04, gt=0)
    marker_m: float = Field(0.03, gt=0)
    dictionary: str = "4X4_50"

    @field_validator("dictionary")
    @classmethod
    def _dict(cls, v: str) -> str:
        if v not in _DICTS:
            raise ValueError(f"unknown aruco dictionary {v!r} (known: {', '.join(_DICTS)})")
        return v

    def board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(_DICTS[self.dictionary])
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, d
        )


class CameraExtrinsics(BaseModel):
    model_config = ConfigDict(extra="forbid")
    serial: str
    K: list[list[float]]
    dist: list[float]
    T_world_camera: list[list[float]]
    reprojection_rms_px: float
    corners: int


class Calibration(BaseModel):
    """What the bridge loads: camera poses (by camera name) and arm bases (by arm name)."""

    model_config = ConfigDict(extra="forbid")
    created: str = ""
    board: BoardConfig = BoardConfig()
    T_world_board: list[list[float]] = Field(default_factory=lambda: np.eye(4).tolist())
    cameras: dict[str, CameraExtrinsics] = Field(default_factory=dict)
    arm_bases: dict[str, list[list[float]]] = Field(default_factory=dict)

    def camera_poses(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v.T_world_camera, dtype=np.float64) for k, v in self.cameras.items()}

    def T_world_base(self, arm_names: list[str]) -> np.ndarray:
        """(A, 4, 4) in the given order; raises naming the arm that is not calibrated."""
        missing = [a for a in arm_names if a not in self.arm_bases]
        if missing:
            raise KeyError(f"calibration: no arm_bases entry for arms {missing}")
        return np.stack([np.asarray(self.arm_bases[a], dtype=np.float64) for a in arm_names])

    def save(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False))

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        return cls.model_validate(yaml.safe_load(Path(path).read_text()))


def default_arm_bases(arm_names: list[str], separation_m: float = 0.8) -> dict[str, np.ndarray]:
    """ALOHA-like placement for uncalibrated use: arms facing each other along world y."""
    out = {}
    for i, name in enumerate(arm_names):
        T = np.eye(4)
        if len(arm_names) == 2:
            sign = -1.0 if i == 0 else 1.0
            T[1, 3] = sign * separation_m / 2
            yaw = np.pi / 2 if i == 0 else -np.pi / 2
            T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        out[name] = T
    return out


@dataclass
class BoardDetection:
    """corners: (N, 2) px; ids: (N,); object_points (N, 3) board frame; image with drawings."""

    corners: np.ndarray
    ids: np.ndarray
    object_points: np.ndarray
    marker_count: int


def detect_board(image_rgb: np.ndarray, board: cv2.aruco.CharucoBoard) -> BoardDetection | None:
    """ChArUco corners in an RGB image (None if fewer than 6 corners)."""
    gray = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)
    params = cv2.aruco.CharucoParameters()
    detector = cv2.aruco.CharucoDetector(board, params)
    ch_corners, ch_ids, marker_corners, _ = detector.detectBoard(gray)
    if ch_ids is None or len(ch_ids) < 6:
        return None
    ids = ch_ids.reshape(-1)
    corners = ch_corners.reshape(-1, 2).astype(np.float64)
    obj = board.getChessboardCorners()[ids].astype(np.float64)
    return BoardDetection(corners, ids, obj, 0 if marker_corners is None else len(marker_corners))


def estimate_camera_pose(
    det: BoardDetection, K: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, float]:
    """T_board_camera (4, 4) and the RMS reprojection error (px) from one detection."""
    ok, rvec, tvec = cv2.solvePnP(det.object_points, det.corners, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise RuntimeError("solvePnP failed on the detected ChArUco corners")
    rvec, tvec = cv2.solvePnPRefineLM(det.object_points, det.corners, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(det.object_points, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - det.corners) ** 2, axis=1))))
    T_camera_board = np.eye(4)
    T_camera_board[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_camera_board[:3, 3] = tvec.reshape(3)
    return np.linalg.inv(T_camera_board), rms


def draw_detection(
    image_rgb: np.ndarray,
    det: BoardDetection,
    K: np.ndarray,
    dist: np.ndarray,
    T_board_camera: np.ndarray,
    axis_m: float,
    label: str = "",
) -> np.ndarray:
    """RGB image with the detected corners, the board axes and ``label`` drawn."""
    bgr = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
    cv2.aruco.drawDetectedCornersCharuco(
        bgr, det.corners.reshape(-1, 1, 2).astype(np.float32), det.ids.reshape(-1, 1)
    )
    T_cb = np.linalg.inv(T_board_camera)
    rvec = cv2.Rodrigues(T_cb[:3, :3])[0]
    cv2.drawFrameAxes(bgr, K, dist, rvec, T_cb[:3, 3], axis_m)
    if label:
        cv2.putText(
            bgr, label, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2, cv2.LINE_AA
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def fit_rigid(points_a: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """T_b_a (4, 4) minimizing |T p_a - p_b| over (N, 3) point pairs (Kabsch, N >= 3)."""
    a, b = np.asarray(points_a, float), np.asarray(points_b, float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[0] < 3:
        raise ValueError(f"need (N>=3, 3) point pairs, got {a.shape} and {b.shape}")
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def base_from_touch_points(ee_in_base: np.ndarray, points_in_world: np.ndarray) -> np.ndarray:
    """T_world_base (4, 4) from gripper centres (N, 3) in the base frame touching known points."""
    return fit_rigid(ee_in_base, points_in_world)


def render_board_view(
    board_cfg: BoardConfig,
    K: np.ndarray,
    T_board_camera: np.ndarray,
    size: tuple[int, int] = (480, 640),
    px_per_square: int = 120,
    supersample: int = 4,
) -> np.ndarray:
    """A synthetic (H, W, 3) uint8 RGB image of the board seen from ``T_board_camera``.

    The board image (``generateImage``) is warped onto the image plane by the homography
    ``K [r1 r2 t] S``, ``S`` mapping board-image pixels to board metres.
    """
    board = board_cfg.board()
    bw, bh = board_cfg.squares_x * px_per_square, board_cfg.squares_y * px_per_square
    margin = px_per_square // 2
    img = board.generateImage((bw + 2 * margin, bh + 2 * margin), marginSize=margin, borderBits=1)
    # Board-image pixel centre (u, v) -> board metres. generateImage puts the first corner
    # on the edge between pixels margin-1 and margin (pixel-centre coordinate margin - 0.5);
    # OpenCV's board frame has y pointing down the image.
    s = board_cfg.square_m / px_per_square
    o = -(margin - 0.5) * s
    S = np.array([[s, 0, o], [0, s, o], [0, 0, 1]])
    # Render at ``supersample`` x the resolution and area-average down (anti-aliasing, like
    # a real sensor integrating over each pixel). Pixel centres: x_f = f * x + (f - 1) / 2.
    f = supersample
    Kf = np.array(K, dtype=np.float64) * [[f], [f], [1]]
    Kf[0, 2] += (f - 1) / 2
    Kf[1, 2] += (f - 1) / 2
    T_cb = np.linalg.inv(T_board_camera)
    H = Kf @ np.column_stack([T_cb[:3, 0], T_cb[:3, 1], T_cb[:3, 3]]) @ S
    h, w = size
    big = cv2.warpPerspective(
        img,
        H,
        (w * f, h * f),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=180,
    )
    warped = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    return np.repeat(warped[..., None], 3, axis=2)


def look_at(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, -1.0])
) -> np.ndarray:
    """T_board_camera (4, 4) for an OpenCV camera at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return T


def timestamp() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")
