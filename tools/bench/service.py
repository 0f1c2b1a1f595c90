"""``monoslam bench service``: end-to-end latency, highest sustained rate and memory of the
live service over loopback zenoh (``monoslam.tools.bench.service_latency``), and instead
of those several cameras at once (``service_cameras``), faults in a small
deployment (``service_faults``), frames faster than it sustains (``service_overload``),
the owner of a camera SIGKILLed (``service_takeover``) or the service stopped by a
terminal's Ctrl-C (``service_stops``)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import asdict

from monoslam.service.frontends import FRONTENDS
from monoslam.tools.bench.ab import interleaved, median_ratio
from monoslam.tools.bench.service_cameras import CamerasOptions, format_cameras, run_cameras
from monoslam.tools.bench.service_faults import FaultsOptions, format_faults, run_faults
from monoslam.tools.bench.service_latency import (
    BenchOptions,
    BenchResult,
    format_bench,
    run_bench,
)
from monoslam.tools.bench.service_overload import (
    OverloadOptions,
    format_overload,
    run_overload,
)
from monoslam.tools.bench.service_startup import StartupOptions, format_startup, run_startup
from monoslam.tools.bench.service_stops import StopsOptions, format_stops, run_stops
from monoslam.tools.bench.service_takeover import (
    TakeoverOptions,
    format_takeover,
    run_takeover,
)

NAME = "service"  # a subcommand of ``monoslam bench``
HELP = "benchmark the live service: latency at 30 Hz, highest sustained rate, memory"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = BenchOptions()
    parser.add_argument("--frontend", choices=FRONTENDS, default=d.frontend,
                        help="ekf (default) or none (the service alone)")
    parser.add_argument("--width", type=int, default=d.width, help=f"default {d.width}")
    parser.add_argument("--height", type=int, default=d.height, help=f"default {d.height}")
    parser.add_argument("--encoding", default=d.encoding, choices=("mono8", "jpeg"),
                        help="frame encoding (default mono8)")
    parser.add_argument("--latency-frames", type=int, default=d.latency_frames,
                        help=f"frames of the 30 Hz latency run (default {d.latency_frames})")
    parser.add_argument("--memory-frames", type=int, default=d.memory_frames,
                        help=f"frames received before the second RSS reading "
                             f"(default {d.memory_frames})")
    parser.add_argument("--backend", choices=("isam2", "batch", "fixed_lag"),
                        help="instead: front-end time at 30 Hz with this backend off, then on "
                             "(latency phase only, same frames, one invocation)")
    parser.add_argument("--cameras", type=int, metavar="N",
                        help="instead: N cameras at once from N publisher processes (poses "
                             "kept, tracking losses, ATE streamed vs offline per camera)")
    parser.add_argument("--alone-first", action="store_true",
                        help="with --cameras: run each camera alone first (kept-frames ratio)")
    parser.add_argument("--frames", type=int, default=None,
                        help=f"with --cameras / --overload: frames per camera (default "
                             f"{CamerasOptions().frames}); with --startup: frames run "
                             f"(default {StartupOptions().frames})")
    parser.add_argument("--drop-patterns", type=int, default=CamerasOptions().drop_patterns,
                        metavar="N",
                        help="with --cameras / --overload: offline runs on N random drop "
                             "patterns of as many frames as the service processed (the "
                             "offline ATE's spread; default "
                             f"{CamerasOptions().drop_patterns})")
    parser.add_argument("--frontend-queue", type=int, default=1, metavar="N",
                        help="with --cameras / --overload: service.frontend_queue_frames "
                             "(1: newest frame wins, the default; N: a backlog of N)")
    parser.add_argument("--startup-backlog", type=int,
                        default=CamerasOptions().startup_backlog_frames, metavar="N",
                        help="with --cameras: service.startup_backlog_frames (frames kept "
                             "in order at a camera's start; 0: off; default "
                             f"{CamerasOptions().startup_backlog_frames})")
    parser.add_argument("--worker-warmup", type=int,
                        default=CamerasOptions().worker_warmup_frames, metavar="N",
                        help="with --cameras: service.worker_warmup_frames (0: off; default "
                             f"{CamerasOptions().worker_warmup_frames})")
    parser.add_argument("--tx-queue", type=int, default=CamerasOptions().tx_queue_batches,
                        metavar="N",
                        help="with --cameras: service.zenoh.tx_queue_batches (0: zenoh's "
                             f"own, 2; default {CamerasOptions().tx_queue_batches})")
    parser.add_argument("--workers", choices=("process", "thread"), default="process",
                        help="where the front ends run (default process)")
    parser.add_argument("--latency-only", action="store_true",
                        help="only the 30 Hz latency phase")
    parser.add_argument("--faults", action="store_true",
                        help="instead: publisher / instance / router killed in a small "
                             "deployment; recovery times and frame accounting")
    parser.add_argument("--instances", type=int, default=FaultsOptions().instances,
                        help="with --faults: service instances (and cameras), 2 to 5 "
                             f"(default {FaultsOptions().instances})")
    parser.add_argument("--faults-frontend", choices=("none", "ekf"), default="none",
                        help="with --faults: the instances' front end (default none: the "
                             "service alone; ekf: 320x240 cameras with keyframe maps)")
    parser.add_argument("--max-cameras", type=int, default=0, metavar="N",
                        help="with --faults: cameras per instance at most (default: the "
                             "service's, 8)")
    parser.add_argument("--takeover", action="store_true",
                        help="instead: the instance owning a camera SIGKILLed, --runs times "
                             "(time to the other instance's next valid pose, relocalised or "
                             "new map, distance to the owner's trajectory)")
    parser.add_argument("--runs", type=int, default=TakeoverOptions().runs,
                        help=f"with --takeover: kills (default {TakeoverOptions().runs})")
    parser.add_argument("--stops", type=int, metavar="N",
                        help="instead: SIGINT to serve's process group (a terminal's "
                             "Ctrl-C) N times: time until every process is gone, exit code, "
                             "tracebacks in the log")
    parser.add_argument("--overload", action="store_true",
                        help="instead: the highest sustained rate, then a sequence published "
                             "at twice it (poses, drops, tracking losses, re-initialisations, "
                             "ATE vs offline)")
    parser.add_argument("--startup", action="store_true",
                        help="instead: a camera worker's first frames in a fresh process, "
                             "then a second front end in it (per-frame stage times; with "
                             "--frames, --keyframe-map, --worker-warmup)")
    parser.add_argument("--viewer", action="store_true",
                        help="instead: latency at 30 Hz without, then with a `monoslam view` "
                             "client (map 2 Hz and annotated 5 Hz published in both runs)")
    parser.add_argument("--keyframe-map", action="store_true",
                        help="instead: latency at 30 Hz with each camera's keyframe map off, "
                             "then on (keyframe_map.enabled), interleaved --repeats times")
    parser.add_argument("--repeats", type=int, default=2,
                        help="off/on pairs of --viewer / --keyframe-map (default 2)")
    parser.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")


def _or_default(value: int | None, default: int) -> int:
    """A command-line value shared by several benches, or this bench's default."""
    return default if value is None else value


def _report(text: str, numbers: object, json_path: str | None) -> int:
    """Print the summary; also write the numbers as JSON when asked."""
    print(text)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(numbers, f, indent=2)
    return 0


def _faults(args: argparse.Namespace) -> int:
    faults = run_faults(FaultsOptions(frontend=args.faults_frontend, instances=args.instances,
                                      max_cameras=args.max_cameras))
    return _report(format_faults(faults), asdict(faults), args.json)


def _takeover(args: argparse.Namespace) -> int:
    result = run_takeover(TakeoverOptions(runs=args.runs))
    return _report(format_takeover(result), asdict(result), args.json)


def _stops(args: argparse.Namespace) -> int:
    result = run_stops(StopsOptions(stops=args.stops))
    return _report(format_stops(result), asdict(result), args.json)


def _startup(args: argparse.Namespace) -> int:
    start = run_startup(StartupOptions(
        frames=_or_default(args.frames, StartupOptions().frames),
        width=args.width, height=args.height, keyframe_map=args.keyframe_map,
        warmup_frames=args.worker_warmup))
    return _report(format_startup(start), asdict(start), args.json)


def _cameras(args: argparse.Namespace) -> int:
    cams = run_cameras(CamerasOptions(
        cameras=args.cameras, frames=_or_default(args.frames, CamerasOptions().frames),
        width=args.width, height=args.height,
        frontend=args.frontend, workers=args.workers, alone_first=args.alone_first,
        drop_patterns=args.drop_patterns, frontend_queue_frames=args.frontend_queue,
        startup_backlog_frames=args.startup_backlog,
        worker_warmup_frames=args.worker_warmup, tx_queue_batches=args.tx_queue))
    return _report(format_cameras(cams), asdict(cams), args.json)


def _overload(args: argparse.Namespace) -> int:
    over = run_overload(OverloadOptions(
        frames=_or_default(args.frames, OverloadOptions().frames), width=args.width,
        height=args.height, workers=args.workers,
        drop_patterns=args.drop_patterns, frontend_queue_frames=args.frontend_queue))
    return _report(format_overload(over), asdict(over), args.json)


def _latency(args: argparse.Namespace) -> int:
    """The default phases: latency at 30 Hz, the highest sustained rate, memory."""
    result = run_bench(BenchOptions(
        frontend=args.frontend, width=args.width, height=args.height, encoding=args.encoding,
        latency_frames=args.latency_frames, memory_frames=args.memory_frames,
        workers=args.workers, latency_only=args.latency_only,
    ))
    return _report(format_bench(result), asdict(result), args.json)


def _latency_runs(args: argparse.Namespace, switch: str, states: tuple[str, str],
                  repeats: int) -> list[tuple[str, BenchResult]]:
    """Latency runs (30 Hz phase only, same frames) with ``BenchOptions.<switch>`` set to
    each of ``states`` in turn, interleaved ``repeats`` times (:mod:`ab`)."""
    def one(state: str) -> BenchResult:
        return run_bench(BenchOptions(
            frontend=args.frontend, width=args.width, height=args.height,
            encoding=args.encoding, latency_frames=args.latency_frames, latency_only=True,
            **{switch: state}))

    return interleaved(one, states, repeats)


def _ratios(runs: list[tuple[str, BenchResult]], on: str = "on", off: str = "off") -> str:
    fe = median_ratio(runs, lambda r: r.frontend_ms_median, on, off)
    e2e = median_ratio(runs, lambda r: r.latency_ms_median, on, off)
    return f"  ratio on/off (medians over the runs): front end {fe:.3f}, end-to-end {e2e:.3f}"


def _backend_on_off(args: argparse.Namespace) -> int:
    """The issue-5 check: the live backend must not slow the front end (within 10%)."""
    runs = _latency_runs(args, "backend", ("none", args.backend), 1)
    print(f"front end at 30 Hz, {args.latency_frames} frames {args.width}x{args.height}")
    for kind, r in runs:
        print(f"  backend {kind:9s} front end median {r.frontend_ms_median:.2f} ms, "
              f"p99 {r.frontend_ms_p99:.2f} ms; end-to-end median {r.latency_ms_median:.2f} ms")
    print(_ratios(runs, on=args.backend, off="none"))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({k: asdict(v) for k, v in runs}, f, indent=2)
    return 0


def _keyframe_map_on_off(args: argparse.Namespace) -> int:
    """Issue 12 in the service: the keyframe map (its worker process per camera) must
    keep the camera's per-frame time bounded (same frames, interleaved off/on)."""
    runs = _latency_runs(args, "keyframe_map", ("off", "on"), args.repeats)
    print(f"service at 30 Hz, {args.latency_frames} frames {args.width}x{args.height}, "
          f"keyframe map off/on interleaved x{args.repeats}")
    for state, r in runs:
        print(f"  map {state:3s} front end median {r.frontend_ms_median:.2f} ms, "
              f"p99 {r.frontend_ms_p99:.2f} ms; end-to-end median {r.latency_ms_median:.2f} "
              f"ms, p99 {r.latency_ms_p99:.2f} ms over {r.latency_poses} poses")
        if r.keyframe_map:
            kmap = r.keyframe_map.get("keyframe_map") or {}
            print(f"    keyframes {kmap.get('keyframes')}, points {kmap.get('points')}, "
                  f"dropped {kmap.get('keyframes_dropped')}, relocalisations "
                  f"{r.keyframe_map.get('relocalisations')}, loops "
                  f"{r.keyframe_map.get('loops_closed')}")
    print(_ratios(runs))
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{"keyframe_map": s, **asdict(r)} for s, r in runs], f, indent=2)
    return 0


def _viewer_on_off(args: argparse.Namespace) -> int:
    """Issue 10: a connected viewer must not slow the service (same frames, one
    invocation, viewer off then on)."""
    runs = _latency_runs(args, "viewer", ("off", "on"), args.repeats)
    print(f"service at 30 Hz, {args.latency_frames} frames {args.width}x{args.height}, "
          f"map 2 Hz and annotated 5 Hz published, viewer off/on interleaved x{args.repeats}")
    for state, r in runs:
        viewer = (f"; viewer CPU {1e3 * r.viewer_cpu_s / max(r.latency_poses, 1):.2f} ms "
                  "per pose" if state == "on" else "")
        print(f"  viewer {state:3s} front end median {r.frontend_ms_median:.2f} ms, "
              f"p99 {r.frontend_ms_p99:.2f} ms; end-to-end median {r.latency_ms_median:.2f} "
              f"ms, p99 {r.latency_ms_p99:.2f} ms over {r.latency_poses} poses{viewer}")
        if r.viewer_summary:
            print(f"    {r.viewer_summary}")
    print(_ratios(runs))
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{"viewer": s, **asdict(r)} for s, r in runs], f, indent=2)
    return 0


# The "instead:" flags, first match wins (in this order; --keyframe-map also sets the
# keyframe map of --startup); none: the default latency phases.
MODES: tuple[tuple[str, Callable[[argparse.Namespace], int]], ...] = (
    ("faults", _faults),
    ("takeover", _takeover),
    ("stops", _stops),
    ("startup", _startup),
    ("cameras", _cameras),
    ("overload", _overload),
    ("backend", _backend_on_off),
    ("viewer", _viewer_on_off),
    ("keyframe_map", _keyframe_map_on_off),
)


def run(args: argparse.Namespace) -> int:
    mode = next((m for flag, m in MODES if getattr(args, flag)), _latency)
    return mode(args)
