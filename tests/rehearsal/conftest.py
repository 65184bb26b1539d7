"""The simulated ALOHA for the rehearsal tests: insert_pencil, 2 cameras at 64x48, 15 fps.

Small renders keep the tests light on a shared 2-core machine; the drivers, the bus model
and ``gendp-robot``'s code are the full ones.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from gendp_rehearsal.session import Rehearsal
from gendp_rehearsal.world import SimWorld
from gendp_sim.cameras import default_rig

IMAGE = (48, 64)  # (height, width)
FPS = 15


def make_world(seed: int = 0, render_process: bool = True) -> SimWorld:
    """``render_process=False`` renders in this process (quicker to build; SAPIEN then holds
    the GIL during each picture): for tests whose cameras do not run beside the loops."""
    return SimWorld(
        "insert_pencil",
        seed=seed,
        split="train",
        width=IMAGE[1],
        height=IMAGE[0],
        cameras=default_rig()[:2],
        render_process=render_process,
    )


@pytest.fixture
def rehearsal(tmp_path: Path) -> Iterator[Rehearsal]:
    world = make_world()
    world.start()
    try:
        yield Rehearsal(world, tmp_path / "rig", fps=FPS)
    finally:
        world.stop()
    assert world.error is None, world.error
