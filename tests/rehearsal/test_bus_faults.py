"""Bus faults on the simulated rig: a burst of dropped status packets, then a lost bus.

The 50 Hz executor (no chunks: it holds) reads the simulated puppet over the fake
chain's real packet path. A short burst of dropped replies is retried and counted, the
arm holds, nothing stops; ``max_consecutive_bus_errors`` misses in a row request the
safe stop, which keeps torque on while the bus is gone and finishes in the sleep pose
once readings return.
"""

from __future__ import annotations

import numpy as np
import pytest
from gendp_robot.config import SLEEP_POSE_RAD
from gendp_robot.estop import EStop
from gendp_robot.runner import build_executor, wait_for

pytestmark = pytest.mark.timeout(300)


def test_dropped_status_packets_then_lost_bus_safe_stop(rehearsal) -> None:
    cfg = rehearsal.config()
    hw = rehearsal.rig.hardware(cfg)
    rig = hw.arms()
    rig.connect(leaders=False)
    chain = hw.fake_network.chains[cfg.arms[0].puppet.port]
    estop = EStop()
    ex = build_executor(cfg, rig, hw.T_world_base(), estop)
    ex.start()
    try:
        assert wait_for(lambda: ex.executed_ticks + ex.loop.ticks > 20, 30.0)
        q_hold = rehearsal.rig.sim_joints()[0, :6].copy()

        # a burst: 3 replies lost (one tick's read and its retry, then one more)
        chain.drop_replies = 3
        assert wait_for(lambda: chain.drop_replies == 0 and ex.bus_errors >= 1, 10.0)
        ticks = ex.loop.ticks
        assert wait_for(lambda: ex.loop.ticks > ticks + 25, 10.0)
        assert not estop.triggered and ex.running
        assert np.abs(rehearsal.rig.sim_joints()[0, :6] - q_hold).max() < 0.01  # held

        # a lost bus: every reply gone for a while (~2 s at the SDK's packet timeout)
        chain.drop_replies = 60
        assert wait_for(lambda: estop.triggered, 20.0)
        assert "bus errors in a row" in estop.reason
        servos = rehearsal.rig.puppet_servos(hw)["left"]
        assert all(s.torque for s in servos)  # no torque off while the bus is gone
        assert wait_for(lambda: not ex.running, 60.0)
        assert ex.torque_disabled and not rig.puppet_torque().any()
        q = rehearsal.rig.sim_joints()[0, :6]
        assert np.abs(q - np.asarray(SLEEP_POSE_RAD)).max() < 0.06, q
        snap = ex.refusals.snapshot()
        assert snap["bus_error"] >= 10 and chain.dropped >= 63
        print(f"rehearsal bus faults: refusals {snap}, control loop {ex.loop.timing().line()}")
    finally:
        ex.stop()
        rig.close()
