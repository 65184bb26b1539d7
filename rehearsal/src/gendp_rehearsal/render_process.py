"""Camera pictures taken in a child process, so rendering never holds this one's GIL.

SAPIEN's ``take_picture`` keeps the GIL for the whole render (about 13 ms at 64x48, 100
ms at 640x480 on lavapipe): in the bridge's process every render would stall its 50 Hz
control loop and the physics thread for that long. The child builds the same episode
(task, split, seed: the scene is a pure function of them) with render only; for each
picture the parent sends the state that moves (each arm's joint positions, each dynamic
body's pose), the child poses its copy, renders and sends the picture back. Waiting on
the pipe releases the GIL.
"""

from __future__ import annotations

import multiprocessing as mp
import threading

import numpy as np


def _dynamic_entities(scene):
    import sapien

    return [
        e
        for e in scene.get_entities()
        if e.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent) is not None
        and e.find_component_by_type(sapien.physx.PhysxArticulationLinkComponent) is None
    ]


def scene_state(env) -> dict:
    """What moves: arm joint positions (A, 8) and dynamic body poses (N, 7) [p, q wxyz]."""
    cell = env.cell
    qpos = np.stack([a.articulation.get_qpos() for a in cell.arms])
    poses = []
    for e in _dynamic_entities(cell.scene):
        p = e.get_pose()
        poses.append(np.concatenate([p.p, p.q]))
    return {"qpos": qpos, "poses": np.array(poses, dtype=np.float32).reshape(-1, 7)}


def _child(conn, task: str, split: str, seed: int, width: int, height: int, specs) -> None:
    import sapien
    from gendp_sim.env import SimEnv

    env = SimEnv(task, width, height, render=True, cameras=specs)
    env.reset(seed, split)
    extras: dict[str, object] = {}
    conn.send(("ready", None))
    while True:
        msg = conn.recv()
        kind = msg[0]
        if kind == "stop":
            return
        try:
            if kind == "render":
                _, camera, state = msg
                cell = env.cell
                for arm, q in zip(cell.arms, state["qpos"]):
                    arm.articulation.set_qpos(q)
                for e, p in zip(_dynamic_entities(cell.scene), state["poses"]):
                    e.set_pose(sapien.Pose(p[:3], p[3:]))
                cell.scene.update_render()
                cam = cell.rig.cameras[camera]
                cam.take_picture()
                rgba = cam.get_picture("Color")
                pos = cam.get_picture("Position")
                color = np.clip(rgba[..., :3] * 255.0 + 0.5, 0, 255).astype(np.uint8)
                depth_m = np.where(pos[..., 3] < 1.0, -pos[..., 2], 0.0)
                depth = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
                conn.send(("ok", (color, depth)))
            elif kind == "reset":
                _, seed, split = msg
                env.reset(seed, split)
                extras.clear()
                conn.send(("ok", None))
            elif kind == "add":  # a static extra: ("add", name, builder name, args)
                _, name, builder, args = msg
                from gendp_rehearsal import board as board_mod

                if builder == "board":
                    extras[name] = board_mod.build_board(env.cell.scene, *args)
                elif builder == "box":
                    extras[name] = build_static_box(env.cell.scene, *args)
                conn.send(("ok", None))
            elif kind == "remove":
                _, name = msg
                entity = extras.pop(name, None)
                if entity is not None:
                    env.cell.scene.remove_entity(entity)
                conn.send(("ok", None))
        except Exception as e:  # noqa: BLE001 - reported to the parent
            conn.send(("error", repr(e)))


def build_static_box(scene, center, half_size, name: str = "fixed_box"):
    import sapien

    b = scene.create_actor_builder()
    b.add_box_collision(half_size=list(half_size))
    b.add_box_visual(half_size=list(half_size))
    actor = b.build_static(name=name)
    actor.set_pose(sapien.Pose(list(center)))
    return actor


class RenderProcess:
    """The child (see the module docstring); one request at a time."""

    def __init__(self, task: str, split: str, seed: int, width: int, height: int, specs) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(
            target=_child,
            args=(child, task, split, seed, width, height, list(specs)),
            name="sim-render",
            daemon=True,
        )
        self.proc.start()
        self._lock = threading.Lock()
        self._ready = False

    def wait_ready(self, timeout_s: float = 300.0) -> None:
        if self._ready:
            return
        if not self._conn.poll(timeout_s):
            raise TimeoutError(f"render process not ready within {timeout_s} s")
        kind, _ = self._conn.recv()
        if kind != "ready":
            raise RuntimeError(f"render process: {kind}")
        self._ready = True

    def _call(self, *msg):
        with self._lock:
            self.wait_ready()
            self._conn.send(msg)
            kind, value = self._conn.recv()
        if kind == "error":
            raise RuntimeError(f"render process: {value}")
        return value

    def render(self, camera: int, state: dict) -> tuple[np.ndarray, np.ndarray]:
        return self._call("render", camera, state)

    def reset(self, seed: int, split: str) -> None:
        self._call("reset", seed, split)

    def add(self, name: str, builder: str, args: tuple) -> None:
        self._call("add", name, builder, args)

    def remove(self, name: str) -> None:
        self._call("remove", name)

    def close(self) -> None:
        try:
            with self._lock:
                self._conn.send(("stop",))
        except (OSError, BrokenPipeError):
            pass
        self.proc.join(5.0)
        if self.proc.is_alive():
            self.proc.kill()
