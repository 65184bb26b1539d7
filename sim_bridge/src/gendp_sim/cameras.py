"""Table-top RGBD cameras published exactly like the RealSense path.

Colour (H, W, 3) uint8 RGB; depth (H, W) uint16 millimetres along the optical axis
(0 = no return); ``K`` the OpenCV intrinsics; ``T_world_camera`` camera-to-world in the
OpenCV axes (x right, y down, z forward). SAPIEN's "Position" texture is in the OpenGL
camera frame (x right, y up, z back), so depth = -z and the OpenCV pose is the model
matrix with its y and z axes flipped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import sapien
from gendp_protocols import CameraFrame

from gendp_sim.labels import PartLabeler

FOVY_RAD = 0.9
NEAR_M = 0.05
FAR_M = 4.0
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
MAX_DEPTH_MM = 65535


@dataclass(frozen=True)
class CameraSpec:
    """A camera looking from ``eye`` (3,) at ``target`` (3,) (world, metres)."""

    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]


def default_rig(center: tuple[float, float, float] = (-0.08, 0.0, 0.1)) -> list[CameraSpec]:
    """4 cameras around the workspace, 0.55 m out and 0.45 m high, looking at its centre:
    two facing the robot (azimuth +-40 deg from +x) and two from its sides (+-110 deg)."""
    cx, cy, cz = center
    r, h = 0.55, 0.45
    specs = []
    for i, az in enumerate((40.0, -40.0, 110.0, -110.0)):
        a = np.deg2rad(az)
        specs.append(
            CameraSpec(
                f"camera_{i}",
                (cx + r * float(np.cos(a)), cy + r * float(np.sin(a)), h),
                (cx, cy, cz),
            )
        )
    return specs


def camera_specs(count: int | None = None, names: list[str] | None = None) -> list[CameraSpec]:
    """The cameras of :func:`default_rig` a run uses: its first ``count`` when given, else
    the ones named in ``names`` (a server's ``ServerInfo.cameras``, in that order), else
    all of them. An unknown name or a count outside 1..4 is refused."""
    rig = default_rig()
    if count is not None:
        if not 1 <= count <= len(rig):
            raise ValueError(f"cameras: {count} is not in 1..{len(rig)}")
        return rig[:count]
    if names:
        by_name = {c.name: c for c in rig}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise ValueError(f"cameras {unknown} are not in the sim's rig {sorted(by_name)}")
        return [by_name[n] for n in names]
    return rig


def look_at(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0, 0, 1.0])
) -> np.ndarray:
    """SAPIEN camera entity pose (4, 4): x forward, y left, z up."""
    fwd = np.asarray(target, float) - np.asarray(eye, float)
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)
    left /= np.linalg.norm(left)
    up2 = np.cross(fwd, left)
    T = np.eye(4)
    T[:3, :3] = np.stack([fwd, left, up2], axis=1)
    T[:3, 3] = eye
    return T


class CameraRig:
    """The cameras of a scene and their capture into :class:`CameraFrame` messages."""

    def __init__(self, scene: sapien.Scene, specs: list[CameraSpec], width: int, height: int):
        self.scene = scene
        self.specs = specs
        self.width, self.height = width, height
        self.cameras: list[sapien.render.RenderCameraComponent] = []
        for spec in specs:
            cam = scene.add_camera(spec.name, width, height, FOVY_RAD, NEAR_M, FAR_M)
            cam.entity.set_pose(sapien.Pose(look_at(np.array(spec.eye), np.array(spec.target))))
            self.cameras.append(cam)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.specs]

    def capture(self, capture_time_ns: int | None = None) -> list[CameraFrame]:
        """Render every camera (one ``update_render``) and return the frames."""
        return self._capture(capture_time_ns, None)[0]

    def capture_labelled(
        self, labeler: PartLabeler, capture_time_ns: int | None = None
    ) -> tuple[list[CameraFrame], list[np.ndarray]]:
        """:meth:`capture` plus each camera's part-label image (H, W) uint8 of the same
        render (ids: ``labeler.table``). The labels are ground truth for training and
        evaluation only: they are not part of the frames."""
        frames, labels = self._capture(capture_time_ns, labeler)
        return frames, labels

    def _capture(
        self, capture_time_ns: int | None, labeler: PartLabeler | None
    ) -> tuple[list[CameraFrame], list[np.ndarray]]:
        self.scene.update_render()
        t = time.time_ns() if capture_time_ns is None else capture_time_ns
        frames, labels = [], []
        for spec, cam in zip(self.specs, self.cameras):
            cam.take_picture()
            rgba = cam.get_picture("Color")
            color = np.clip(rgba[..., :3] * 255.0 + 0.5, 0, 255).astype(np.uint8)
            pos = cam.get_picture("Position")
            depth_m = np.where(pos[..., 3] < 1.0, -pos[..., 2], 0.0)
            depth = np.clip(np.round(depth_m * 1000.0), 0, MAX_DEPTH_MM).astype(np.uint16)
            M = cam.get_model_matrix().astype(np.float64)
            T_world_camera = M @ OPENGL_TO_OPENCV
            frames.append(
                CameraFrame(
                    name=spec.name,
                    capture_time_ns=t,
                    color=np.ascontiguousarray(color),
                    depth=depth,
                    K=cam.get_intrinsic_matrix().astype(np.float64),
                    T_world_camera=T_world_camera,
                )
            )
            if labeler is not None:
                world = pos[..., :3].astype(np.float64) @ M[:3, :3].T + M[:3, 3]
                labels.append(labeler.label(cam.get_picture("Segmentation"), world))
        return frames, labels
