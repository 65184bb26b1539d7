"""The rig below real time: ``gendp-robot``'s clock on the world's simulated seconds.

At a real-time factor of 0.5 the bridge's 50 Hz executor, its cameras' frame rate, its
frame ages and chunk times must all be simulated seconds, or the bridge would act twice
as fast as the scene. Checked from outside the clock: against the world's own step count
and the host's wall clock (lower bounds only: a loaded machine slips simulated time,
which only makes the wall time longer).
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from gendp_client.session import loopback
from gendp_rehearsal.session import Rehearsal
from gendp_rehearsal.world import SimClock, SimWorld
from gendp_robot import clock
from gendp_robot.control_loop import RateLoop
from gendp_sim.cameras import default_rig

from tests.e2e.server_fixture import ServerProcess

from .conftest import FPS, IMAGE, rig_server

pytestmark = pytest.mark.timeout(400)

RTF = 0.5


def make_slow_world(**kw) -> SimWorld:
    return SimWorld(
        "insert_pencil",
        seed=2,
        split="train",
        width=IMAGE[1],
        height=IMAGE[0],
        cameras=default_rig()[:2],
        rtf=RTF,
        **kw,
    )


def test_clock_choice() -> None:
    with pytest.raises(ValueError, match="clock"):
        SimWorld("insert_pencil", clock="wall", render_process=False)


@pytest.fixture(scope="module")
def world() -> Iterator[SimWorld]:
    w = make_slow_world()
    w.start()
    try:
        yield w
    finally:
        w.stop()
    assert w.error is None, w.error


def test_the_slow_world_brings_simulated_time(world: SimWorld) -> None:
    c = world.clock
    assert isinstance(c, SimClock) and world.clock_s(0.3) == 0.3
    readings = []
    w0, s0 = time.monotonic(), c.monotonic()
    for _ in range(200):
        readings.append(c.monotonic())
        time.sleep(0.001)
    assert np.all(np.diff(readings) >= 0)  # never goes back
    # within one physics step of the world's own step count
    assert abs(c.monotonic() - world.sim_time) <= 0.0041
    c.sleep(0.3)
    wall, sim = time.monotonic() - w0, c.monotonic() - s0
    assert sim >= 0.3
    assert wall >= sim / RTF - 0.05  # simulated seconds take 1 / rtf wall seconds or more
    ev = threading.Event()
    w1, s1 = time.monotonic(), c.monotonic()
    assert c.wait(ev, 0.1) is False
    assert c.monotonic() - s1 >= 0.1 and time.monotonic() - w1 >= 0.1 / RTF - 0.03
    threading.Timer(0.05, ev.set).start()
    assert c.wait(ev, 10.0) is True


def test_the_executor_loop_ticks_in_simulated_time(world: SimWorld) -> None:
    stamps: list[int] = []
    loop = RateLoop(50.0, lambda t_ns, k: stamps.append(t_ns))
    w0 = time.monotonic()
    with clock.use(world.clock):
        loop.run(duration_s=1.0)
    wall = time.monotonic() - w0
    assert clock.current() is clock.HOST  # restored
    timing = loop.timing()
    assert 40 <= timing.ticks <= 51, timing  # a loaded machine slips time: a few overruns
    assert wall >= 1.0 / RTF - 0.1  # a host-clock loop would have ended after 1 s
    gaps_ms = np.diff(stamps) / 1e6
    assert 19.0 <= float(np.median(gaps_ms)) <= 21.0, gaps_ms  # 50 Hz of simulated time


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    # the rig's capture stamps are simulated time and fall behind the host's clock
    root = tmp_path_factory.mktemp("slow_rig_server")
    with rig_server(root, "slow-rig-server", ["--max-obs-age-s", "1e6"]) as proc:
        yield proc


def test_gendp_robot_run_below_real_time(
    world: SimWorld, server: ServerProcess, tmp_path, capsys
) -> None:
    """``gendp-robot run`` unchanged on the rig at half real time: the loop at 50 Hz of
    simulated time, chunks admitted and executed, frame ages and frame -> chunk in
    simulated milliseconds (a camera frame is at most a couple of frame periods old)."""
    r = Rehearsal(world, tmp_path / "rig", fps=FPS)
    cfg = r.config()
    cfg.zenoh = loopback(server.port)
    cfg.dump(r.config_path)
    s0, w0 = world.sim_time, time.monotonic()
    assert r.robot(["run", "--duration", "4", "--connect-timeout", "90"]) == 0, server.log_tail()
    sim, wall = world.sim_time - s0, time.monotonic() - w0
    out = capsys.readouterr().out
    assert clock.current() is clock.HOST
    m = re.search(r"(\d+) observations, (\d+) chunks \((\d+) admitted\), (\d+) executed ticks", out)
    assert m, out
    observations, chunks, admitted, ticks = map(int, m.groups())
    assert chunks >= 2 and admitted >= 1 and ticks >= 20, out
    loop = re.search(r"control loop: ([\d.]+) Hz over (\d+) ticks", out)
    rate, n_ticks = float(loop.group(1)), int(loop.group(2))
    assert 42.0 <= rate <= 51.0, out  # Hz of simulated time
    assert 170 <= n_ticks <= 205, out  # 4 simulated seconds at 50 Hz
    assert sim >= 4.0 and wall >= 4.0 / RTF, (sim, wall)
    age = float(re.search(r"frame age at publish: p50 ([\d.]+) ms", out).group(1))
    assert 0 < age < 3 * 1000 / FPS, out  # simulated ms, not the growing host-clock lag

    # evaluate: a reset between seeds starts the episode's sim_time at 0; the bridge's
    # clock goes on (it stalled, and the cameras' first frames with it, when it did not)
    from gendp_rehearsal.evaluate import evaluate

    before = world.clock.monotonic()
    table = evaluate(r, "insert_pencil", [3, 4], "train", 3.0, tmp_path / "eval", 90.0)
    assert world.clock.monotonic() >= before + 6.0
    assert table["episodes"] == 2 and table["failed_runs"] == [], table["failed_runs"]
    for row in table["per_episode"]:
        run = row["run"]
        assert run["chunks_admitted"] >= 1, run
        assert 130 <= run["timing"]["ticks"] <= 155, run["timing"]  # 3 simulated s at 50 Hz
        assert 0 < run["frame_age_ms"]["p50"] < 3 * 1000 / FPS, run["frame_age_ms"]


def test_teleop_recording_below_real_time(world: SimWorld, tmp_path) -> None:
    """``gendp-robot record`` on the rig at half real time (what `--rtf 0.2 record-episodes`
    does at the demo's camera scale): the operator's take is recorded at 25 Hz of simulated
    time, each step's camera frames the ones nearest its instant. Checked
    against the world's own step count and the stored stamps."""
    from gendp_protocols.episodes import EpisodeStore

    r = Rehearsal(world, tmp_path / "rig", fps=FPS)
    s0, w0 = world.clock.monotonic(), time.monotonic()
    (row,) = r.record_episodes("insert_pencil", [5], pace=1.0)
    sim, wall = world.clock.monotonic() - s0, time.monotonic() - w0
    assert clock.current() is clock.HOST
    assert row["rc"] == 0 and row["operator_error"] is None, row
    assert row["success"], row  # the expert's take does the task through the bridge
    assert wall >= sim / RTF - 0.5, (sim, wall)
    store = EpisodeStore(r.config().episode_store, mode="r")
    (info,) = store.episodes()
    assert info.meta["source"] == "teleop" and info.length == row["length"] > 100
    steps_ms = np.diff(store.capture_times(info.index)) / 1e6
    # the recorder's grid: every 2nd tick of the 50 Hz loop, 40 ms of simulated time (the
    # host's clock would put 80 ms of wall time between them at this factor)
    assert abs(float(np.median(steps_ms)) - 40.0) < 1.0, steps_ms
    assert float(np.percentile(steps_ms, 95)) < 45.0, steps_ms
    for name in ("camera_0", "camera_1"):
        frames = store.capture_times(info.index, name)
        # each step's frame is the one nearest its instant: within a frame period of
        # simulated time (half a period when the cameras keep up)
        off_ms = np.abs(store.capture_times(info.index) - frames) / 1e6
        assert float(np.percentile(off_ms, 95)) < 1000 / FPS, off_ms
