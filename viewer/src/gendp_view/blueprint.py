"""The default layout of the GenDP view."""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

CAPTURE_TIMELINE = "capture_time"


def default_blueprint(cameras: list[str] | None = None) -> rrb.Blueprint:
    """3D world (cameras, depth, fields, trajectories) beside colour and depth tabs per
    camera (when the cameras are known); latency, actions, joints and errors below."""
    origins = [f"world/cameras/{rr.escape_entity_path_part(c)}/image" for c in cameras or []]
    color = [
        rrb.Spatial2DView(name=c, origin=o, contents=["$origin/**", "- $origin/depth"])
        for c, o in zip(cameras or [], origins)
    ]
    depth = [
        rrb.Spatial2DView(name=f"{c} depth", origin=o, contents=["$origin/**", "- $origin/color"])
        for c, o in zip(cameras or [], origins)
    ]
    images = [rrb.Tabs(rrb.Grid(*color, name="colour"), rrb.Grid(*depth, name="depth"))]
    top = rrb.Horizontal(
        rrb.Spatial3DView(name="world", origin="world"),
        *(images if cameras else []),
    )
    bottom = rrb.Horizontal(
        rrb.TimeSeriesView(name="latency (ms)", origin="latency"),
        rrb.TimeSeriesView(name="actions", origin="action"),
        rrb.TimeSeriesView(name="joints", origin="robot"),
        rrb.TextLogView(name="errors", origin="errors"),
    )
    return rrb.Blueprint(
        rrb.Vertical(top, bottom, row_shares=[3, 2]),
        rrb.TimePanel(timeline=CAPTURE_TIMELINE, state="collapsed"),
        collapse_panels=True,
    )
