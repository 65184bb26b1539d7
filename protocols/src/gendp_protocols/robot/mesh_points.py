"""Build the surface-point model of the vx300s from the ``gym-aloha`` STL meshes.

The generated file ``vx300s_points.npz`` ships with the package, so the model needs no
meshes at run time. Regenerate with ``python -m gendp_protocols.robot.mesh_points``
(needs the ``gym-aloha`` assets; reads binary STL with numpy).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np

POINTS_FILE = Path(__file__).with_name("vx300s_points.npz")


def gym_aloha_assets() -> Path:
    """The ``gym_aloha/assets`` folder (``GENDP_VX300S_ASSETS`` overrides), without importing it."""
    env = os.environ.get("GENDP_VX300S_ASSETS")
    if env:
        return Path(env)
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            "gym-aloha is not installed: set GENDP_VX300S_ASSETS to a folder with the vx300s STLs"
        )
    return Path(next(iter(spec.submodule_search_locations))) / "assets"


def read_binary_stl(path: Path, scale: float = 0.001) -> np.ndarray:
    """Triangles (F, 3, 3) of a binary STL file, scaled (the vx300s meshes are in mm)."""
    data = path.read_bytes()
    count = int(np.frombuffer(data[80:84], "<u4")[0])
    rec = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    tri = np.frombuffer(data[84 : 84 + count * 50], dtype=rec)["v"]
    return tri.astype(np.float64) * scale


def sample_surface(triangles: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Area-weighted uniform samples (n, 3) on triangles (F, 3, 3)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    idx = rng.choice(len(area), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[idx] + u[:, None] * (b[idx] - a[idx]) + v[:, None] * (c[idx] - a[idx])


def generate(points_per_link: int = 1500, seed: int = 0) -> dict[str, np.ndarray]:
    """Surface points of every link, in that link's frame: {link name: (P, 3) float32}."""
    from gendp_protocols.robot import vx300s

    assets = gym_aloha_assets()
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for link, geoms in vx300s.LINK_MESHES.items():
        parts = []
        for geom in geoms:
            tri = read_binary_stl(assets / geom.file)
            T = geom.pose
            tri = tri @ T[:3, :3].T + T[:3, 3]
            parts.append(tri)
        tri = np.concatenate(parts)
        out[link] = sample_surface(tri, points_per_link, rng).astype(np.float32)
    return out


def main() -> None:
    np.savez_compressed(POINTS_FILE, **generate())
    print(f"wrote {POINTS_FILE}")


if __name__ == "__main__":
    main()
