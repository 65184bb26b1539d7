"""All arms of one ALOHA in the 14-D layout (per arm 6 joints + gripper, config order)."""

from __future__ import annotations

import numpy as np
from gendp_protocols.messages import ACTION_SPACES

from gendp_robot.arms.arm import LeaderArm, PuppetArm


class ArmRig:
    def __init__(self, puppets: list[PuppetArm], leaders: list[LeaderArm] | None = None) -> None:
        self.puppets = puppets
        self.leaders = leaders or []

    @property
    def dim(self) -> int:
        return ACTION_SPACES["joint_pos"] * len(self.puppets)

    def connect(self, leaders: bool = True) -> None:
        for arm in self.puppets + (self.leaders if leaders else []):
            arm.connect()
        for arm in self.puppets:
            arm.configure()
        if leaders:
            for arm in self.leaders:
                arm.configure()

    def read_puppets(self) -> np.ndarray:
        """(7A,) present puppet state."""
        return np.concatenate([a.read_state() for a in self.puppets])

    def read_leaders(self) -> np.ndarray:
        """(7A,) present leader state (gripper normalized with the leader's mapping)."""
        if len(self.leaders) != len(self.puppets):
            raise RuntimeError("every arm needs a leader for teleoperation (config arms[].leader)")
        return np.concatenate([a.read_state() for a in self.leaders])

    def write_puppets(self, q: np.ndarray) -> None:
        """(7A,) goal state, one sync write per arm."""
        q = np.asarray(q, dtype=np.float64).reshape(len(self.puppets), 7)
        for arm, qa in zip(self.puppets, q):
            arm.write_goal(qa)

    def write_leaders(self, q: np.ndarray) -> None:
        """(7A,) leader goal state (only used while they move to the start pose)."""
        q = np.asarray(q, dtype=np.float64).reshape(len(self.leaders), ACTION_SPACES["joint_pos"])
        for arm, qa in zip(self.leaders, q):
            arm.write_goal(qa)

    def set_leader_torque(self, enabled: bool) -> None:
        for arm in self.leaders:
            if enabled:
                arm.hold_present()
            arm.set_torque(enabled)

    def set_puppet_torque(self, enabled: bool) -> None:
        for arm in self.puppets:
            arm.set_torque(enabled)

    def puppet_torque(self) -> np.ndarray:
        """(7A,) bool, read back from the servos."""
        return np.concatenate([a.torque_enabled() for a in self.puppets])

    def close(self) -> None:
        for arm in self.puppets + self.leaders:
            arm.close()
