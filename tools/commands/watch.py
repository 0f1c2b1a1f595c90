"""``monoslam watch``: live pose/status lines from a running service; records the streamed
trajectory as TUM (``--out``) and/or a rosbag2 (``--out-bag``)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType

from monoslam.service.session import add_session_arguments, settings_from_args
from monoslam.tools.live.watch import watch
from monoslam.tools.renamed_flags import add_renamed_flag

NAME = "watch"
HELP = "print live pose and status of a running service; record the streamed trajectory"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera", default="*", help="camera name (default: all, '*')")
    parser.add_argument("--out", metavar="TRAJ.txt",
                        help="write the streamed poses as TUM on exit ({camera} is replaced; "
                             "with several cameras and no {camera}, the name is appended)")
    parser.add_argument("--out-bag", metavar="OUT",
                        help="record poses, optimised poses, map points and status as a "
                             "rosbag2 folder (MCAP storage) for ROS 2 tools and Foxglove")
    add_renamed_flag(parser, "--record", "--out TRAJ.txt (TUM) or --out-bag OUT (rosbag2)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--poses", type=int, metavar="N", help="stop after N poses")
    parser.add_argument("--optimised", action="store_true",
                        help="also take the optimised pose stream (.../pose_optimised: the "
                             "newest optimised keyframe plus the EKF's motion since): its "
                             "source and keyframe age on each line, and with --out recorded "
                             "beside the poses (traj.txt -> traj_optimised.txt)")
    parser.add_argument("--key-prefix", default="monoslam", help="key prefix (default monoslam)")
    add_session_arguments(parser)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    interrupted = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        interrupted.set()
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = watch(settings_from_args(args), stop, camera=args.camera,
                       key_prefix=args.key_prefix, record=args.out, record_bag=args.out_bag,
                       duration_s=args.duration, max_poses=args.poses, out=sys.stdout,
                       optimised=args.optimised)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    for path in result.written:
        print(f"wrote {path}", file=sys.stderr)
    if result.poses:
        return 0
    key = f"{args.key_prefix}/{args.camera}/pose"
    what = "nothing arrived" if not result.received_any else "messages arrived but no pose"
    when = (" until interrupted" if interrupted.is_set() else
            f" within {args.duration:g} s" if args.duration is not None else "")
    unwritten = " nothing recorded;" if (args.out or args.out_bag) else ""
    print(f"monoslam watch: error: {what} on {key}{when} ({result.link});{unwritten} is "
          "`monoslam serve` running with a camera publishing?", file=sys.stderr)
    return 130 if interrupted.is_set() else 1
