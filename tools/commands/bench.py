"""``monoslam bench frontend``: per-frame cost of the front end, with a feature-budget
scaling table; ``monoslam bench consistency``: camera NEES of the whole front end."""

from __future__ import annotations

import argparse
import json
import sys

from monoslam.tools.config import add_config_arguments, config_from_args

NAME = "bench"
HELP = "benchmark the front end: ms per frame by stage and feature budget, or its NEES"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=["frontend", "consistency"],
                        help="frontend: ms per frame; consistency: camera NEES vs truth")
    add_config_arguments(parser)
    parser.add_argument("--frames", type=int, default=150, help="synthetic frames")
    parser.add_argument("--size", default="640x480", help="image size WxH")
    parser.add_argument("--budgets", default="25,50,100,200",
                        help="comma-separated feature budgets for the scaling table")
    parser.add_argument("--noise", type=float, default=3.0,
                        help="pixel noise std of the consistency run")
    parser.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    from monoslam.tools.bench_frontend import bench_frontend, format_bench

    config = config_from_args(args)
    if config is None:
        return 0
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
        budgets = tuple(int(v) for v in args.budgets.split(",") if v)
    except ValueError as exc:
        raise ValueError(f"--size WxH and --budgets N,N,...: {exc}") from exc
    if args.what == "consistency":
        from monoslam.tools.bench_consistency import camera_nees, format_nees

        nees = camera_nees(config.frontend, noise_sigma=args.noise, frames=args.frames,
                           width=width, height=height)
        print(json.dumps(nees, indent=2) if args.json else format_nees(nees))
        return 0
    result = bench_frontend(config.frontend, budgets, args.frames, width, height,
                            progress=sys.stderr.isatty())
    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return 0
