"""PNG screenshots of an ``.rrd`` through a headless rerun viewer (no screen needed).

The viewer renders with whatever Vulkan adapter there is; on a CPU-only machine that
is Mesa's lavapipe (``mesa-vulkan-drivers``), a few seconds per picture.
"""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

import numpy as np

from gendp_view.blueprint import CAPTURE_TIMELINE


def _rerun_executable() -> str:
    beside_python = Path(sys.executable).parent / "rerun"
    if beside_python.exists():
        return str(beside_python)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("no `rerun` viewer executable (it comes with rerun-sdk)")
    return found


def screenshot_rrd(
    rrd: str | Path,
    png: str | Path,
    capture_time_ns: int | None = None,
    port: int = 9877,
    max_size: int = 1920,
    settle_s: float = 3.0,
) -> Path:
    """Open ``rrd`` in a headless viewer, move to ``capture_time_ns`` (default: the end)
    and write the whole viewer as a PNG to ``png``."""
    from rerun.experimental import ViewerClient

    rrd, png = Path(rrd).resolve(), Path(png)
    if not rrd.is_file():
        raise FileNotFoundError(f"{rrd} does not exist")
    with ViewerClient.spawn(
        headless=True, port=port, hide_welcome_screen=True, executable_path=_rerun_executable()
    ) as viewer:
        viewer.open(str(rrd))
        time.sleep(settle_s)  # let the viewer ingest the file and lay out the blueprint
        if capture_time_ns is not None:
            viewer.set_time(CAPTURE_TIMELINE, timestamp=np.datetime64(capture_time_ns, "ns"))
            time.sleep(1.0)
        data = viewer.take_screenshot(max_size=max_size)
    png.parent.mkdir(parents=True, exist_ok=True)
    png.write_bytes(data)
    return png
