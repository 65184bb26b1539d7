"""The person at the leader arms, scripted: the task's expert mapped to leader joint angles.

The operator only does what a person can: move the leader horns by hand (the fake
servos' ``hand``, effective while torque is off), press keys (a
:class:`gendp_robot.keys.KeyReader` queue), hold a gripper open or closed when
``calibrate-grippers`` asks, and look at the arms (servo torque, where the arms are) and
the scene.

Teleop session (:meth:`ScriptedOperator.teleop`), ALOHA's ceremony first: wait while the
bridge moves puppets and leaders to the start pose and lets the leaders go limp, take the
leaders (a little off the start pose, as a person's hands do: each joint within
``HOME_JITTER_RAD``, the sim collector's spread of starts, drawn from the take's seed), close
their grippers (the puppets start following), open them, press ``s``, then
play the task's scripted expert: each ee-pose action (25 Hz, simulated time) is solved
by IK into joint angles, which the hand moves each leader to (ALOHA's leaders map to the
puppets joint for joint; gripper openings through the leader's true limits). After the
expert the operator waits for the scene to settle, looks (the task's strict end-state
check), presses ``s`` (success) or ``f`` (failed), then the ``after`` key (``x``: the safe
stop; ``q``: quit).

Touch points (:meth:`ScriptedOperator.touch`): the puppet's tip onto each board corner
through the leader, lifting between corners as a person does.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from gendp_protocols.robot import vx300s
from gendp_protocols.rotations import pose_from_ee_action
from gendp_robot import clock
from gendp_robot.arms import control_table as ct
from gendp_robot.arms.arm import Arm
from gendp_robot.config import RobotConfig, ServoChain
from gendp_robot.fake.dynamixel import FakeDynamixelNetwork, SimulatedServo
from gendp_robot.keys import KeyReader
from gendp_sim.scene import CONTROL_DT
from gendp_sim.tasks.base import HOME_JITTER_RAD

from gendp_rehearsal.rig import SimRig

GRIPPER = 6
MAX_HAND_STEP_RAD = 0.5  # the most a hand turns a leader joint within one expert step


def chain_ticks(chain: ServoChain, k: int, rad: float) -> float:
    """Joint ``k``'s angle (rad) -> the servo's ticks in its mounting frame."""
    return (rad - chain.offsets_rad[k]) / chain.signs[k] / ct.RAD_PER_TICK + (
        ct.CENTER_TICKS - chain.homing_offsets[k]
    )


class OperatorKeys(KeyReader):
    """The operator's keyboard: the script's presses (and a terminal's, where there is one)."""

    def start(self) -> bool:
        super().start()
        return True


class _Hand:
    """Moves one servo's horn: linear in the bridge's time (:mod:`gendp_robot.clock`, the
    servo's own clock) from where it was to the newest target."""

    def __init__(self, servo: SimulatedServo) -> None:
        self.servo = servo
        self.p0 = self.p1 = float(servo.position)
        self.t0 = self.t1 = clock.monotonic()
        servo.hand = self

    def move(self, ticks: float, over_s: float) -> None:
        now = clock.monotonic()
        self.p0, self.p1 = self(now), float(ticks)
        self.t0, self.t1 = now, now + max(over_s, 1e-6)

    def __call__(self, t: float) -> float:
        if t >= self.t1:
            return self.p1
        s = max(0.0, (t - self.t0) / (self.t1 - self.t0))
        return self.p0 + s * (self.p1 - self.p0)


@dataclass
class TeleopTake:
    """What the operator did in one teleop session."""

    expert_steps: int = 0
    success: bool | None = None
    ik_failures: int = 0
    reached: set[str] = field(default_factory=set)  # the task's milestones seen on the way
    log: list[str] = field(default_factory=list)
    error: BaseException | None = None


class ScriptedOperator:
    """Hands on the leaders (and puppet grippers when asked) of a :class:`SimRig`."""

    def __init__(self, rig: SimRig, config: RobotConfig, network: FakeDynamixelNetwork) -> None:
        self.rig = rig
        self.world = rig.world
        self.config = config
        self.network = network
        self.keys = OperatorKeys()
        self._hands: list[_Hand] = []
        self.thread: threading.Thread | None = None
        self.take = TeleopTake()

    # ------------------------------------------------------------ servos
    def _servos(self, port: str, ids) -> list[SimulatedServo]:
        chain = self.network.chains[port]
        return [chain.servos[i] for i in ids]

    def leader_servos(self, arm: int) -> list[SimulatedServo]:
        a = self.config.arms[arm]
        return self._servos(a.leader.port, a.leader.ids)

    def _hand(self, servo: SimulatedServo) -> _Hand:
        if isinstance(servo.hand, _Hand):
            return servo.hand
        h = _Hand(servo)
        self._hands.append(h)
        return h

    def release(self) -> None:
        """Hands off every horn."""
        for h in self._hands:
            h.servo.hand = None
        self._hands.clear()

    # ------------------------------------------------------------ calibrate-grippers
    def prompt(self, arm: Arm, state: str) -> None:
        """``calibrate-grippers``' prompt: hold that gripper fully open / closed (its true
        limit), return once it is there."""
        i = [a.name for a in self.config.arms].index(arm.name)
        a = self.config.arms[i]
        puppet_g, leader_g = self.rig.true_grippers[a.name]
        chain, g = (a.puppet, puppet_g) if arm.role == "puppet" else (a.leader, leader_g)
        rad = g.open_rad if state == "open" else g.closed_rad
        (servo,) = self._servos(chain.port, [chain.ids[GRIPPER]])
        self._hand(servo).move(chain_ticks(chain, GRIPPER, rad), 0.3)
        self._pause(0.7)  # the fingers get there

    # ------------------------------------------------------------ touch points
    TOUCH_HOVER_M = 0.002  # the tip stops this far above the board (a light touch)

    def touch(self, arm_name: str, k: int, point: np.ndarray, tip_offset_m: float) -> None:
        """``calibrate --touch-points``' prompt: with the leader, put the puppet's tip on board
        point ``point`` (the bridge's world = the board frame), gripper pointing down; return
        once the mirrored puppet is there. The operator sees where the board lies."""
        i = [a.name for a in self.config.arms].index(arm_name)
        if self.world.board is None:
            raise RuntimeError("operator: no board on the table to touch")
        T_table_board = self.world.board[1]
        p = T_table_board[:3, :3] @ np.asarray(point, float) + T_table_board[:3, 3]
        arm = self.world.arms[i]
        g = self.config.arms[i].leader_gripper
        opening = float((self._leader_joints(i)[6] - g.closed_rad) / (g.open_rad - g.closed_rad))

        def pose_at(xyz: np.ndarray) -> np.ndarray:
            radial = xyz[:2] - arm.T_world_base[:2, 3]
            h = np.append(radial / np.linalg.norm(radial), 0.0)
            x_g = np.array([0.0, 0.0, -1.0])  # pointing down
            T = np.eye(4)
            T[:3, :3] = np.stack([x_g, np.cross(h, x_g), h], axis=1)
            T[:3, 3] = xyz + np.array([0.0, 0.0, tip_offset_m + self.TOUCH_HOVER_M])
            return T

        # like a person: lift off the table, over the corner, down onto it
        q_now = self._leader_joints(i)[:6]
        here = (arm.T_world_base @ vx300s.forward_kinematics(q_now))[:3, 3]
        here[2] = max(here[2], 0.0) - tip_offset_m
        lift = np.array([0.0, 0.0, 0.08])
        ok = True
        seed = q_now
        for target in (here + lift, p + lift, p):
            T = pose_at(target)
            q, good = vx300s.inverse_kinematics(arm.T_base_world @ T, seed)
            ok = ok and good
            seed = q
            self._move_leader(i, q, opening, 1.0)
            self._pause(1.3)
        self.take.ik_failures += int(not ok)
        self._pause(0.8)  # the puppet follows and settles
        q_sim = self.world.joint_state(i)[:6]
        tip = (arm.T_world_base @ vx300s.forward_kinematics(q_sim))[:3, 3]
        self._say(
            f"touch {k}: target {np.round(T[:3, 3], 3).tolist()} (ik {'ok' if ok else 'FAILED'}), "
            f"puppet ee {np.round(tip, 3).tolist()}"
        )

    # ------------------------------------------------------------ teleop
    def _pause(self, sim_s: float) -> None:
        """Wait ``sim_s`` seconds of the scene's time (a person's pause, a move settling) on
        the bridge's clock: the same wall time at real time, longer below it."""
        self.world.clock.sleep(self.world.clock_s(sim_s))

    def _wait(self, pred, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                raise TimeoutError(f"operator: {what} did not happen within {timeout_s} s")
            time.sleep(0.01)

    def _leader_joints(self, arm: int) -> np.ndarray:
        """(7,) the leader's joint angles (rad), gripper as a joint angle too."""
        chain = self.config.arms[arm].leader
        out = np.zeros(7)
        for k, s in enumerate(self.leader_servos(arm)):
            out[k] = chain.signs[k] * (s.position + chain.homing_offsets[k] - ct.CENTER_TICKS)
            out[k] = out[k] * ct.RAD_PER_TICK + chain.offsets_rad[k]
        return out

    def _move_leader(self, arm: int, q: np.ndarray, opening: float, over_s: float) -> None:
        a = self.config.arms[arm]
        g = self.rig.true_grippers[a.name][1]
        rad = np.append(
            q, g.closed_rad + float(np.clip(opening, 0, 1)) * (g.open_rad - g.closed_rad)
        )
        for k, s in enumerate(self.leader_servos(arm)):
            self._hand(s).move(chain_ticks(a.leader, k, float(rad[k])), over_s)

    def teleop(
        self,
        ceremony: bool = True,
        after: str | None = "x",
        settle_s: float = 0.8,
        pace: float = 1.5,
        start_jitter_rad: float = HOME_JITTER_RAD,
    ) -> threading.Thread:
        """Start the session script on a thread (see the module docstring). ``pace``: the
        expert is played this many times slower than its 25 Hz script (a person moves the
        leaders slower than the sim's expert, and the bridge caps each joint at
        ``safety.max_joint_step_rad`` per tick: 2.5 rad/s). ``start_jitter_rad``: the most each
        leader joint is taken off the start pose (the sim collector's home jitter; 0: exactly
        at it)."""

        def run() -> None:
            try:
                self._teleop(ceremony, after, settle_s, pace, start_jitter_rad)
            except BaseException as e:  # noqa: BLE001 - reported in the take
                self.take.error = e
                logging.getLogger(__name__).exception("scripted operator failed")
                self.keys.put("q")

        self.take = TeleopTake()
        self.thread = threading.Thread(target=run, name="scripted-operator", daemon=True)
        self.thread.start()
        return self.thread

    def _say(self, msg: str) -> None:
        self.take.log.append(f"{time.strftime('%H:%M:%S')} {msg}")
        logging.getLogger(__name__).info("operator: %s", msg)

    def _teleop(
        self,
        ceremony: bool,
        after: str | None,
        settle_s: float,
        pace: float,
        start_jitter_rad: float,
    ) -> None:
        n = len(self.config.arms)
        leaders = [s for i in range(n) for s in self.leader_servos(i)]
        if ceremony:
            self._wait(lambda: all(s.torque for s in leaders), 30.0, "leaders torque on")
            self._say("leaders moving to the start pose")
            self._wait(lambda: not any(s.torque for s in leaders), 60.0, "leaders going limp")
        # a person's hands take the leaders a little off the start pose, never twice alike:
        # as far off as the sim collector's arms start from home (drawn from the take's seed)
        rng = np.random.default_rng([self.world.env.seed, 1])
        q_now = [
            self._leader_joints(i)[:6] + rng.uniform(-start_jitter_rad, start_jitter_rad, 6)
            for i in range(n)
        ]
        self._say(f"taking the leaders (up to {start_jitter_rad:.3f} rad off the start pose)")
        for i in range(n):
            self._move_leader(i, q_now[i], 0.0, 0.5)  # close: the puppets follow
        self._pause(1.0)
        for i in range(n):
            self._move_leader(i, q_now[i], 1.0, 0.5)  # open, as the expert starts
        self._pause(0.8)
        self.keys.put("s")
        self._say("recording; playing the expert")
        dt_sim = CONTROL_DT * pace
        dt_hand = self.world.clock_s(dt_sim)
        with self.world.lock:
            for i, arm in enumerate(self.world.arms):
                arm.target = self._leader_joints(i)[:6].copy()  # the expert plans from here
            expert = self.world.task.expert()
        seeds = [self._leader_joints(i)[:6] for i in range(n)]
        t_sim = self.world.sim_time
        while True:
            with self.world.lock:
                action = next(expert, None)
                self.take.reached |= self.world.task.reached()
            if action is None:
                break
            T, grip = pose_from_ee_action(np.asarray(action, np.float64))
            for i, arm in enumerate(self.world.arms):
                q, ok = vx300s.inverse_kinematics(arm.T_base_world @ T[i], seeds[i])
                if ok and np.abs(q - seeds[i]).max() > MAX_HAND_STEP_RAD:
                    # the same pose on the other wrist branch (roll and rotate turned by
                    # pi): no hand flips a leader's wrist within one step; stay put
                    q, ok = seeds[i], False
                self.take.ik_failures += int(not ok)
                seeds[i] = q
                self._move_leader(i, q, float(grip[i]), dt_hand)
            self.take.expert_steps += 1
            t_sim += dt_sim
            if not self.world.wait_sim_time(t_sim):
                raise TimeoutError("operator: simulated time stopped")
        self._say(f"expert done ({self.take.expert_steps} steps); letting the scene settle")
        self.world.wait_sim_time(self.world.sim_time + settle_s)
        with self.world.lock:
            self.take.success = bool(self.world.task.success())
        self._say(f"the task looks {'done' if self.take.success else 'failed'}")
        self.keys.put("s" if self.take.success else "f")
        self._pause(0.3)
        if after is not None:
            self._say(f"pressing {after!r}")
            self.keys.put(after)
