"""``monoslam bench frontend``: per-frame cost of the front end, with a feature-budget
scaling table; ``monoslam bench consistency``: camera NEES of the whole front end."""

from __future__ import annotations

import argparse
import json
import sys

from monoslam.tools.config import add_config_arguments, config_from_args

NAME = "bench"
HELP = ("benchmarks: frontend (ms per frame), consistency (NEES), service (latency, rate, "
        "memory), backend (iSAM2 per keyframe), keyframe-map (relocalisation query, cost)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from monoslam.tools.commands import _bench_backend, _bench_keyframe_map, _bench_service

    sub = parser.add_subparsers(dest="what", metavar="WHAT")
    sub.required = True
    for name, help_text in (("frontend", "ms per frame by stage and by feature budget"),
                            ("consistency", "camera NEES of the whole front end vs truth")):
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_config_arguments(p)
        p.add_argument("--frames", type=int, default=150 if name == "frontend" else 200,
                       help="synthetic frames")
        p.add_argument("--size", default="640x480" if name == "frontend" else "320x240",
                       help="image size WxH")
        p.add_argument("--budgets", default="25,50,100,200",
                       help="comma-separated feature budgets for the scaling table")
        p.add_argument("--noise", type=float, default=3.0,
                       help="pixel noise std of the consistency run")
        p.add_argument("--json", action="store_true", help="print JSON")
        p.set_defaults(_bench=_frontend_or_consistency)
    for name, module in (("service", _bench_service), ("backend", _bench_backend),
                         ("keyframe-map", _bench_keyframe_map)):
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_bench=module.run)


def run(args: argparse.Namespace) -> int:
    return int(args._bench(args))


def _frontend_or_consistency(args: argparse.Namespace) -> int:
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
