"""The default layout of the GenDP view."""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb


def default_blueprint(cameras: list[str] | None = None) -> rrb.Blueprint:
    """3D world, one 2D view per camera (if known), latency plots and the error log."""
    cams = [
        rrb.Spatial2DView(name=c, origin=f"world/cameras/{rr.escape_entity_path_part(c)}/image")
        for c in cameras or []
    ]
    top = rrb.Horizontal(
        rrb.Spatial3DView(name="world", origin="world"),
        *([rrb.Grid(*cams)] if cams else []),
    )
    bottom = rrb.Horizontal(
        rrb.TimeSeriesView(name="latency (ms)", origin="latency"),
        rrb.TimeSeriesView(name="actions", origin="action"),
        rrb.TimeSeriesView(name="joints", origin="robot"),
        rrb.TextLogView(name="errors", origin="errors"),
    )
    return rrb.Blueprint(rrb.Vertical(top, bottom, row_shares=[3, 2]), collapse_panels=True)
