"""A synthetic tabletop whose geometry and colours are known exactly.

Coloured boxes and spheres on a grey table (the plane z = 0), ray-cast analytically in
numpy from several OpenCV cameras looking at the workspace. Used by the tests (ground
truth for fusion and geometry), the benchmark and ``gendp-fields pictures --synthetic``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from gendp_protocols.messages import CameraFrame, Observation, Proprio

TABLE_ID = 0
TABLE_COLOR = (128, 128, 128)


@dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    color: tuple[int, int, int]
    name: str = "box"


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    color: tuple[int, int, int]
    name: str = "sphere"


Shape = Box | Sphere


def default_objects() -> list[Shape]:
    """Red box, green sphere, blue box, and a tall white-ish box that occludes part of the red one."""
    return [
        Box((0.10, 0.00, 0.05), (0.04, 0.04, 0.05), (220, 30, 30), "red_box"),
        Sphere((-0.12, 0.10, 0.05), 0.05, (30, 200, 40), "green_sphere"),
        Box((0.00, 0.28, 0.03), (0.05, 0.03, 0.03), (30, 40, 210), "blue_box"),
        Box((0.10, -0.12, 0.08), (0.02, 0.02, 0.08), (200, 190, 40), "yellow_post"),
    ]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) T_world_camera of an OpenCV camera at ``eye`` looking at ``target``."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def default_cameras(
    height: int = 480, width: int = 640, n: int = 4
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """n cameras around the table: (name, K (3, 3), T_world_camera (4, 4))."""
    f = 0.72 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)
    target = np.array([0.0, 0.08, 0.04])
    cams = []
    for i in range(n):
        a = np.deg2rad(-60 + 360.0 * i / n)
        eye = np.array([0.75 * np.cos(a), 0.08 + 0.75 * np.sin(a), 0.55])
        cams.append((f"cam{i}", K.copy(), look_at(eye, target)))
    return cams


@dataclass
class SyntheticScene:
    objects: list[Shape] = field(default_factory=default_objects)

    @property
    def colors(self) -> np.ndarray:
        """(1 + n_objects, 3) uint8: the table's colour, then each object's."""
        return np.array([TABLE_COLOR] + [o.color for o in self.objects], dtype=np.uint8)

    def raycast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit along rays ``origins + t * dirs``: (t (N,), surface id (N,)); inf / -1 on a miss.

        Surface id 0 is the table, i + 1 the i-th object.
        """
        N = len(dirs)
        best_t = np.full(N, np.inf)
        best_id = np.full(N, -1, dtype=np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origins[:, 2] / dirs[:, 2]
        hit = np.isfinite(t) & (t > 1e-9)
        best_t = np.where(hit, t, best_t)
        best_id = np.where(hit, TABLE_ID, best_id)
        for i, obj in enumerate(self.objects):
            t = (
                _ray_box(origins, dirs, obj)
                if isinstance(obj, Box)
                else _ray_sphere(origins, dirs, obj)
            )
            closer = t < best_t
            best_t = np.where(closer, t, best_t)
            best_id = np.where(closer, i + 1, best_id)
        return best_t, best_id

    def surface_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) from each point to the nearest surface and that surface's id (N,)."""
        d_all = [np.abs(points[:, 2])]
        for obj in self.objects:
            if isinstance(obj, Box):
                q = np.abs(points - np.array(obj.center)) - np.array(obj.half_size)
                outside = np.linalg.norm(np.maximum(q, 0), axis=1)
                inside = np.minimum(q.max(axis=1), 0)
                d_all.append(np.abs(outside + inside))
            else:
                d_all.append(
                    np.abs(np.linalg.norm(points - np.array(obj.center), axis=1) - obj.radius)
                )
        d = np.stack(d_all, axis=1)
        return d.min(axis=1), d.argmin(axis=1)

    def render(
        self, K: np.ndarray, T_world_camera: np.ndarray, height: int, width: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """color (H, W, 3) uint8, depth (H, W) float32 metres (0 = miss), surface id (H, W)."""
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        rays_cam = np.stack(
            [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1
        ).reshape(-1, 3)
        R, c = T_world_camera[:3, :3], T_world_camera[:3, 3]
        dirs = rays_cam @ R.T
        t, sid = self.raycast(np.broadcast_to(c, dirs.shape), dirs)
        depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32)  # z = t for z = 1 rays
        color = np.where((sid >= 0)[:, None], self.colors[np.maximum(sid, 0)], 0).astype(np.uint8)
        return (
            color.reshape(height, width, 3),
            depth.reshape(height, width),
            sid.reshape(height, width),
        )

    def observation(
        self,
        height: int = 480,
        width: int = 640,
        n_cameras: int = 4,
        depth_unit: str = "mm",
        seq: int = 0,
        proprio: Proprio | None = None,
    ) -> Observation:
        """An Observation of this scene (depth uint16 mm, or float32 m with ``depth_unit='m'``)."""
        frames = []
        for name, K, T in default_cameras(height, width, n_cameras):
            color, depth, _ = self.render(K, T, height, width)
            if depth_unit == "mm":
                d = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
            else:
                d = depth
            frames.append(
                CameraFrame(
                    name=name,
                    capture_time_ns=1_000 + seq,
                    color=color,
                    depth=d,
                    K=K,
                    T_world_camera=T,
                )
            )
        return Observation(
            robot_id="synthetic",
            episode_id="synthetic",
            seq=seq,
            capture_time_ns=1_000 + seq,
            cameras=frames,
            proprio=proprio if proprio is not None else Proprio(joint_pos=np.zeros(14)),
        )


def _ray_box(origins: np.ndarray, dirs: np.ndarray, box: Box) -> np.ndarray:
    lo = np.array(box.center) - np.array(box.half_size)
    hi = np.array(box.center) + np.array(box.half_size)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t1 = (lo - origins) * inv
        t2 = (hi - origins) * inv
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmax > 1e-9)
    t = np.where(tmin > 1e-9, tmin, tmax)
    return np.where(hit, t, np.inf)


def _ray_sphere(origins: np.ndarray, dirs: np.ndarray, s: Sphere) -> np.ndarray:
    oc = origins - np.array(s.center)
    a = (dirs * dirs).sum(1)
    b = 2 * (oc * dirs).sum(1)
    c = (oc * oc).sum(1) - s.radius**2
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    t0 = (-b - sq) / (2 * a)
    t1 = (-b + sq) / (2 * a)
    t = np.where(t0 > 1e-9, t0, t1)
    return np.where((disc >= 0) & (t > 1e-9), t, np.inf)
