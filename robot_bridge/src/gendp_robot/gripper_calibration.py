"""``gendp-robot calibrate-grippers``: measure each gripper's open and closed angle.

The operator opens, then closes, every leader and puppet gripper by hand (the puppet's
gripper servo alone goes limp; its arm keeps torque). Each position is the median of the
readings over ``sample_s``. The measured mappings replace the preset's in the robot config.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from gendp_robot import clock
from gendp_robot.arms.arm import Arm
from gendp_robot.arms.rig import ArmRig
from gendp_robot.config import GripperMapping, RobotConfig

log = logging.getLogger(__name__)

Prompt = Callable[[Arm, str], None]
"""``prompt(arm, "open" | "closed")`` returns once the operator holds the gripper there."""

MIN_TRAVEL_RAD = 0.2


def measure_gripper(arm: Arm, prompt: Prompt, sample_s: float = 1.0) -> GripperMapping:
    angles = {}
    for state in ("open", "closed"):
        prompt(arm, state)
        samples = []
        t_end = clock.monotonic() + sample_s
        while clock.monotonic() < t_end:
            samples.append(arm.read_gripper_rad())
            clock.sleep(0.02)
        angles[state] = float(np.median(samples))
    travel = abs(angles["open"] - angles["closed"])
    if travel < MIN_TRAVEL_RAD:
        raise ValueError(
            f"{arm.name} {arm.role} gripper: open {angles['open']:.3f} rad and closed "
            f"{angles['closed']:.3f} rad differ by {travel:.3f} rad (< {MIN_TRAVEL_RAD}): "
            "was the gripper moved all the way?"
        )
    log.info(
        "%s %s gripper: open %.4f rad, closed %.4f rad",
        arm.name,
        arm.role,
        angles["open"],
        angles["closed"],
    )
    return GripperMapping(open_rad=angles["open"], closed_rad=angles["closed"])


def calibrate_grippers(
    config: RobotConfig, rig: ArmRig, prompt: Prompt, sample_s: float = 1.0
) -> RobotConfig:
    """A copy of ``config`` with every arm's measured leader and puppet gripper mapping."""
    arms = []
    leaders = {a.name: a for a in rig.leaders}
    for arm_cfg, puppet in zip(config.arms, rig.puppets):
        gripper_id = puppet.ids[6]
        puppet.set_torque(False, [gripper_id])
        try:
            puppet_map = measure_gripper(puppet, prompt, sample_s)
        finally:
            puppet.hold_present()
            puppet.set_torque(True, [gripper_id])
        update = {"puppet_gripper": puppet_map}
        if arm_cfg.name in leaders:
            update["leader_gripper"] = measure_gripper(leaders[arm_cfg.name], prompt, sample_s)
        arms.append(arm_cfg.model_copy(update=update))
    return config.model_copy(update={"arms": arms})


def terminal_prompt(arm: Arm, state: str) -> None:
    input(f"{arm.name} {arm.role}: hold the gripper fully {state}, then press Enter ")
