"""``monoslam demo``: a synthetic camera, the service and a watching client over loopback
zenoh; prints ATE, frames in/out, drops and latency at the end."""

from __future__ import annotations

import argparse
import sys

from monoslam.tools.demo import DemoOptions, run_demo
from monoslam.tools.io.synth import SynthOptions

NAME = "demo"
HELP = "end-to-end live demo over loopback zenoh on a built-in synthetic sequence"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DemoOptions().synth
    parser.add_argument("--frames", type=int, default=d.frames, help=f"default {d.frames}")
    parser.add_argument("--width", type=int, default=d.width, help=f"default {d.width}")
    parser.add_argument("--height", type=int, default=d.height, help=f"default {d.height}")
    parser.add_argument("--fps", type=float, default=d.fps, help=f"default {d.fps:g}")
    parser.add_argument("--motion", default=d.motion, help=f"default {d.motion}")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"default {d.seed}")
    parser.add_argument("--supersample", type=int, default=d.supersample,
                        help=f"renderer anti-aliasing, default {d.supersample}")
    parser.add_argument("--out", metavar="DIR", help="keep logs and trajectories here "
                        "(default: a new temporary folder)")


def run(args: argparse.Namespace) -> int:
    try:
        sequence = SynthOptions(frames=args.frames, width=args.width, height=args.height,
                                fps=args.fps, motion=args.motion, seed=args.seed,
                                supersample=args.supersample)
    except ValueError as exc:
        raise ValueError(f"demo: {exc}") from exc
    result = run_demo(DemoOptions(synth=sequence, out_dir=args.out), out=sys.stdout)
    if not result.ok:
        raise RuntimeError(f"the demo failed (exit codes {result.exit_codes}, "
                           f"{result.poses_streamed} poses); see the logs in {result.out_dir}")
    return 0
