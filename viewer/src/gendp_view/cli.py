"""``gendp-view``: watch a robot live, or replay a stored episode, in rerun.

Examples::

    gendp-view --robot aloha-1 --connect tcp/10.0.0.5:7447            # spawn a viewer
    gendp-view --robot aloha-1 --connect tcp/10.0.0.5:7447 --save run.rrd
    gendp-view --robot aloha-1 --connect-viewer rerun+http://laptop:9876/proxy
    gendp-view --episode data/demos.zarr:3 --save ep3.rrd
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from gendp_client.session import SessionConfig
from gendp_protocols.keys import DEFAULT_PREFIX, Keys

from gendp_view.sinks import Sink, open_recording
from gendp_view.view_logger import ViewLogger


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gendp-view", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--robot", help="robot id to watch live over zenoh")
    what.add_argument("--episode", metavar="STORE:INDEX", help="replay a stored episode")
    z = p.add_argument_group("zenoh (live view)")
    z.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)",
    )
    z.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (repeatable)",
    )
    z.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh mode (default: GENDP_ZENOH_MODE or peer)",
    )
    z.add_argument(
        "--multicast",
        action="store_true",
        help="find the robot by multicast scouting (same LAN, no --connect needed)",
    )
    z.add_argument("--prefix", default=DEFAULT_PREFIX, help="key expression prefix")
    z.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: until Ctrl-C)",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--spawn", action="store_true", help="start a local rerun viewer (default)")
    out.add_argument(
        "--connect-viewer",
        metavar="ADDR",
        help="send to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    out.add_argument("--save", metavar="FILE.rrd", help="write an .rrd file (no screen needed)")
    p.add_argument(
        "--screenshot",
        metavar="FILE.png",
        default=None,
        help="with --save: afterwards render the .rrd to a PNG (headless viewer)",
    )
    p.add_argument(
        "--jpeg-quality",
        type=int,
        default=None,
        metavar="Q",
        help="JPEG-compress colour images (1-100) before sending/saving",
    )
    p.add_argument(
        "--action-space",
        choices=("joint_pos", "ee_pose"),
        default=None,
        help="episode replay: action space if the episode does not record it",
    )
    return p


def sink_from_args(args: argparse.Namespace) -> Sink:
    if args.save:
        return Sink("save", args.save)
    if args.connect_viewer:
        return Sink("connect", args.connect_viewer)
    return Sink("spawn")


def session_config_from_args(args: argparse.Namespace) -> SessionConfig:
    """``GENDP_ZENOH_*`` settings (as every GenDP process reads them), then the flags."""
    cfg = SessionConfig.from_env()
    update: dict[str, object] = {}
    if args.mode:
        update["mode"] = args.mode
    if args.connect:
        update["connect"] = args.connect
    if args.listen:
        update["listen"] = args.listen
        update.setdefault("connect", [])
    if args.multicast:
        update["multicast_scouting"] = True
        update.setdefault("connect", [])
    return SessionConfig.model_validate({**cfg.model_dump(), **update})


def run_live(args: argparse.Namespace, logger: ViewLogger) -> int:
    from gendp_client.session import open_session

    from gendp_view.live import LiveView

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(session_config_from_args(args))
    try:
        view = LiveView(session, args.robot, logger, keys=Keys(args.prefix))
        keys = ", ".join(view.key_exprs.values())
        print(f"gendp-view: subscribed to {keys}", flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            stop.wait(0.1)
        view.close()
        print(
            f"gendp-view: received {view.slots.received}, logged {view.logged}, "
            f"dropped (superseded) {view.slots.dropped}, bad {view.decode_errors}",
            flush=True,
        )
    finally:
        session.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.jpeg_quality is not None and not 1 <= args.jpeg_quality <= 100:
        print("gendp-view: --jpeg-quality must be within 1..100", file=sys.stderr)
        return 2
    if args.screenshot and not args.save:
        print("gendp-view: --screenshot needs --save FILE.rrd", file=sys.stderr)
        return 2
    rc = _run(args, sink_from_args(args))
    if rc == 0 and args.screenshot:
        from gendp_view.screenshot import screenshot_rrd

        print(f"gendp-view: wrote {screenshot_rrd(args.save, args.screenshot)}", flush=True)
    return rc


def _run(args: argparse.Namespace, sink: Sink) -> int:
    if args.episode:
        from gendp_view.episode import parse_episode_ref, replay_episode

        try:
            store, index = parse_episode_ref(args.episode)
        except ValueError as e:
            print(f"gendp-view: {e}", file=sys.stderr)
            return 2
        rec = open_recording(sink, f"episode {store.name}:{index}")
        try:
            n = replay_episode(ViewLogger(rec, args.jpeg_quality), store, index, args.action_space)
        except (ValueError, FileNotFoundError) as e:
            print(f"gendp-view: {e}", file=sys.stderr)
            return 2
        finally:
            rec.disconnect()
        print(f"gendp-view: replayed {n} steps of {store}:{index}", flush=True)
        return 0
    rec = open_recording(sink, f"live {args.robot}")
    try:
        return run_live(args, ViewLogger(rec, args.jpeg_quality))
    finally:
        rec.flush()
        rec.disconnect()


if __name__ == "__main__":
    sys.exit(main())
