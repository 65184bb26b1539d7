"""The robot bridge does a task end to end: a demonstration's own actions, served by a real
server (this process, zenoh loopback, :class:`ReplayPipeline`) as chunks, go through
``gendp-robot run`` unchanged (request cadence, gate, scheduler and tail, limiter, the 50 Hz
executor, Dynamixel packets and the servo profile onto the simulated joints), and the
task's strict end-state check holds on the scene the run left.

The closed-loop tests beside this one drive the rig with a random policy, which moves the
arm but cannot do the task; this one shows the bridge's path from chunk to joint does it
(``scripts/replay_through_bridges.py`` is the same at n = 20, beside the sim bridge).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from gendp_client.session import loopback
from gendp_protocols.episodes import EpisodeStore
from gendp_rehearsal.session import Rehearsal
from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
from gendp_server.service.config import ServerSettings
from gendp_server.service.replay import ReplayPipeline, replay_spec
from gendp_server.service.server import build_service
from gendp_sim.collect import CollectConfig, collect

from tests.conftest import free_port
from tests.e2e.server_fixture import make_checkpoint

from .conftest import FPS, IMAGE, make_world

pytestmark = pytest.mark.timeout(400)

SEED = 1


@pytest.fixture(scope="module")
def demonstration(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``gendp-sim collect``'s episode of SEED with the rig's cameras, in joint space."""
    out = tmp_path_factory.mktemp("replay_demo") / "demo.zarr"
    cfg = CollectConfig(
        task="insert_pencil", out=str(out), width=IMAGE[1], height=IMAGE[0],
        action_space="joint_pos", cameras=2,
    )  # fmt: skip
    results = collect(cfg, episodes=1, seed_start=SEED, max_attempts=1)
    assert [r.status for r in results] == ["kept"], results
    return out


@pytest.fixture(scope="module")
def replay_server(tmp_path_factory: pytest.TempPathFactory, demonstration: Path) -> Iterator:
    root = tmp_path_factory.mktemp("replay_server")
    ckpt = make_checkpoint(
        root / "ckpt", image_size=IMAGE, cameras=("camera_0", "camera_1"),
        action_space="joint_pos", action_dim=7, dt=0.04,
    )  # fmt: skip
    spec = replay_spec(CheckpointPipeline.load(ckpt, "cpu").spec, demonstration)
    pipeline = ReplayPipeline.from_store(demonstration, spec)
    port = free_port()
    settings = ServerSettings(
        checkpoint=ckpt, server_id="replay", device="cpu", zenoh=loopback(port, listen=True),
        grpc_port=None, metrics_port=None, warmup_iterations=1,
    )  # fmt: skip
    server = build_service(settings, pipeline)
    server.start()
    try:
        yield port, pipeline
    finally:
        server.stop()


def test_a_demonstrations_actions_through_gendp_robot_run_do_the_task(
    tmp_path: Path, demonstration: Path, replay_server, capsys
) -> None:
    port, pipeline = replay_server
    steps = EpisodeStore(demonstration, mode="r").info(0).length
    world = make_world(seed=SEED)
    world.start()
    try:
        r = Rehearsal(world, tmp_path / "rig", fps=FPS)
        cfg = r.config()
        cfg.zenoh = loopback(port)
        cfg.dump(r.config_path)
        world.reset(SEED, "train")  # the demonstration's table
        before = world.judge_end_state()
        duration = steps * 0.04 + 2.0  # the demonstration, then a moment at rest
        t0 = time.monotonic()
        assert r.robot(["run", "--duration", f"{duration:.1f}", "--connect-timeout", "60"]) == 0
        wall = time.monotonic() - t0
        judged = world.judge_end_state()
        reached = sorted(world.task.reached())
    finally:
        world.stop()
    assert world.error is None, world.error
    out = capsys.readouterr().out
    print(
        f"replay through gendp-robot run: {wall:.1f} s, {judged}, milestones {reached}, "
        f"sim rtf {world.achieved_rtf():.3f}, slipped {world.slipped_s:.2f} s"
    )
    assert before["strict"] is False  # the task was not done before the run
    assert len(pipeline.assigned) == 1  # one bridge episode, replaying the demonstration
    assert judged["strict"], (judged, reached, world.slipped_s, out[-3000:])
