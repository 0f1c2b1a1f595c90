"""``monoslam run DATASET``: the EKF front end over a dataset, offline."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.service.trajectory import write_tum
from monoslam.tools.bag_args import (
    add_out_bag_argument,
    check_out_bag,
    groundtruth_from_args,
    write_out_bag,
)
from monoslam.tools.config import config_from_args
from monoslam.tools.dataset_args import (
    add_dataset_arguments,
    add_keyframe_map_arguments,
    find_target_file,
    keyframe_map_enabled,
    require_dataset,
)
from monoslam.tools.offline import OfflineRun

log = logging.getLogger(__name__)

NAME = "run"
HELP = "run the EKF MonoSLAM front end over a dataset and summarise (ATE where GT exists)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset_arguments(parser)
    parser.add_argument("--skip-bad", action="store_true", help="skip unreadable frames")
    parser.add_argument("--out", metavar="TRAJ.txt", help="write the trajectory (TUM)")
    parser.add_argument("--out-corrected", metavar="TRAJ.txt",
                        help="write the loop-corrected trajectory (TUM; keyframe map, when a "
                             "loop was closed)")
    parser.add_argument("--timings", metavar="FILE.csv",
                        help="write one row per processed frame: frame,ms,features_in_state,"
                             "features_measured,cpu_ms (ms: the front end's wall time of that "
                             "frame, with the keyframe map on including any wait for the map "
                             "worker's full queue, which an offline run makes to stay "
                             "reproducible; cpu_ms: its thread's CPU time, which neither that "
                             "wait nor other processes on the machine inflate)")
    parser.add_argument("--video", metavar="OUT.mp4", help="write an annotated video")
    parser.add_argument("--video-fps", type=float, default=30.0, help="frame rate of --video")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--rerun", metavar="FILE.rrd",
                        help="record the run for Rerun (image, features, map, trajectory, "
                             "ground truth aligned as eval does, error); needs monoslam[viewer]")
    add_out_bag_argument(parser)
    add_keyframe_map_arguments(parser)


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines of a run summary."""

    def num(key: str, fmt: str) -> str:
        v = summary.get(key)
        return "n/a" if v is None else format(v, fmt)

    lines = [
        f"frames               {summary['frames']} (skipped {summary['frames_skipped']})",
        f"tracked fraction     {num('tracked_fraction', '.3f')}"
        f"  (lost frames {summary['lost_frames']}, re-initialisations "
        f"{summary['reinitialisations']})",
        f"ms per frame         median {num('ms_per_frame_median', '.2f')}"
        f"  p99 {num('ms_per_frame_p99', '.2f')}  ({num('fps', '.1f')} fps)",
        f"features             in state {num('features_in_state_mean', '.1f')}"
        f"  measured per frame {num('features_measured_mean', '.1f')}",
    ]
    if summary.get("ate_rmse_m") is not None:
        lines.append(
            f"ATE sim3 RMSE        {num('ate_rmse_m', '.4f')} m"
            f"  ({num('ate_percent_of_path', '.2f')} % of {num('path_length_m', '.3f')} m path,"
            f" scale {num('scale', '.4f')}, {summary['associated_poses']} poses)"
        )
    if summary.get("ate_se3_rmse_m") is not None:
        lines.append(f"ATE se3 RMSE         {num('ate_se3_rmse_m', '.4f')} m (metric, no scale)")
    kmap = summary.get("keyframe_map")
    if kmap:
        lines.append(
            f"keyframe map         {kmap['keyframes']} keyframes, {kmap['points']} points;"
            f" relocalisations {summary['relocalisations']}, loops closed "
            f"{summary['loops_closed']}")
    if summary.get("ate_corrected_rmse_m") is not None:
        lines.append(f"ATE loop-corrected   {num('ate_corrected_rmse_m', '.4f')} m (sim3)")
    return "\n".join(lines)


def check_output_paths(args: argparse.Namespace) -> None:
    """Refuse an output whose directory does not exist before the run, not after it
    (when the results would be lost)."""
    for flag in ("out", "out_corrected", "timings", "video", "rerun", "save_map"):
        value = getattr(args, flag, None)
        if value is None:
            continue
        folder = Path(value).parent
        if not folder.is_dir():
            raise ValueError(f"--{flag.replace('_', '-')} {value}: directory {folder} "
                             f"does not exist")


TIMINGS_HEADER = "frame,ms,features_in_state,features_measured,cpu_ms"


def write_timings(path: str | Path, result: OfflineRun) -> None:
    """One CSV row per processed frame (``result.estimates`` and ``result.ms_per_frame``
    are aligned): frame index, front-end milliseconds (wall), features in the state,
    features measured, the front end thread's CPU milliseconds (``Estimate.timing_ms``
    "cpu"; empty where the estimate has none). On a shared machine the wall time of a frame
    grows with the load (the keyframe map's worker process included); the CPU time is the
    front end's own cost, so cost against state size is read from it."""
    rows = [TIMINGS_HEADER]
    for estimate, ms in zip(result.estimates, result.ms_per_frame):
        cpu_ms = estimate.timing_ms.get("cpu")
        rows.append(f"{estimate.frame_index},{ms:.3f},{estimate.n_features_in_state},"
                    f"{estimate.n_measured},{'' if cpu_ms is None else f'{cpu_ms:.3f}'}")
    Path(path).write_text("\n".join(rows) + "\n")


def run(args: argparse.Namespace) -> int:
    from monoslam.tools.io.datasets import open_dataset
    from monoslam.tools.offline import (
        finish_keyframe_map,
        load_target,
        open_keyframe_map,
        run_frontend,
        summarise,
    )

    config = config_from_args(args)
    if config is None:
        return 0
    require_dataset(args)
    check_output_paths(args)
    check_out_bag(args)
    dataset = open_dataset(args.dataset, camera_path=args.calibration, fps=args.fps,
                           skip_bad=args.skip_bad, max_frames=args.max_frames,
                           topic=args.topic)
    groundtruth = groundtruth_from_args(args, dataset.groundtruth)
    found = find_target_file(args)
    target = load_target(found) if found else None
    writer = None
    recorder = None
    callbacks: list[Any] = []
    if args.rerun:
        from monoslam.tools.io.rerun_log.offline import OfflineRecorder

        recorder = OfflineRecorder(args.rerun, dataset.camera)
        callbacks.append(recorder)
    if args.video:
        from monoslam.tools.io.visualize import AnnotatedVideoWriter, render_annotated

        writer = AnnotatedVideoWriter(args.video, args.video_fps)
        history: list[np.ndarray] = []

        def write_video(estimate: Any, gray: np.ndarray) -> None:
            history.append(estimate.T_w_c[:3, 3].copy())
            writer.write(render_annotated(gray, estimate, dataset.camera, np.array(history)))

        callbacks.append(write_video)

    def on_estimate(estimate: Any, gray: np.ndarray) -> None:
        for callback in callbacks:
            callback(estimate, gray)

    relocaliser = (open_keyframe_map(dataset.camera, config.keyframe_map, args.load_map)
                   if keyframe_map_enabled(args, config) else None)
    try:
        result: OfflineRun = run_frontend(dataset, config.frontend, target=target,
                                          seed=args.seed, progress=sys.stderr.isatty(),
                                          on_estimate=on_estimate if callbacks else None,
                                          relocaliser=relocaliser)
        if relocaliser is not None:
            finish_keyframe_map(result, relocaliser, args.save_map)
            relocaliser = None
    finally:
        if writer is not None:
            writer.close()
        if recorder is not None:
            recorder.finish(groundtruth, align="se3" if target is not None else "sim3")
        if relocaliser is not None:
            relocaliser.close()
    if not result.estimates:
        raise ValueError("no frame was processed")
    written: list[str] = []
    if args.out:
        write_tum(args.out, result.trajectory)
        written.append(args.out)
    if args.timings:
        write_timings(args.timings, result)
        written.append(args.timings)
    corrected = None
    if args.out_corrected or args.out_bag:
        from monoslam.tools.offline import corrected_trajectories

        corrected = corrected_trajectories(result)  # computed once: summarise reuses it
    if args.out_corrected:
        assert corrected is not None
        best = corrected.get("map_ba", corrected.get("loop"))
        if best is None:
            log.warning("--out-corrected: no loop was closed, nothing corrected; %s not "
                        "written", args.out_corrected)
        else:
            write_tum(args.out_corrected, best)
            written.append(args.out_corrected)
    bag = write_out_bag(args, result, corrected)
    written.extend(str(p) for p in (bag,) if p is not None)
    written.extend(p for p in (args.video, args.rerun, args.save_map) if p)
    summary = summarise(result, groundtruth, corrected)
    summary["dataset"] = str(args.dataset)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    for path in written:
        print(f"wrote {path}", file=sys.stderr)
    return 0
