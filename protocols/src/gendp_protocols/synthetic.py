"""Realistic synthetic observations for tests, benchmarks and fake hardware (numpy only).

Images are textured (smooth gradients, shapes, sensor noise) so that compression
numbers mean something; zeros compress to nothing and would flatter every codec.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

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
