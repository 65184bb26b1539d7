"""Run ``gendp-robot``'s own commands on the simulated rig, in this process.

:meth:`Rehearsal.robot` calls :func:`gendp_robot.cli.main` unchanged; for the length of
the call its two hardware seams point at the rig: the hardware factory (real drivers or
fakes: here the SAPIEN-backed ones) and the keyboard (the scripted operator's). Prompts
(``calibrate-grippers``) go to the operator's hands.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

from gendp_robot.config import RobotConfig
from gendp_robot.hardware import Hardware

from gendp_rehearsal.operator import ScriptedOperator
from gendp_rehearsal.rig import SimRig
from gendp_rehearsal.world import SimWorld

TOUCH_TIP_OFFSET_M = 0.0325
"""The touching tip: the finger pads' ends, half a pad length (65 mm) beyond their middle."""


class Rehearsal:
    """A :class:`SimWorld` running, its :class:`SimRig`, and the files of the rig in
    ``workdir`` (``robot.yaml``, ``calibration.yaml``, ``episodes.zarr``)."""

    def __init__(self, world: SimWorld, workdir: Path, fps: int = 30, **rig_kw) -> None:
        self.world = world
        self.rig = SimRig(world, **rig_kw)
        self.workdir = Path(workdir)
        self.config_path = self.rig.write_files(self.workdir, fps=fps)
        self.operator: ScriptedOperator | None = None
        self.hardware: Hardware | None = None

    def config(self) -> RobotConfig:
        return RobotConfig.load(self.config_path)

    def _hardware(self, args, cfg: RobotConfig) -> Hardware:
        hw = self.rig.hardware(cfg)
        self.hardware = hw
        self.operator = ScriptedOperator(self.rig, cfg, hw.fake_network)
        return hw

    @contextlib.contextmanager
    def _seams(self) -> Iterator[None]:
        import gendp_robot.cli as robot_cli
        import gendp_robot.clock as robot_clock
        import gendp_robot.keys as robot_keys

        saved_hw, saved_keys = robot_cli._hardware, robot_keys.KeyReader
        saved_signals = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGUSR1)}
        robot_cli._hardware = self._hardware
        robot_keys.KeyReader = lambda: self.operator.keys  # noqa: E731 - the operator's
        saved_clock = robot_clock.install(self.world.clock)  # simulated time unless rtf 1
        try:
            yield
        finally:
            robot_clock.install(saved_clock)
            robot_cli._hardware, robot_keys.KeyReader = saved_hw, saved_keys
            for s, h in saved_signals.items():
                signal.signal(s, h)

    def robot(self, argv: list[str], before_run=None) -> int:
        """``gendp-robot --config robot.yaml ARGV...`` on the rig. ``before_run(operator)``
        is called once the operator's hands exist (the command's hardware is built) —
        pass the operator script to start there, e.g. ``lambda op: op.teleop()``."""
        from gendp_robot import cli as robot_cli

        if argv and argv[0] == "calibrate" and (self.world.board is None or "--out" not in argv):
            # it would overwrite the workcell's true calibration.yaml (arm bases in the
            # table frame) with board-frame cameras, or with nothing
            print(
                "gendp-rehearsal: `calibrate` needs a board in the scene and --out "
                "(Rehearsal.calibrate_cameras does both)",
                file=sys.stderr,
            )
            return 2
        started = []

        def hw_then_script(args, cfg):
            hw = self._hardware(args, cfg)
            if before_run is not None and not started:
                started.append(True)
                before_run(self.operator)
            return hw

        with self._seams():
            if before_run is not None:
                robot_cli._hardware = hw_then_script
            tip = float(argv[argv.index("--tip-offset-m") + 1]) if "--tip-offset-m" in argv else 0.0

            def prompt(*a):  # calibrate-grippers: (arm, state); touch points: (name, k, point)
                if len(a) == 2:
                    return self.operator.prompt(*a)
                return self.operator.touch(*a, tip_offset_m=tip)

            return robot_cli.main(["--config", str(self.config_path), *argv], prompt=prompt)

    def record_episodes(
        self,
        task: str,
        seeds: list[int],
        split: str | None = None,
        duration_s: float = 120.0,
        pace: float = 1.5,
    ) -> list[dict]:
        """One ``gendp-robot record`` session per seed: the world reset to that episode, the
        operator's ceremony, the expert recorded, ``s`` / ``f`` by the end state, ``q``.
        ``pace``: the operator plays the expert that many times slower than its script.

        The episodes go to the config's episode store (``source: teleop``); which sim
        episode each one was is appended to ``sim_episodes.jsonl`` beside robot.yaml
        (episode id, seed, split, instance, the operator's verdict, milestones).
        """
        from gendp_protocols.episodes import EpisodeStore

        store_path = self.config().episode_store
        out = []
        for seed in seeds:
            self.world.reset(seed, split)
            before = {e.meta.get("episode_id") for e in EpisodeStore(store_path).episodes()}
            argv = ["record", "--task", task, "--duration", str(duration_s)]
            rc = self.robot(argv, before_run=lambda op: op.teleop(after="q", pace=pace))
            take = self.operator.take
            new = [e for e in EpisodeStore(store_path, mode="r").episodes()]
            new = [e for e in new if e.meta.get("episode_id") not in before]
            row = {
                "rc": rc,
                "episode_id": new[0].meta["episode_id"] if new else None,
                "length": new[0].length if new else 0,
                "success": take.success,
                "milestones": sorted(take.reached),
                "operator_error": None if take.error is None else repr(take.error),
                **self.world.meta(),
            }
            with open(self.workdir / "sim_episodes.jsonl", "a") as f:
                f.write(json.dumps(row, default=str) + "\n")
            out.append(row)
        return out

    def calibrate_cameras(
        self,
        corner_xy: tuple[float, float] = (-0.26, 0.15),
        touch_points: int = 0,
        tip_offset_m: float = TOUCH_TIP_OFFSET_M,
    ) -> dict:
        """``gendp-robot calibrate`` with a ChArUco board laid on the table (first corner at
        ``corner_xy``), into ``calibration_board.yaml``; each camera's estimated pose
        against the true one, in the board frame: position error (mm), rotation error
        (degrees), reprojection RMS (px), corners. ``touch_points``: also each arm's base
        from that many touched corners (``--touch-points``, the operator at the leaders),
        against the true base. The board is taken away afterwards."""
        import numpy as np
        from gendp_robot.calibration import Calibration

        from gendp_rehearsal.board import T_world_board_on_table, rehearsal_board

        cfg_board = rehearsal_board()
        board_json = self.workdir / "board.json"
        board_json.write_text(cfg_board.model_dump_json())
        T_world_board = T_world_board_on_table(corner_xy)
        out = self.workdir / "calibration_board.yaml"
        self.world.add_board(cfg_board, T_world_board)
        try:
            argv = ["calibrate", "--board", str(board_json), "--out", str(out)]
            if touch_points:
                argv += ["--touch-points", str(touch_points), "--tip-offset-m", str(tip_offset_m)]
            rc = self.robot(argv)
        finally:
            self.world.remove_board()
        result: dict = {"rc": rc, "file": str(out), "cameras": {}}
        if not out.exists():
            return result
        cal = Calibration.load(out)
        for i, name in enumerate(self.world.camera_names):
            if name not in cal.cameras:
                result["cameras"][name] = None  # board not found
                continue
            est = np.asarray(cal.cameras[name].T_world_camera)  # world = board frame
            _, T_world_camera = self.world.camera_truth(i)
            true = np.linalg.inv(T_world_board) @ T_world_camera
            R = est[:3, :3].T @ true[:3, :3]
            angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
            result["cameras"][name] = {
                "position_error_mm": float(np.linalg.norm(est[:3, 3] - true[:3, 3]) * 1e3),
                "rotation_error_deg": angle,
                "reprojection_rms_px": cal.cameras[name].reprojection_rms_px,
                "corners": cal.cameras[name].corners,
            }
        if touch_points:
            result["arm_bases"] = {}
            bases = self.world.arm_bases()
            for i, name in enumerate(self.rig.arm_names):
                est = np.asarray(cal.arm_bases[name])
                true = np.linalg.inv(T_world_board) @ bases[i]
                R = est[:3, :3].T @ true[:3, :3]
                angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
                result["arm_bases"][name] = {
                    "position_error_mm": float(np.linalg.norm(est[:3, 3] - true[:3, 3]) * 1e3),
                    "rotation_error_deg": angle,
                }
        with open(self.workdir / "calibration_board_errors.json", "w") as f:
            json.dump(result, f, indent=2)
        return result
