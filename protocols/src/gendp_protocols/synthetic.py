"""Synthetic observations for tests, benchmarks, warm-up and fake hardware (numpy only).

- :func:`synthetic_observation`: textured RGBD views (smooth gradients, shapes, sensor
  noise) so that compression numbers mean something; zeros compress to nothing and would
  flatter every codec.
- :func:`table_observation`: a table plane in depth, the server's warm-up frame.
- :class:`SyntheticScene`: a tabletop whose geometry and colours are known exactly
  (coloured boxes and spheres on a grey table, the plane z = 0, ray-cast analytically from
  OpenCV cameras): ground truth for the fields tests, the benchmark and
  ``gendp-fields pictures --synthetic``.
- :func:`look_at`: the camera pose all of them use.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gendp_protocols.messages import ACTION_SPACES, CameraFrame, Observation, Proprio


def textured_image(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 RGB: a lit table-top-like scene with gradients, shapes and noise."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    y /= max(height - 1, 1)
    x /= max(width - 1, 1)
    base = rng.uniform(60, 180, size=3).astype(np.float32)
    tilt = rng.uniform(-60, 60, size=(2, 3)).astype(np.float32)
    img = base + x[..., None] * tilt[0] + y[..., None] * tilt[1]
    # wood-like grain on the "table"
    freq = rng.uniform(20, 60)
    img += (8 * np.sin(freq * (x + 0.1 * np.sin(7 * y))))[..., None]
    for _ in range(int(rng.integers(4, 9))):  # objects: discs and boxes with shading
        cy, cx = rng.uniform(0.1, 0.9, size=2)
        r = rng.uniform(0.04, 0.15)
        colour = rng.uniform(0, 255, size=3).astype(np.float32)
        if rng.random() < 0.5:
            d2 = ((x - cx) * width / height) ** 2 + (y - cy) ** 2
            mask = d2 < r**2
            shade = 1.0 - 0.5 * np.sqrt(d2 / r**2)
        else:
            mask = (np.abs(x - cx) < r) & (np.abs(y - cy) < r * 0.7)
            shade = 0.8 + 0.2 * (x - cx) / r
        img[mask] = colour * shade[mask, None]
    img += rng.normal(0, 3.0, size=img.shape).astype(np.float32)  # sensor noise
    return np.clip(img, 0, 255).astype(np.uint8)


def plausible_depth(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W) uint16 millimetres: a tilted table plane at 0.5-1.2 m, boxes on it,
    1 mm-scale noise and a few holes (0 = no measurement), like a RealSense D405/D435."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    y /= max(height - 1, 1)
    x /= max(width - 1, 1)
    depth = rng.uniform(600, 900) + 400 * (1 - y) + rng.uniform(-50, 50) * x
    for _ in range(int(rng.integers(3, 7))):
        cy, cx = rng.uniform(0.2, 0.8, size=2)
        r = rng.uniform(0.05, 0.12)
        mask = (np.abs(x - cx) < r) & (np.abs(y - cy) < r)
        depth[mask] -= rng.uniform(30, 150)
    depth += rng.normal(0, 1.5, size=depth.shape)
    holes = rng.random(depth.shape) < 0.02
    depth[holes] = 0
    return np.clip(depth, 0, 65535).astype(np.uint16)


def intrinsics(height: int, width: int, fov_y_deg: float = 58.0) -> np.ndarray:
    """(3, 3) float64 pinhole intrinsics with the principal point at the image centre."""
    fy = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2)
    return np.array([[fy, 0, (width - 1) / 2], [0, fy, (height - 1) / 2], [0, 0, 1.0]])


def look_at(
    eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """(4, 4) T_world_camera for an OpenCV camera (x right, y down, z forward) at ``eye``
    looking at ``target``, ``up`` the world's up (z)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def table_depth(
    K: np.ndarray, T_world_camera: np.ndarray, height: int, width: int, table_z: float
) -> np.ndarray:
    """(H, W) uint16 millimetres of a horizontal plane ``z = table_z`` seen by a pinhole
    camera; 0 (no measurement) where the ray misses it or it is farther than 5 m."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    ray_z = rays @ T_world_camera[2, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (table_z - T_world_camera[2, 3]) / ray_z  # depth along the optical axis
    return np.where((t > 0) & (t < 5), np.round(t * 1000), 0).astype(np.uint16)


def table_observation(
    camera_names: Sequence[str],
    height: int,
    width: int,
    seq: int = 0,
    robot_id: str = "synthetic",
    episode_id: str = "ep0",
    table_z: float = 0.05,
    arms: int = 2,
) -> Observation:
    """Cameras on a circle looking at the origin and a table top at ``table_z`` in depth
    (inside the usual workspace box, so every field stage has points), random colour;
    ALOHA proprio of ``arms`` arms at the zero pose with bases at the origin."""
    rng = np.random.default_rng(seq)
    now = time.time_ns()
    K = intrinsics(height, width)
    cams = []
    n = len(camera_names)
    for i, name in enumerate(camera_names):
        angle = 2 * np.pi * i / n + np.pi / 4
        T = look_at(np.array([0.6 * np.cos(angle), 0.6 * np.sin(angle), 0.5]), np.zeros(3))
        cams.append(
            CameraFrame(
                name=name,
                capture_time_ns=now,
                color=rng.integers(0, 255, (height, width, 3), dtype=np.uint8),
                depth=table_depth(K, T, height, width, table_z),
                K=K,
                T_world_camera=T,
            )
        )
    return Observation(
        robot_id=robot_id,
        episode_id=episode_id,
        seq=seq,
        capture_time_ns=now,
        cameras=cams,
        proprio=Proprio(
            joint_pos=np.zeros(ACTION_SPACES["joint_pos"] * arms),
            ee_pose=np.stack([np.eye(4)] * arms),
            gripper=np.ones(arms),
            T_world_base=np.stack([np.eye(4)] * arms),
        ),
    )


def synthetic_observation(
    n_cameras: int = 4,
    height: int = 480,
    width: int = 640,
    seq: int = 0,
    seed: int = 0,
    robot_id: str = "synthetic",
    episode_id: str = "ep0",
    joints: int = 14,
    capture_time_ns: int | None = None,
    demo_action: np.ndarray | None = None,
) -> Observation:
    """An Observation with ``n_cameras`` textured RGBD views around the workspace."""
    rng = np.random.default_rng(seed)
    t = time.time_ns() if capture_time_ns is None else capture_time_ns
    cams = []
    for i in range(n_cameras):
        angle = 2 * np.pi * i / max(n_cameras, 1) + np.pi / 4
        eye = np.array([0.8 * np.cos(angle), 0.8 * np.sin(angle), 0.6])
        cams.append(
            CameraFrame(
                name=f"camera_{i}",
                capture_time_ns=t,
                color=textured_image(height, width, rng),
                depth=plausible_depth(height, width, rng),
                K=intrinsics(height, width),
                T_world_camera=look_at(eye, np.zeros(3)),
            )
        )
    return Observation(
        robot_id=robot_id,
        episode_id=episode_id,
        seq=seq,
        capture_time_ns=t,
        cameras=cams,
        proprio=Proprio(
            joint_pos=rng.uniform(-1, 1, size=joints),
            gripper=rng.uniform(0, 1, size=2),
            ee_pose=np.stack([look_at(rng.uniform(-0.3, 0.3, 3), np.zeros(3))] * 2),
        ),
        demo_action=demo_action,
    )


# ---------------------------------------------------------------------- exact scene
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
