"""Pictures of semantic fields: PNG grids (channel x viewpoint) and PLY point clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gendp_server.fields.pipeline import FieldsOutput

VIEWPOINTS: tuple[tuple[float, float], ...] = ((35.0, -60.0), (35.0, 30.0), (80.0, -90.0))
"""(elevation, azimuth) in degrees of the rendered views."""


def channel_colors(values: np.ndarray, cmap: str = "viridis") -> np.ndarray:
    """(K,) values in [0, 1] -> (K, 3) uint8 colours."""
    import matplotlib

    rgba = matplotlib.colormaps[cmap](np.clip(values, 0.0, 1.0))
    return (rgba[:, :3] * 255).round().astype(np.uint8)


def panels(out: FieldsOutput) -> dict[str, np.ndarray]:
    """What to draw: ``rgb`` (if fused colours exist) then one (K, 3) uint8 colouring per channel."""
    p: dict[str, np.ndarray] = {}
    if out.colors is not None:
        p["rgb"] = out.colors
    for m, name in enumerate(out.channels):
        p[name] = channel_colors(out.semantic[:, m])
    return p


def render_png(
    out: FieldsOutput,
    path: str | Path,
    viewpoints: tuple[tuple[float, float], ...] = VIEWPOINTS,
    title: str = "",
) -> Path:
    """A grid of 3D scatter plots: one row per panel, one column per viewpoint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = panels(out)
    if not rows:
        raise ValueError("nothing to draw: no references and no fused colours")
    pts = out.points
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, float((hi - lo).max()) / 2 + 1e-3
    fig = plt.figure(figsize=(3.6 * len(viewpoints), 3.4 * len(rows)))
    for r, (name, colors) in enumerate(rows.items()):
        for c, (elev, azim) in enumerate(viewpoints):
            ax = fig.add_subplot(
                len(rows), len(viewpoints), r * len(viewpoints) + c + 1, projection="3d"
            )
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=colors / 255.0, s=2, linewidths=0)
            ax.view_init(elev=elev, azim=azim)
            for setter, k in ((ax.set_xlim, 0), (ax.set_ylim, 1), (ax.set_zlim, 2)):
                setter(centre[k] - half, centre[k] + half)
            ax.set_box_aspect((1, 1, 1))
            ax.tick_params(labelsize=5)
            if c == 0:
                ax.set_title(name, fontsize=10, loc="left")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def export_ply(out: FieldsOutput, out_dir: str | Path, stem: str = "fields") -> list[Path]:
    """One PLY per panel (``{stem}_{panel}.ply``), points coloured like the PNG."""
    import open3d as o3d

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, colors in panels(out).items():
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(out.points.astype(np.float64)))
        pc.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
        safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)
        path = out_dir / f"{stem}_{safe}.ply"
        if not o3d.io.write_point_cloud(str(path), pc):
            raise OSError(f"open3d could not write {path}")
        paths.append(path)
    return paths
