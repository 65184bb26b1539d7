"""The simulated ALOHA for the rehearsal tests: insert_pencil, 2 cameras at 64x48, 15 fps.

Small renders keep the tests light on a shared 2-core machine; the drivers, the bus model
and ``gendp-robot``'s code are the full ones.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from gendp_rehearsal.session import Rehearsal
from gendp_rehearsal.world import SimWorld
from gendp_robot.config import START_POSE_RAD
from gendp_sim.cameras import default_rig

IMAGE = (48, 64)  # (height, width)
FPS = 15
SPAN_RAD = 0.04
CENTRE = np.append(START_POSE_RAD, 0.8)


@contextlib.contextmanager
def rig_server(root: Path, server_id: str, extra_args: list[str] | None = None):
    """A ``gendp-server serve`` subprocess of a random-weight tiny checkpoint for the rig's
    2 cameras at 64x48, ready; killed on the way out. Its joint normalizer spans
    +-``SPAN_RAD`` around ``CENTRE`` (ALOHA's start pose, where the simulated arm starts),
    at the rig's 25 Hz record rate (history frames 40 ms apart, as a policy trained on its
    episodes; closer than the bridge's default observation spacing, 0.1 s, under which no
    request was ever sent)."""
    from tests.conftest import free_port
    from tests.e2e.server_fixture import ServerProcess, make_checkpoint

    ckpt = make_checkpoint(
        root / "ckpt",
        image_size=IMAGE,
        cameras=("camera_0", "camera_1"),
        action_space="joint_pos",
        action_dim=7,
        action_limits=(CENTRE - SPAN_RAD, CENTRE + SPAN_RAD),
        dt=0.04,
    )
    proc = ServerProcess(ckpt, free_port(), root / "server.log", server_id, extra_args)
    proc.start()
    try:
        proc.wait_ready(180.0)
        yield proc
    finally:
        if proc.proc is not None and proc.proc.poll() is None:
            proc.kill()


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
