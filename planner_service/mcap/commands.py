"""The MCAP commands: `replay` (a log through a running service) and `make-demo-log` (a demo log to try it).

`planner_service.cli` registers them through `add_mcap_commands`; the mcap libraries are imported only when one
of these commands runs.
"""

from __future__ import annotations

import argparse
import json
import sys

from planner_service.mcap.topics import EGO_TOPIC, SKEW_TOLERANCE_S


def _check_extra() -> None:
    """A clear exit where the `mcap` extra is not installed, before any work."""
    try:
        import mcap  # noqa: F401
        import mcap_protobuf  # noqa: F401
        import foxglove_schemas_protobuf  # noqa: F401
    except ImportError as exc:
        raise SystemExit(f"{exc.name} is not installed: pip install 'planner-service[mcap]'") from None


def _replay(args: argparse.Namespace) -> int:
    _check_extra()
    from planner_service.mcap.logio import LogError
    from planner_service.mcap.replay import replay
    from planner_service.mcap.topics import camera_topics

    try:
        summary = replay(args.log, args.url, args.out, cameras=camera_topics(args.camera), ego_topic=args.ego_topic,
                         tolerance_s=args.tolerance_s, seed=args.seed, rate=args.rate,
                         with_inputs=args.with_inputs, vehicle=args.vehicle, token=args.token,
                         timeout_ms=args.timeout_ms, explain=args.explain,
                         progress=not args.no_progress and sys.stderr.isatty())
    except (LogError, ValueError) as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"out": args.out, **summary}))
    return 0


def _make_demo_log(args: argparse.Namespace) -> int:
    _check_extra()
    from planner_service.mcap.demo_log import make_demo_log

    ticks = make_demo_log(args.out, args.seconds, args.seed, args.width, args.height)
    print(json.dumps({"out": args.out, "ticks": ticks}))
    return 0


def add_mcap_commands(command) -> None:
    """Adds the MCAP commands through `command(name, help, handler) -> ArgumentParser` (the CLI's own)."""
    p = command("replay", "replay an MCAP log's cameras through a running service; write the plans as MCAP",
                _replay)
    p.add_argument("log", metavar="LOG.mcap", help="six camera topics (foxglove.CompressedImage or ROS 2 "
                   "sensor_msgs/CompressedImage) and an ego-state topic")
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the service's base URL (default: %(default)s)")
    p.add_argument("--out", required=True, metavar="PLANS.mcap", help="the plans, timings and log, on the log's clock")
    p.add_argument("--camera", action="append", default=[], metavar="CAMERA=/topic",
                   help="map a camera to a topic (repeatable; default /cam/CAMERA/compressed)")
    p.add_argument("--ego-topic", default=EGO_TOPIC, help="JSON ego-state topic (default: %(default)s)")
    p.add_argument("--tolerance-s", type=float, default=SKEW_TOLERANCE_S,
                   help="camera skew one tick accepts, seconds (default: %(default)s)")
    p.add_argument("--seed", type=int, default=None,
                   help="tick k is planned with seed SEED + k (default: the service draws one)")
    p.add_argument("--rate", type=float, default=0.0,
                   help="1: real time, 2: twice as fast, 0: as fast as the service answers (default: %(default)s)")
    p.add_argument("--with-inputs", action="store_true", help="copy the cameras and ego states into the output")
    p.add_argument("--explain", action="store_true", help="ask for the attention shares (/planner/explain)")
    p.add_argument("--vehicle", default="replay", help="vehicle id of the streaming session (default: %(default)s)")
    p.add_argument("--token", default=None, help="bearer token, if the service wants one (default: none)")
    p.add_argument("--timeout-ms", type=float, default=5000.0,
                   help="each plan's deadline (default: %(default)s; a loaded CPU needs slack)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (there is none unless stderr is a "
                   "terminal)")

    p = command("make-demo-log", "write a demo-world drive as a vehicle would record it (MCAP) to try replay",
                _make_demo_log)
    p.add_argument("out", metavar="OUT.mcap", help="the log: six camera topics and /ego/state")
    p.add_argument("--seconds", type=float, default=20.0, help="log length (default: %(default)s)")
    p.add_argument("--seed", type=int, default=3_000_000, help="the world's seed (default: %(default)s, drive's)")
    p.add_argument("--width", type=int, default=1920, help="camera image width (default: %(default)s)")
    p.add_argument("--height", type=int, default=1080, help="camera image height (default: %(default)s)")
