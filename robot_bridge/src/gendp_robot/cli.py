"""``gendp-robot``: calibrate, record, replay, run, check (``--fake`` for the fake hardware)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
from gendp_client.scheduling import EXECUTION_MODES

from gendp_robot import clock
from gendp_robot.config import RobotConfig, fake_config

log = logging.getLogger("gendp_robot")


def _config(args: argparse.Namespace) -> RobotConfig:
    if args.config is not None:
        return RobotConfig.load(args.config)
    if args.fake:
        return fake_config()
    raise SystemExit("--config is required (or --fake for the fake hardware)")


def _hardware(args: argparse.Namespace, cfg: RobotConfig):
    from gendp_robot.hardware import fake_hardware, real_hardware

    if args.fake:
        bus = {"latency_timer_ms": args.fake_latency_timer_ms}
        return fake_hardware(cfg, replay=getattr(args, "replay", None), bus=bus)
    return real_hardware(cfg)


def cmd_check(args: argparse.Namespace) -> int:
    from gendp_robot.check import format_report, run_check

    cfg = _config(args)
    report = run_check(_hardware(args, cfg), seconds=args.seconds, out_json=args.json)
    print(format_report(report))
    return 1 if report["failures"] else 0


def cmd_record(args: argparse.Namespace) -> int:
    from gendp_protocols.episodes import EpisodeStore

    from gendp_robot.estop import EStop
    from gendp_robot.keys import KeyReader
    from gendp_robot.teleop import TeleopRecorder

    cfg = _config(args)
    hw = _hardware(args, cfg)
    estop = EStop()
    estop.install_signal_handlers()
    keys = KeyReader()
    if not keys.start():
        log.warning("stdin is not a terminal: no keyboard control (use --duration)")
    cams, rig = hw.cameras(), hw.arms()
    cams.start()
    rig.connect()
    store = EpisodeStore(args.store or cfg.episode_store)
    print("keys: s start/stop (success), f stop as failed, d discard, x e-stop, q quit")
    rec = TeleopRecorder(cfg, rig, cams, store, keys, estop, hw.T_world_base(), task=args.task)
    try:
        summary = rec.run(args.duration, autostart=args.autostart)
    finally:
        keys.stop()
        cams.stop()
        rig.close()
    print(f"finished {summary.finished}, discarded {summary.discarded}, {summary.steps} steps")
    return 0


def _check_replay_store(cfg: RobotConfig, store_path: Path) -> None:
    from gendp_protocols.episodes import EpisodeStore

    from gendp_robot.names import check_camera_names

    episodes = EpisodeStore(store_path, mode="r").episodes()
    if not episodes:
        raise ValueError(f"--replay {store_path}: no finished episode in the store")
    check_camera_names(
        [c.name for c in cfg.cameras], list(episodes[0].cameras), f"store {store_path}"
    )


def cmd_run(args: argparse.Namespace) -> int:
    from gendp_client.policy_client import PolicyClient
    from gendp_client.session import SessionConfig, open_session

    from gendp_robot.estop import EStop
    from gendp_robot.keys import KeyReader
    from gendp_robot.runner import PolicyRunner

    cfg = _config(args)
    if args.execution is not None:
        cfg.control.scheduler_mode = args.execution
    if args.replay is not None:
        _check_replay_store(cfg, args.replay)
    hw = _hardware(args, cfg)
    estop = EStop()
    estop.install_signal_handlers()
    keys = KeyReader()
    keys.start()
    session_cfg = cfg.zenoh or SessionConfig.from_env()
    if args.connect:
        session_cfg = session_cfg.model_copy(update={"connect": args.connect})
    cams, rig = hw.cameras(), hw.arms()
    cams.start()
    rig.connect(leaders=False)
    import threading

    def watch_keys() -> None:
        # x / space: safe stop; pressed again while it runs: hard stop
        while not estop.hard:
            key = keys.get()
            if key in ("x", " "):
                estop.trigger(f"key {key!r}")
            clock.sleep(0.02)

    threading.Thread(target=watch_keys, daemon=True).start()
    session = open_session(session_cfg)
    client = PolicyClient(session, cfg.robot_id, accept_action_spaces=["joint_pos", "ee_pose"])
    client.now_ns = clock.time_ns  # arrivals on the capture clock (the delay estimate)
    try:
        runner = PolicyRunner(cfg, rig, cams, client, hw.T_world_base(), estop)
        summary = runner.run(args.duration, connect_timeout_s=args.connect_timeout)
    finally:
        client.close()
        session.close()
        keys.stop()
        cams.stop()
        rig.close()
    print(
        f"server {summary.server.server_id}: {summary.observations} observations, "
        f"{summary.chunks_received} chunks ({summary.chunks_admitted} admitted), "
        f"{summary.executed_ticks} executed ticks"
    )
    print(f"refusals/holds: {summary.refusals}")
    if summary.tail_ticks:
        print(f"ticks on a chunk's tail (the next chunk late): {summary.tail_ticks}")
    if summary.latency_ms:
        lat = summary.latency_ms
        print(f"frame -> chunk: p50 {lat['p50']:.0f} ms, p90 {lat['p90']:.0f} ms")
    if summary.frame_age_ms:
        age = summary.frame_age_ms
        print(f"frame age at publish: p50 {age['p50']:.0f} ms, p90 {age['p90']:.0f} ms")
    if summary.prefixes is not None:
        pre = summary.prefixes
        print(
            f"{summary.execution}: {pre['sent']} requests with a committed prefix (mean "
            f"{pre['committed_steps']:.1f} actions, delay estimate {pre['delay_estimate_ms']:.0f}"
            f" ms); {pre['chunks_with_prefix']} chunks conditioned on one"
        )
    print(f"control loop: {summary.timing.line()}")
    if summary.stale_camera_skips:
        print(f"observations not sent (stale camera): {summary.stale_camera_skips}")
    if summary.hardware_fault:
        print(f"STOPPED by a servo hardware error: {summary.hardware_fault}")
    if estop.triggered:
        kind = "hard stop" if estop.hard else "safe stop"
        print(f"{kind}: {estop.reason}; torque {'off' if summary.torque_disabled else 'ON'}")
    if args.json is not None:
        out = summary.to_json()
        out["stop"] = None if not estop.triggered else {"hard": estop.hard, "reason": estop.reason}
        args.json.write_text(json.dumps(out, indent=2))
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from gendp_protocols.episodes import EpisodeStore

    from gendp_robot.estop import EStop
    from gendp_robot.replay import replay_actions
    from gendp_robot.runner import build_executor

    cfg = _config(args)
    hw = _hardware(args, cfg)
    store = EpisodeStore(args.store or cfg.episode_store, mode="r")
    info = store.info(args.episode)
    actions = store.actions(args.episode).astype(np.float64)
    dt = 1.0 / float(info.meta.get("record_hz", cfg.control.rate_hz / cfg.control.record_every))
    estop = EStop()
    estop.install_signal_handlers()
    rig = hw.arms()
    rig.connect(leaders=False)
    ex = build_executor(cfg, rig, hw.T_world_base(), estop, expiry_s=None)
    ex.start()
    try:
        states, _ = replay_actions(ex, actions, dt, approach_s=args.approach_s)
    finally:
        ex.stop()
        rig.close()
    err = np.abs(states - actions).max(axis=0)
    print(f"replayed episode {args.episode}: {len(actions)} steps at {1 / dt:.1f} Hz")
    print(f"max |state - action| per joint: {np.round(err, 4).tolist()}")
    print(f"refusals/holds: {ex.refusals.snapshot()}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    import cv2

    from gendp_robot.calibration import (
        BoardConfig,
        Calibration,
        CameraExtrinsics,
        default_arm_bases,
        detect_board,
        draw_detection,
        estimate_camera_pose,
        timestamp,
    )

    cfg = _config(args)
    hw = _hardware(args, cfg)
    board_cfg = (
        BoardConfig.model_validate_json(Path(args.board).read_text())
        if args.board
        else BoardConfig()
    )
    board = board_cfg.board()
    out = Path(args.out or cfg.calibration_file or "calibration.yaml")
    png_dir = out.parent / (out.stem + "_detections")
    png_dir.mkdir(parents=True, exist_ok=True)
    T_world_board = np.eye(4)
    cal = Calibration(created=timestamp(), board=board_cfg, T_world_board=T_world_board.tolist())
    cams = hw.cameras()
    cams.start()
    failed = []
    try:
        for cap in cams.captures:
            frame = cap.latest()
            det = detect_board(frame.color, board)
            if det is None:
                failed.append(cap.name)
                cv2.imwrite(str(png_dir / f"{cap.name}.png"), frame.color[..., ::-1])
                print(f"{cap.name}: board not found (image in {png_dir / (cap.name + '.png')})")
                continue
            K, dist = cap.intrinsics.K, cap.intrinsics.dist
            T_board_cam, rms = estimate_camera_pose(det, K, dist)
            label = f"{cap.name}: {len(det.ids)} corners, reprojection RMS {rms:.3f} px"
            drawn = draw_detection(
                frame.color, det, K, dist, T_board_cam, 2 * board_cfg.square_m, label
            )
            cv2.imwrite(str(png_dir / f"{cap.name}.png"), drawn[..., ::-1])
            cal.cameras[cap.name] = CameraExtrinsics(
                serial=cap.config.serial,
                K=K.tolist(),
                dist=np.asarray(dist).tolist(),
                T_world_camera=(T_world_board @ T_board_cam).tolist(),
                reprojection_rms_px=rms,
                corners=len(det.ids),
            )
            print(f"{cap.name}: {len(det.ids)} corners, reprojection RMS {rms:.3f} px")
    finally:
        cams.stop()
    previous = Calibration.load(out) if out.exists() else None
    names = [a.name for a in cfg.arms]
    bases = previous.arm_bases if previous and previous.arm_bases else None
    cal.arm_bases = bases or {k: v.tolist() for k, v in default_arm_bases(names).items()}
    if args.touch_points:
        failed += _touch_arm_bases(args, cfg, hw, board_cfg, T_world_board, cal)
    cal.save(out)
    print(f"wrote {out} and detection images in {png_dir}")
    return 1 if failed else 0


def _touch_arm_bases(args, cfg, hw, board_cfg, T_world_board, cal) -> list[str]:
    """Measured arm bases into ``cal.arm_bases``; the arms whose residual is too large."""
    from gendp_robot.touch_calibration import (
        LeaderMirror,
        board_touch_points,
        terminal_touch_prompt,
        touch_arm_base,
    )

    points = board_touch_points(board_cfg, T_world_board, args.touch_points)
    prompt = args.prompt or terminal_touch_prompt
    refused = []
    rig = hw.arms()
    rig.connect()
    try:
        with LeaderMirror(cfg, rig):
            for i, a in enumerate(cfg.arms):
                res = touch_arm_base(rig, i, a.name, points, prompt, args.tip_offset_m)
                mm = res.residual_m * 1000
                if mm > args.max_residual_mm:
                    refused.append(a.name)
                    print(
                        f"{a.name}: base refused, touch residual {mm:.1f} mm > "
                        f"{args.max_residual_mm} mm (kept the previous base; touch again, "
                        "tip exactly on each corner)"
                    )
                    continue
                cal.arm_bases[a.name] = res.T_world_base.tolist()
                print(f"{a.name}: base from {len(points)} touch points, residual {mm:.1f} mm")
    finally:
        rig.close()
    return refused


def cmd_calibrate_grippers(args: argparse.Namespace) -> int:
    from gendp_robot.gripper_calibration import calibrate_grippers, terminal_prompt

    cfg = _config(args)
    out = args.out or args.config
    if out is None:
        raise SystemExit("calibrate-grippers: give --out (or --config, which it updates)")
    hw = _hardware(args, cfg)
    rig = hw.arms()
    rig.connect()
    try:
        new = calibrate_grippers(cfg, rig, args.prompt or terminal_prompt, args.sample_s)
    finally:
        rig.close()
    new.dump(out)
    for a in new.arms:
        print(
            f"{a.name}: puppet open {a.puppet_gripper.open_rad:.4f} closed "
            f"{a.puppet_gripper.closed_rad:.4f} rad; leader "
            + (
                f"open {a.leader_gripper.open_rad:.4f} closed {a.leader_gripper.closed_rad:.4f} rad"
                if a.leader is not None
                else "none"
            )
        )
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None, prompt=None) -> int:
    p = argparse.ArgumentParser(prog="gendp-robot", description=__doc__)
    p.add_argument("--config", type=Path, help="robot YAML (cameras, arms, safety)")
    p.add_argument("--fake", action="store_true", help="fake RealSense and Dynamixel")
    p.add_argument(
        "--fake-latency-timer-ms",
        type=float,
        default=1.0,
        help="with --fake: the fake U2D2's FTDI latency timer (16 = an unconfigured adapter)",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("check", help="devices, settings, camera rate, control-loop jitter")
    c.add_argument("--seconds", type=float, default=3.0)
    c.add_argument("--json", type=Path, help="also write the report as JSON")
    c.set_defaults(fn=cmd_check)

    r = sub.add_parser("record", help="teleoperated recording into the episode store")
    r.add_argument("--store", type=Path)
    r.add_argument("--task", default="")
    r.add_argument("--duration", type=float, help="stop after this many seconds")
    r.add_argument(
        "--autostart",
        action="store_true",
        help="start an episode at once; finish it (success unknown) when --duration ends",
    )
    r.set_defaults(fn=cmd_record)

    x = sub.add_parser("run", help="execute a policy server's chunks")
    x.add_argument("--connect", nargs="*", help="zenoh endpoints, e.g. tcp/10.0.0.2:7447")
    x.add_argument("--duration", type=float)
    x.add_argument("--connect-timeout", type=float, default=30.0)
    x.add_argument("--replay", type=Path, help="with --fake: cameras replay this episode store")
    x.add_argument("--json", type=Path, help="also write the run's summary as JSON")
    x.add_argument(
        "--execution",
        choices=EXECUTION_MODES,
        help="how chunks are executed (default: the config's control.scheduler_mode); rtc / "
        "inpaint send the committed prefix with each request (real-time chunking) and need a "
        "server started with that --prefix-mode",
    )
    x.set_defaults(fn=cmd_run)

    y = sub.add_parser("replay", help="replay a recorded episode's actions on the puppets")
    y.add_argument("--store", type=Path)
    y.add_argument("--episode", type=int, required=True)
    y.add_argument("--approach-s", type=float, default=2.0, help="slow move to the first pose")
    y.set_defaults(fn=cmd_replay)

    k = sub.add_parser("calibrate", help="ChArUco camera extrinsics")
    k.add_argument("--out", type=Path)
    k.add_argument("--board", type=Path, help="board JSON (squares_x, squares_y, square_m, ...)")
    k.add_argument(
        "--touch-points",
        type=int,
        default=0,
        help="also measure each arm's base: touch this many board corners (3..8) with the tip",
    )
    k.add_argument("--tip-offset-m", type=float, default=0.0, help="tip beyond the pad middle")
    k.add_argument("--max-residual-mm", type=float, default=5.0)
    k.set_defaults(fn=cmd_calibrate)

    g = sub.add_parser(
        "calibrate-grippers", help="measure leader / puppet gripper open and closed angles"
    )
    g.add_argument("--out", type=Path, help="robot YAML to write (default: --config)")
    g.add_argument("--sample-s", type=float, default=1.0)
    g.set_defaults(fn=cmd_calibrate_grippers)

    args = p.parse_args(argv)
    args.prompt = prompt
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from gendp_robot.arms.arm import ServoSetupError
    from gendp_robot.names import CameraNameMismatch

    try:
        return int(args.fn(args) or 0)
    except (CameraNameMismatch, ServoSetupError) as e:
        print(f"gendp-robot {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
