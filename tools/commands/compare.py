"""``monoslam compare DATASET``: EKF alone vs EKF + iSAM2 vs EKF + batch BA on the same
frames (the library is ``monoslam.tools.compare``; the figure ``monoslam.tools.compare_plot``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from monoslam.tools.bag_args import groundtruth_from_args
from monoslam.tools.compare import ALL_METHODS, compare_dataset, format_table, public
from monoslam.tools.compare_plot import plot_compare
from monoslam.tools.config import config_from_args
from monoslam.tools.dataset_args import (
    add_dataset_arguments,
    find_target_file,
    require_dataset,
)

NAME = "compare"
HELP = "EKF alone vs EKF + iSAM2 vs EKF + batch BA on one dataset: ATE, RPE, time"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", metavar="OUT.png",
                        help="trajectories over the ground truth, accuracy vs computation")
    parser.add_argument("--rerun", metavar="FILE.rrd",
                        help="record each method's trajectory and per-frame error against "
                             "the ground truth (Sim(3)-aligned) for Rerun; needs "
                             "monoslam[viewer]")
    parser.add_argument("--sweep", action="store_true",
                        help="repeat over feature budgets and keyframe intervals")
    parser.add_argument("--methods", default="ekf,isam2,batch",
                        help="comma-separated subset of ekf,isam2,batch,fixed_lag,loop,map_ba,"
                             "live_optimised,live_isam2 (loop: the keyframe map's optimised "
                             "keyframes; map_ba: batch BA over the map's keyframes and points; "
                             "live_optimised: the causal optimised pose the service streams; "
                             "live_isam2: each keyframe's pose as iSAM2 had it right after "
                             "its update, the causal form of isam2)")
    parser.add_argument("--budgets", default="15,25,40",
                        help="feature budgets of --sweep (frontend.map.target_measured)")
    parser.add_argument("--intervals", default="5,10,20",
                        help="keyframe intervals of --sweep, frames")


def _ints(text: str, flag: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise ValueError(f"{flag}: expected comma-separated integers, got {text!r}") from exc
    if not values or min(values) < 1:
        raise ValueError(f"{flag}: expected positive integers, got {text!r}")
    return values


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if config is None:
        return 0
    require_dataset(args)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    unknown = sorted(set(methods) - set(ALL_METHODS))
    if unknown or not methods:
        raise ValueError(f"--methods: {unknown or args.methods!r} not in {list(ALL_METHODS)}")
    result = compare_dataset(
        args.dataset, config, camera_path=args.calibration, max_frames=args.max_frames,
        fps=args.fps, topic=args.topic, groundtruth=groundtruth_from_args(args, None),
        target_path=find_target_file(args), seed=args.seed, sweep=args.sweep,
        budgets=_ints(args.budgets, "--budgets"),
        intervals=_ints(args.intervals, "--intervals"), methods=methods)
    if args.plot:
        # The dataset's name, not its path: plots are shared (and committed in the results).
        name = Path(args.dataset.rstrip("/")).name
        plot_compare(result, args.plot, title=f"monoslam compare {name}")
    if args.rerun:
        from monoslam.tools.io.rerun_log.offline import record_comparison

        record_comparison(args.rerun, result.get("_trajectories", {}),
                          result.get("_groundtruth"))
    if args.json:
        print(json.dumps(public(result), indent=2))
    else:
        print(format_table(result))
    for path in (args.plot, args.rerun):
        if path:
            print(f"wrote {path}", file=sys.stderr)
    return 0
