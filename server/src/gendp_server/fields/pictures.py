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


CHANNEL_CMAP = "viridis"
"""Every channel on one fixed scale: 0 (no similarity) to 1 (the reference's own)."""


def render_png(
    out: FieldsOutput,
    path: str | Path,
    viewpoints: tuple[tuple[float, float], ...] = VIEWPOINTS,
    title: str = "",
) -> Path:
    """A grid of 3D scatter plots: one row per panel, one column per viewpoint. Channel
    rows share the fixed 0-1 scale of the colour bar beside them; the gripper model
    points (after the scene points) are drawn as red-edged crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = panels(out)
    if not rows:
        raise ValueError("nothing to draw: no references and no fused colours")
    pts = out.points
    n_scene = int(out.n_scene_points)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, float((hi - lo).max()) / 2 + 1e-3
    fig = plt.figure(figsize=(3.6 * len(viewpoints) + 0.8, 3.4 * len(rows)))
    grid = fig.add_gridspec(
        len(rows), len(viewpoints) + 1, width_ratios=[1] * len(viewpoints) + [0.06]
    )
    norm = matplotlib.colors.Normalize(0.0, 1.0)
    for r, (name, colors) in enumerate(rows.items()):
        for c, (elev, azim) in enumerate(viewpoints):
            ax = fig.add_subplot(grid[r, c], projection="3d")
            scene, grip = pts[:n_scene], pts[n_scene:]
            ax.scatter(*scene.T, c=colors[:n_scene] / 255.0, s=2, linewidths=0)
            if len(grip):
                ax.scatter(*grip.T, c=colors[n_scene:] / 255.0, s=16, marker="X",
                           edgecolors="red", linewidths=0.3)  # fmt: skip
            ax.view_init(elev=elev, azim=azim)
            for setter, k in ((ax.set_xlim, 0), (ax.set_ylim, 1), (ax.set_zlim, 2)):
                setter(centre[k] - half, centre[k] + half)
            ax.set_box_aspect((1, 1, 1))
            ax.tick_params(labelsize=5)
            if c == 0:
                ax.set_title(name, fontsize=10, loc="left")
        if name != "rgb":
            cax = fig.add_subplot(grid[r, -1])
            fig.colorbar(
                matplotlib.cm.ScalarMappable(norm=norm, cmap=CHANNEL_CMAP), cax=cax
            ).set_label(f"{name} (0-1)", fontsize=7)
            cax.tick_params(labelsize=6)
    fig.suptitle((title + "  " if title else "") + "(red-edged crosses: gripper model points)",
                 fontsize=9)  # fmt: skip
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def render_overlay(
    images: np.ndarray,
    maps: np.ndarray,
    channels: list[str],
    path: str | Path,
    image_names: list[str] | None = None,
    title: str = "",
    alpha: float = 0.6,
) -> Path:
    """Each channel over each camera image: ``images`` (V, H, W, 3) uint8, ``maps``
    (V, H, W, M) per-pixel similarity of the backbone's descriptor to each reference
    (the 2-D counterpart of the fields), on the fixed 0-1 scale of the colour bar. One
    row per camera: the image, then one overlay per channel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    V, M = len(images), len(channels)
    fig, axes = plt.subplots(V, M + 1, figsize=(3.0 * (M + 1) + 0.6, 2.4 * V), squeeze=False)
    mappable = None
    for v in range(V):
        axes[v, 0].imshow(images[v])
        axes[v, 0].set_ylabel((image_names or [f"camera {i}" for i in range(V)])[v], fontsize=8)
        for m in range(M):
            ax = axes[v, m + 1]
            ax.imshow(images[v].mean(-1), cmap="gray", vmin=0, vmax=255)
            mappable = ax.imshow(
                maps[v, ..., m], cmap=CHANNEL_CMAP, vmin=0.0, vmax=1.0, alpha=alpha
            )
            if v == 0:
                ax.set_title(channels[m], fontsize=10)
        for ax in axes[v]:
            ax.set_xticks([])
            ax.set_yticks([])
    if mappable is not None:
        fig.colorbar(mappable, ax=axes, fraction=0.02, pad=0.01).set_label("semantic channel (0-1)")
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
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
