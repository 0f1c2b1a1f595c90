"""``monoslam bench keyframe-map``: relocalisation query time with a map of K keyframes
(``--query DATASET``), the front end's ms per frame with the map off, inline and in its
worker process (``--live DATASET``), a saved map reloaded (``--saved-map DATASET``),
relocalisation after black frames (``--dark DATASET``)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from monoslam.tools.config import add_config_arguments, config_from_args

NAME = "keyframe-map"  # a subcommand of ``monoslam bench``
HELP = "benchmark the keyframe map: relocalisation query ms, front-end cost of the map"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--query", metavar="DATASET",
                        help="build a map from DATASET's ground-truth poses and time queries")
    parser.add_argument("--keyframes", type=int, default=200, help="keyframes of --query")
    parser.add_argument("--queries", type=int, default=50, help="queries of --query")
    parser.add_argument("--live", metavar="DATASET",
                        help="front-end ms per frame on DATASET: map off / inline / process")
    parser.add_argument("--saved-map", metavar="DATASET",
                        help="run DATASET saving its map, run it again loading the map; ATE of "
                             "the second run in the first run's frame")
    parser.add_argument("--dark", metavar="DATASET",
                        help="DATASET with black frames (synth --kidnap / --blackout), map off "
                             "and on: relocalised frame, pose error there, re-inits, ATE")
    parser.add_argument("--map-file", default="keyframe-map-bench.map",
                        help="where --saved-map writes the map")
    parser.add_argument("--max-frames", type=int, help="frames read from the datasets")
    parser.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    from monoslam.tools.bench_keyframe_map import (
        bench_dark,
        bench_live,
        bench_query,
        bench_saved_map,
        format_bench,
    )

    config = config_from_args(args)
    if config is None:
        return 0
    if not (args.query or args.live or args.saved_map or args.dark):
        raise ValueError("give --query, --live, --saved-map and/or --dark DATASET")
    if args.keyframes < 2 or args.queries < 1:
        raise ValueError("--keyframes must be >= 2 and --queries >= 1")
    result: dict[str, Any] = {}
    if args.query:
        result["query"] = bench_query(config.keyframe_map, args.query, args.keyframes,
                                      args.queries, args.max_frames)
    if args.live:
        result["live"] = bench_live(config, args.live, args.max_frames)
    if args.saved_map:
        result["saved_map"] = bench_saved_map(config, args.saved_map, args.map_file,
                                              args.max_frames)
    if args.dark:
        result["dark"] = bench_dark(config, args.dark, args.max_frames)
    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return 0
