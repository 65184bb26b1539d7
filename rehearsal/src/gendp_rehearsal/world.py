"""The simulated workcell behind the rehearsal's drivers, on simulated time at a fixed
real-time factor against the wall clock.

One :class:`SimWorld` owns a :class:`gendp_sim.env.SimEnv` (task, instance, seed) and a
physics thread that steps the SAPIEN scene at ``PHYSICS_DT`` so that simulated time
tracks ``rtf * (wall time since start)``. The drivers never touch the scene directly:

- servos write joint targets (:meth:`SimWorld.set_target`), applied at the next physics
  step with gravity compensation (the ViperX's servos hold the arm against gravity);
- servos read the newest joint state (:meth:`SimWorld.joint_state`), a copy taken after
  every physics step;
- cameras render one at a time (:meth:`SimWorld.render`), by default in a child process
  holding a copy of the scene (:mod:`gendp_rehearsal.render_process`): SAPIEN keeps the
  GIL while it renders, which would stall the bridge's 50 Hz loop in this process. The
  scene lock is held only to read the state the picture shows.

When the machine cannot keep up (a render or a busy CPU holds physics back by more
than ``max_lag_s``), simulated time slips instead of racing: the lag is dropped and
counted (:attr:`SimWorld.slipped_s`), so the achieved factor is known
(:meth:`SimWorld.achieved_rtf`).

The bridge's clock (:mod:`gendp_robot.clock`): at ``rtf`` 1 the bridge runs on the host's
clocks, as on the day. At any other factor it must run on simulated time, or its 50 Hz
loop, camera rates and chunk times would be ``1 / rtf`` too fast for the scene:
:attr:`SimWorld.clock` is then a :class:`SimClock` (``clock="sim"``; ``"host"`` or
``"sim"`` can be asked for at any factor), which the rehearsal installs for the length of
each ``gendp-robot`` command. A lab's machine that cannot render the workcell in real time
(4 cameras at 320x240 want about 2.5 cores at 30 fps) runs the same bridge code at, say,
``rtf`` 0.25: every stamp, tick and frame age is then in simulated seconds, and the
server's compute time shrinks by the same factor, exactly as in ``gendp-sim eval --mode
async --real-time-factor``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np
from gendp_robot.clock import HOST, Clock
from gendp_sim.cameras import OPENGL_TO_OPENCV, CameraSpec, default_rig
from gendp_sim.env import SimEnv
from gendp_sim.scene import PHYSICS_DT

log = logging.getLogger(__name__)

ARM_DIM = 7  # 6 joints + gripper opening (0 closed .. 1 open)
CLOCKS = ("auto", "host", "sim")


class SimClock:
    """Simulated time as a :class:`gendp_robot.clock.Clock`.

    ``monotonic()`` is the world's simulated seconds (summed over its episodes: a reset
    starts the episode's ``sim_time`` at 0, not this clock), ``time_ns()`` the host's time
    at the world's creation plus simulated nanoseconds. Between physics steps the reading moves on
    with the wall clock (times ``rtf``) but never past the next step, so it is smooth,
    never goes back, and stalls when physics does (a slip). ``sleep`` and ``wait`` pace by
    it, polling the host's clock at most every 2 ms.
    """

    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self.epoch_ns = time.time_ns()
        self._last = 0.0
        self._lock = threading.Lock()

    def monotonic(self) -> float:
        sim_s, wall = self.world._tick
        extra = 0.0 if wall is None else (time.perf_counter() - wall) * self.world.rtf
        t = sim_s + min(max(extra, 0.0), PHYSICS_DT * 0.999)
        with self._lock:
            if t < self._last:
                t = self._last
            self._last = t
        return t

    def time_ns(self) -> int:
        return self.epoch_ns + round(self.monotonic() * 1e9)

    def _poll_s(self, remaining_sim_s: float) -> float:
        return min(max(remaining_sim_s / self.world.rtf, 0.0002), 0.002)

    def sleep(self, seconds: float) -> None:
        if seconds <= 0:
            return
        target = self.monotonic() + seconds
        while (left := target - self.monotonic()) > 0:
            if self.world.stopped:
                time.sleep(left / self.world.rtf)  # physics is over: the host's time
                return
            time.sleep(self._poll_s(left))

    def wait(self, event: threading.Event, timeout_s: float | None) -> bool:
        if timeout_s is None:
            return event.wait()
        target = self.monotonic() + timeout_s
        while (left := target - self.monotonic()) > 0:
            if self.world.stopped:
                return event.wait(left / self.world.rtf)
            if event.wait(self._poll_s(left)):
                return True
        return event.is_set()


class SimWorld:
    """A task episode in SAPIEN, stepped by its own thread at ``rtf`` x real time.

    ``cameras``: the workcell's camera placements (default: the sim bridge's 4-camera rig);
    ``width`` / ``height``: their render size.
    """

    def __init__(
        self,
        task: str = "insert_pencil",
        seed: int = 0,
        split: str = "train",
        width: int = 640,
        height: int = 480,
        cameras: list[CameraSpec] | None = None,
        rtf: float = 1.0,
        max_lag_s: float = 0.1,
        render_process: bool = True,
        clock: str = "auto",
    ) -> None:
        if rtf <= 0:
            raise ValueError(f"rtf: must be positive, got {rtf}")
        if clock not in CLOCKS:
            raise ValueError(f"clock: {clock!r} is not one of {', '.join(CLOCKS)}")
        self.specs = list(cameras or default_rig())
        self._renderer = None
        if render_process:  # started first: it builds its copy of the scene meanwhile
            from gendp_rehearsal.render_process import RenderProcess

            self._renderer = RenderProcess(task, split, seed, width, height, self.specs)
        self.env = SimEnv(task, width, height, render=True, cameras=self.specs)
        self.env.reset(seed, split)
        self.task = self.env.task
        self.cell = self.env.cell
        self.arms = self.cell.arms
        self.rtf = float(rtf)
        self.max_lag_s = max_lag_s
        self.lock = threading.RLock()  # the SAPIEN scene: physics, renders, ground truth
        self._render_lock = threading.Lock()  # one picture at a time
        self._targets = [np.append(a.qpos(), a.gripper_opening()) for a in self.arms]
        self._state = [t.copy() for t in self._targets]
        self.sim_time = 0.0
        # simulated seconds of the episodes before this one (a reset starts sim_time at 0;
        # the bridge's clock goes on from where it was)
        self._earlier_s = 0.0
        # (the clock's simulated s, perf_counter at it), for SimClock
        self._tick: tuple[float, float | None] = (0.0, None)
        self.steps = 0
        self.slipped_s = 0.0
        self.renders = 0
        self.render_s = 0.0
        self.board: tuple | None = None  # (BoardConfig, T_world_board, actor) while laid out
        # (self.clock.time_ns(), scene state) after each physics step, for pictures of an instant
        self._history: deque[tuple[int, dict]] = deque(maxlen=round(1.0 / PHYSICS_DT))
        self._wall0: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        sim = clock == "sim" or (clock == "auto" and self.rtf != 1.0)
        self.clock: Clock = SimClock(self) if sim else HOST
        """The bridge's clock on this rig (see the module docstring)."""

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def clock_s(self, sim_s: float) -> float:
        """How long ``sim_s`` simulated seconds are on :attr:`clock`."""
        return sim_s if isinstance(self.clock, SimClock) else sim_s / self.rtf

    # ------------------------------------------------------------ driver side
    @property
    def camera_names(self) -> list[str]:
        return [s.name for s in self.specs]

    def joint_state(self, arm: int) -> np.ndarray:
        """(7,) newest measured state of one arm: 6 joints (rad), gripper opening 0..1."""
        return self._state[arm]

    def set_target(self, arm: int, joint: int, value: float) -> None:
        """Drive target of one joint (rad; index 6: gripper opening 0..1)."""
        self._targets[arm][joint] = value

    def target(self, arm: int) -> np.ndarray:
        return self._targets[arm].copy()

    def render(self, camera: int, at_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(color (H, W, 3) uint8 RGB, depth (H, W) uint16 mm) of one camera.

        ``at_ns`` (:attr:`clock`'s ``time_ns``): show the scene as it was then (the exposure
        instant), from the states kept after each physics step for the last second; with
        the render process only (in-process pictures show the scene now)."""
        if self._renderer is not None:
            from gendp_rehearsal.render_process import scene_state

            with self._render_lock:
                t = time.perf_counter()
                state = self._state_at(at_ns) if at_ns is not None else None
                if state is None:
                    with self.lock:
                        state = scene_state(self.env)
                color, depth = self._renderer.render(camera, state)
                self.render_s += time.perf_counter() - t
                self.renders += 1
            return color, depth
        cam = self.cell.rig.cameras[camera]
        with self._render_lock:
            t = time.perf_counter()
            with self.lock:  # the poses of this instant into the render scene
                self.cell.scene.update_render()
            # the picture itself is taken while physics goes on (SAPIEN keeps the GIL)
            cam.take_picture()
            rgba = cam.get_picture("Color")
            pos = cam.get_picture("Position")
            self.render_s += time.perf_counter() - t
            self.renders += 1
        color = np.clip(rgba[..., :3] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        depth_m = np.where(pos[..., 3] < 1.0, -pos[..., 2], 0.0)
        depth = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
        return np.ascontiguousarray(color), depth

    def camera_truth(self, camera: int) -> tuple[np.ndarray, np.ndarray]:
        """(K (3, 3), T_world_camera (4, 4) OpenCV axes): the true intrinsics and pose."""
        cam = self.cell.rig.cameras[camera]
        with self.lock:
            K = cam.get_intrinsic_matrix().astype(np.float64)
            M = cam.get_model_matrix().astype(np.float64)
        return K, M @ OPENGL_TO_OPENCV

    def arm_bases(self) -> np.ndarray:
        """(A, 4, 4) true arm bases in the world (table) frame."""
        return np.stack([a.T_world_base for a in self.arms])

    def add_static_box(
        self, center: tuple[float, float, float], half_size: tuple[float, float, float]
    ) -> None:
        """Something fixed in the workcell (world frame, metres): the arm cannot push it."""
        from gendp_rehearsal.render_process import build_static_box

        with self.lock:
            build_static_box(self.cell.scene, center, half_size)
        if self._renderer is not None:
            self._renderer.add(f"box{time.monotonic_ns()}", "box", (center, half_size))

    def add_board(self, cfg, T_world_board: np.ndarray) -> None:
        """Lay a ChArUco board (:mod:`gendp_rehearsal.board`) on the table at ``T_world_board``."""
        from gendp_rehearsal.board import build_board

        self.remove_board()
        with self.lock:
            actor = build_board(self.cell.scene, cfg, T_world_board)
        if self._renderer is not None:
            self._renderer.add("board", "board", (cfg, np.asarray(T_world_board)))
        self.board = (cfg, np.asarray(T_world_board, dtype=np.float64), actor)

    def remove_board(self) -> None:
        if self.board is not None:
            with self.lock:
                self.cell.scene.remove_entity(self.board[2])
            if self._renderer is not None:
                self._renderer.remove("board")
            self.board = None

    def judge_end_state(self, settle_s: float = 0.4) -> dict[str, bool]:
        """The task's checks on the running scene: ``settle_s`` of simulated time (the arms
        hold their last goals), the strict end-state check, ``settle_s`` more, the check
        again (as ``Task.judge_end_state``, on this world's own clock); GenDP's looser
        criterion on the final state beside it."""
        ok = True
        for _ in range(2):
            self.wait_sim_time(self.sim_time + settle_s)
            with self.lock:
                ok = bool(self.task.success()) and ok
        with self.lock:
            gendp = bool(self.task.gendp_criterion())
        return {"strict": ok, "gendp_criterion": gendp}

    def reset(self, seed: int, split: str | None = None) -> None:
        """A new episode of the task (instance and initial poses from ``seed``), as a person
        resets the table between takes: the arms are put back at the task's home pose.
        Physics pauses meanwhile and simulated time starts again from 0. Call it between
        ``gendp-robot`` sessions (drivers built afterwards read the new state)."""
        running = self._thread is not None
        self._stop_physics()
        self.board = None  # a new scene
        if self._renderer is not None:
            self._renderer.reset(seed, split or self.env.split)
        self._history.clear()
        with self.lock:
            self.env.reset(seed, split or self.env.split)
            self.task, self.cell, self.arms = self.env.task, self.env.cell, self.env.cell.arms
            self._targets = [np.append(a.qpos(), a.gripper_opening()) for a in self.arms]
            self._state = [t.copy() for t in self._targets]
            self._earlier_s += self.sim_time
            self.steps, self.sim_time, self.slipped_s = 0, 0.0, 0.0
            self._tick = (self._earlier_s, self._tick[1])
        if running:
            self.start()

    def meta(self) -> dict:
        """The episode's sim description (task, instance, split, seed), JSON-able."""
        return self.env.meta()

    # ------------------------------------------------------------ time
    def start(self) -> None:
        if self._thread is not None:
            return
        if self._renderer is not None:
            self._renderer.wait_ready()
        self._stop.clear()
        self._wall0 = time.monotonic()
        self._tick = (self._earlier_s + self.sim_time, time.perf_counter())
        self._thread = threading.Thread(target=self._run, name="sim-physics", daemon=True)
        self._thread.start()

    def _stop_physics(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def stop(self) -> None:
        """Stop physics and the render process (the world is done)."""
        self._stop_physics()
        if self._renderer is not None:
            self._renderer.close()

    def __enter__(self) -> SimWorld:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def achieved_rtf(self) -> float:
        """Simulated seconds per wall second since :meth:`start` (slips included)."""
        if self._wall0 is None:
            return 0.0
        wall = time.monotonic() - self._wall0
        return self.sim_time / wall if wall > 0 else 0.0

    def wait_sim_time(self, t_s: float, timeout_s: float = 30.0) -> bool:
        """Block until simulated time reaches ``t_s`` (False on timeout or stop)."""
        deadline = time.monotonic() + timeout_s
        while self.sim_time < t_s:
            if self._stop.is_set() or time.monotonic() > deadline:
                return False
            time.sleep(min(0.002, max((t_s - self.sim_time) / self.rtf, 0.0005)))
        return True

    def _state_at(self, t_ns: int) -> dict | None:
        """The kept scene state of the last physics step at or before ``t_ns`` (None if
        none is kept that old or none yet)."""
        history = list(self._history)
        if not history or t_ns < history[0][0]:
            return None
        best = history[0][1]
        for when, state in history:
            if when > t_ns:
                break
            best = state
        return best

    def _step(self) -> None:
        with self.lock:
            for arm, target in zip(self.arms, self._targets):
                arm.apply_targets(target[:6], float(np.clip(target[6], 0.0, 1.0)))
                arm.compensate_gravity()
            self.cell.scene.step()
            state = [np.append(a.qpos(), a.gripper_opening()) for a in self.arms]
            self.steps += 1
            self.sim_time = self.steps * PHYSICS_DT
            self._tick = (self._earlier_s + self.sim_time, time.perf_counter())  # as _state
            if self._renderer is not None:
                from gendp_rehearsal.render_process import scene_state

                self._history.append((self.clock.time_ns(), scene_state(self.env)))
        self._state = state  # one assignment: readers see a whole snapshot

    def _run(self) -> None:
        try:
            offset = 0.0  # wall seconds lost to slips
            while not self._stop.is_set():
                due = (time.monotonic() - self._wall0 - offset) * self.rtf
                if due - self.sim_time > self.max_lag_s:
                    lag = due - self.sim_time - PHYSICS_DT
                    offset += lag / self.rtf
                    self.slipped_s += lag
                    due = self.sim_time + PHYSICS_DT
                if self.sim_time + PHYSICS_DT <= due:
                    self._step()
                    continue
                wait = (self.sim_time + PHYSICS_DT - due) / self.rtf
                time.sleep(max(wait, 0.0005))
        except BaseException as e:  # noqa: BLE001 - surfaced to whoever checks
            self.error = e
            log.exception("sim physics thread failed")
