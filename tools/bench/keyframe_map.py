"""Benchmarks of the keyframe map behind ``monoslam bench keyframe-map``.

- ``bench_query``: a map of up to K keyframes built from a dataset's frames at their
  ground-truth poses (evenly spaced frames, no EKF), then ``relocalise`` timed on frames
  between the keyframes: query ms (median, p99; wall and CPU time of the process, since
  the machines are shared), how many were relocalised and their position error against
  the truth.
- ``bench_live``: the front end's ms per frame over a dataset with the map off, inline (in
  the front end's thread) and in its worker process, in one invocation (ratios matter:
  the machine is shared).
- ``bench_saved_map``: a run that saves its map, then a run that loads it; the second run's
  ATE in the saved map's frame.
- ``bench_dark``: a sequence with black frames (``monoslam synth --kidnap`` or
  ``--blackout``) run with the map off and on: where the filter relocalised after the light
  returned, the pose error at that frame (the run's trajectory aligned to the truth by a
  Sim(3) fitted on the frames before the dark of the EKF map in use then),
  re-initialisations, ATE, with each run's tracked fraction, frames scored and state at
  the end (the two ATE rows are over the frames each run scored, in its own alignment).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any

import numpy as np
from monoslam.backends.mapping.config import KeyframeMapConfig
from monoslam.backends.smoother.keyframes import rotation_angle_deg
from monoslam.filters.estimate import TrackingState
from monoslam.tools.config import Config, add_config_arguments, config_from_args
from monoslam.tools.io.dataset_base import InMemorySequence


def dataset_frames(dataset: Any) -> list[Any]:
    """Every frame of a dataset, decoded once (cached on the dataset object)."""
    cached = getattr(dataset, "_bench_frames", None)
    if cached is None:
        cached = list(dataset)
        dataset._bench_frames = cached
    return list(cached)


def bench_query(config: KeyframeMapConfig, dataset_path: str, keyframes: int = 200,
                queries: int = 50, max_frames: int | None = None) -> dict[str, Any]:
    from monoslam.backends.mapping.engine import MapEngine
    from monoslam.backends.mapping.keyframe_map import KeyframeInput
    from monoslam.tools.io.datasets import open_dataset

    dataset = open_dataset(dataset_path, max_frames=max_frames)
    gt = dataset.groundtruth
    if gt is None:
        raise ValueError(f"{dataset_path}: the query benchmark needs ground truth")
    stamps = np.array([f.timestamp_s for f in dataset_frames(dataset)])
    near = np.clip(np.searchsorted(gt.stamps_s, stamps), 1, len(gt) - 1)
    near = np.where(np.abs(gt.stamps_s[near - 1] - stamps) < np.abs(gt.stamps_s[near] - stamps),
                    near - 1, near)
    has_gt = np.abs(gt.stamps_s[near] - stamps) < 0.02
    all_poses = gt.poses()
    frames = [f for f, ok in zip(dataset_frames(dataset), has_gt) if ok]
    poses = all_poses[near[has_gt]]
    n = len(frames)
    kf_idx = set(np.linspace(0, n - 1, min(keyframes, n)).round().astype(int).tolist())
    engine = MapEngine(dataset.camera, dataclasses.replace(config, worker="inline",
                                                           max_keyframes=max(keyframes, 2),
                                                           cull_redundancy=0.0))
    t0 = time.perf_counter()
    for i in sorted(kf_idx):
        f = frames[i]
        engine.add(KeyframeInput(f.index, f.timestamp_s, poses[i], f.gray,
                                 np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)),
                                 np.zeros(0)))
    build_s = time.perf_counter() - t0
    others = [i for i in range(n) if i not in kf_idx] or list(range(n))
    picks = np.array(others)[np.linspace(0, len(others) - 1, min(queries, len(others)))
                             .round().astype(int)]
    ms, cpu_ms, errors, found = [], [], [], 0
    for i in picks:
        f = frames[int(i)]
        t, c = time.perf_counter(), time.process_time()
        result = engine.relocalise(f.gray, f.timestamp_s)
        ms.append((time.perf_counter() - t) * 1e3)
        cpu_ms.append((time.process_time() - c) * 1e3)
        if result is not None:
            found += 1
            errors.append(float(np.linalg.norm(result.T_w_c[:3, 3] - poses[int(i)][:3, 3])))
    return {
        "keyframes": len(engine.map), "points": len(engine.map.points),
        "build_s": build_s, "queries": len(picks), "relocalised": found,
        "query_ms_median": float(np.median(ms)), "query_ms_p99": float(np.percentile(ms, 99)),
        "query_cpu_ms_median": float(np.median(cpu_ms)),
        "query_cpu_ms_p99": float(np.percentile(cpu_ms, 99)),
        "position_error_m_median": float(np.median(errors)) if errors else None,
        "position_error_m_max": float(np.max(errors)) if errors else None,
        "size": f"{dataset.camera.width}x{dataset.camera.height}",
    }


def bench_live(config: Config, dataset_path: str, max_frames: int | None = None
               ) -> dict[str, Any]:
    """Front-end ms per frame with the map off, inline and in its process (one run each,
    same frames, decoded once beforehand)."""
    from monoslam.tools.io.datasets import open_dataset
    from monoslam.tools.offline import finish_keyframe_map, open_keyframe_map, run_frontend

    dataset = open_dataset(dataset_path, max_frames=max_frames)
    frames = dataset_frames(dataset)
    out: dict[str, Any] = {}
    for mode in ("off", "inline", "process", "off_again"):
        reloc = None
        if mode in ("inline", "process"):
            cfg = dataclasses.replace(config.keyframe_map, worker=mode)
            # live behaviour: a full worker queue drops a keyframe rather than waiting
            reloc = open_keyframe_map(dataset.camera, cfg, lossless=False)
        c0 = time.process_time()
        run = run_frontend(InMemorySequence(dataset.camera, None, frames), config.frontend,
                           progress=False, relocaliser=reloc)
        cpu_ms = (time.process_time() - c0) * 1e3 / max(len(frames), 1)
        entry: dict[str, Any] = {
            "cpu_ms_per_frame": cpu_ms,  # this process only: the worker's CPU is its own
            "ms_median": float(np.median(run.ms_per_frame)),
            "ms_mean": float(np.mean(run.ms_per_frame)),
            "ms_p99": float(np.percentile(run.ms_per_frame, 99)),
        }
        if reloc is not None:
            finish_keyframe_map(run, reloc)
            assert run.keyframe_map is not None
            entry.update(keyframes=run.keyframe_map["keyframes_added"],
                         dropped=run.keyframe_map["keyframes_dropped"],
                         insert_ms_median=run.keyframe_map["insert_ms_median"])
        out[mode] = entry
    base = 0.5 * (out["off"]["ms_median"] + out["off_again"]["ms_median"])
    base_mean = 0.5 * (out["off"]["ms_mean"] + out["off_again"]["ms_mean"])
    for mode in ("inline", "process"):
        out[mode]["ratio_median"] = out[mode]["ms_median"] / base
        out[mode]["ratio_mean"] = out[mode]["ms_mean"] / base_mean
    return out


def bench_saved_map(config: Config, dataset_path: str, map_path: str,
                    max_frames: int | None = None) -> dict[str, Any]:
    """Two runs of one dataset: the first saves its map to ``map_path``, the second loads
    it. The saved map's frame is fixed by aligning the map's own keyframe poses to the
    ground truth (Sim(3)); the second run's ATE is measured in that frame with that
    alignment, unchanged (a run that did not localise in the map scores badly), against
    the first run's ATE (its own alignment)."""
    from monoslam.filters.sim3 import Sim3
    from monoslam.service.trajectory import Trajectory
    from monoslam.tools.io.datasets import open_dataset
    from monoslam.tools.io.evaluation import evaluate
    from monoslam.tools.offline import finish_keyframe_map, open_keyframe_map, run_frontend

    dataset = open_dataset(dataset_path, max_frames=max_frames)
    gt = dataset.groundtruth
    if gt is None:
        raise ValueError(f"{dataset_path}: the saved-map benchmark needs ground truth")
    frames = dataset_frames(dataset)
    out: dict[str, Any] = {}
    alignment = None
    for name, load in (("first", None), ("second", map_path)):
        reloc = open_keyframe_map(dataset.camera, config.keyframe_map, map_file=load)
        run = run_frontend(InMemorySequence(dataset.camera, None, frames), config.frontend,
                           progress=False, relocaliser=reloc)
        finish_keyframe_map(run, reloc, map_path if load is None else None)
        own = evaluate(gt, run.trajectory, align="sim3")
        entry: dict[str, Any] = {"ate_own_alignment_m": own.ate_rmse_m,
                                 "relocalisations": run.relocalisations,
                                 "reinitialisations": run.reinitialisations}
        if alignment is None:
            a = run.map_arrays
            assert a is not None
            order = np.argsort(a["kf_timestamp_s"])
            kf_traj = Trajectory.from_poses(
                a["kf_timestamp_s"][order],
                np.stack([Sim3.from_array(a["kf_sim3"][n]).pose() for n in order]))
            fit = evaluate(gt, kf_traj, align="sim3")
            alignment = fit.alignment
            entry["map_keyframes_ate_m"] = fit.ate_rmse_m
        entry["ate_in_map_frame_m"] = evaluate(
            gt, alignment.apply(run.trajectory), align="none").ate_rmse_m
        located = [n for n, e in enumerate(run.estimates) if e.relocalised]
        entry["first_relocalised_frame"] = located[0] if located else None
        out[name] = entry
    out["ratio"] = out["second"]["ate_in_map_frame_m"] / out["first"]["ate_own_alignment_m"]
    return out


def dark_span(frames: list[Any]) -> tuple[int, int]:
    """(first, last) index of the black (all-zero) frames; ValueError when there are none
    or they are not one contiguous span."""
    dark = [n for n, f in enumerate(frames) if not np.any(f.gray)]
    if not dark:
        raise ValueError("the dark benchmark needs a sequence with black frames "
                         "(monoslam synth --kidnap / --blackout)")
    if dark[-1] - dark[0] + 1 != len(dark):
        raise ValueError(f"black frames {dark[0]}..{dark[-1]} are not contiguous")
    if dark[-1] == len(frames) - 1:
        raise ValueError(f"black frames {dark[0]}..{dark[-1]} run to the last frame read: "
                         "no lit frame follows them (read more frames, --max-frames)")
    return dark[0], dark[-1]


def reinitialisations_before(estimates: list[Any], first_dark: int) -> list[int]:
    """Positions in ``estimates`` of the re-initialisations before ``first_dark``: frames
    flagged ``reinitialised`` after an earlier frame had a map. The first map's start is
    flagged too, and so is the frame where a multi-view start replaces the provisional
    map (``multiview_start``: the frames before it take the reconstruction's poses, in
    the same map); neither is one."""
    out: list[int] = []
    started = False
    for n, e in enumerate(estimates):
        if e.frame_index >= first_dark:
            break
        if e.reinitialised and not e.multiview_start and started:
            out.append(n)
        started = started or e.n_features_in_state > 0
    return out


def alignment_estimates(estimates: list[Any], first_dark: int) -> list[Any]:
    """The estimates a dark run's alignment to the truth is fitted on: the started frames
    (features in the state) before ``first_dark`` that belong to the EKF map in use when
    the lights went out, i.e. from the last re-initialisation before the dark on (a
    re-initialised filter starts a new map in a frame of its own)."""
    restarts = reinitialisations_before(estimates, first_dark)
    start = restarts[-1] if restarts else 0
    return [e for e in estimates[start:] if e.frame_index < first_dark
            and e.n_features_in_state > 0]


def pose_alignment(est_T: np.ndarray, gt_T: np.ndarray) -> tuple[float, np.ndarray,
                                                                   np.ndarray]:
    """(scale, (3, 3) R, (3,) t) mapping estimate positions into the truth's frame
    (p_gt = scale R p_est + t) from (N, 4, 4) pose pairs, orientations included: R is the
    chordal mean of R_gt R_est^T (projected onto SO(3)), then scale and t by least squares
    on the positions. Unlike a fit on positions alone (Umeyama), this is well determined on
    a short, nearly straight walk."""
    M = np.einsum("nij,nkj->ik", gt_T[:, :3, :3], est_T[:, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    pe, pg = est_T[:, :3, 3], gt_T[:, :3, 3]
    pe_c, pg_c = pe - pe.mean(axis=0), pg - pg.mean(axis=0)
    scale = float(np.sum(pg_c * (pe_c @ R.T)) / max(float(np.sum(pe_c**2)), 1e-12))
    return scale, R, pg.mean(axis=0) - scale * R @ pe.mean(axis=0)


TRACKING_WINDOW = 10  # frames before the dark whose error the relocalised pose is held to


def relocalisation_error(run: Any, gt: Any, first_dark: int, last_dark: int
                         ) -> dict[str, Any]:
    """Where ``run`` (an ``OfflineRun``) came back after the dark frames and how well.

    The run's frame is tied to the truth by a Sim(3) fitted on its poses before
    ``first_dark`` of the EKF map in use then (:func:`alignment_estimates`: from the last
    re-initialisation before the dark on; ``alignment_frames`` gives the first and last
    frame fitted; :func:`pose_alignment`; a relocalised pose is in that same frame);
    the first frame after ``first_dark`` flagged ``relocalised`` is scored: position error
    in metres (truth units), rotation error in degrees, and frames after the first lit
    one. ``lost_frame``: the first frame from ``first_dark`` on reported lost (``lost_after``
    frames into the dark); ``tracking_error_before_dark_m``: the mean position error of the
    last ``TRACKING_WINDOW`` frames before the dark, in the same alignment (what the
    relocalised pose is compared with)."""
    out: dict[str, Any] = {"relocalised_frame": None, "frames_after_light": None,
                           "position_error_m": None, "rotation_error_deg": None,
                           "alignment_frames": None,
                           "reinitialised_before_dark_at": None,
                           "lost_frame": None, "lost_after": None,
                           "tracking_error_before_dark_m": None}
    lost = [e for e in run.estimates if e.frame_index >= first_dark
            and e.state == TrackingState.LOST]
    if lost:
        out["lost_frame"] = int(lost[0].frame_index)
        out["lost_after"] = int(lost[0].frame_index) - first_dark
    back = [e for e in run.estimates if e.relocalised and e.frame_index >= first_dark]
    out["relocalisations_after_dark"] = len(back)
    gt_T = gt.poses()

    def truth(e: Any) -> np.ndarray:
        return np.asarray(gt_T[int(np.argmin(np.abs(gt.stamps_s - e.timestamp)))])

    restarts = reinitialisations_before(run.estimates, first_dark)
    out["reinitialised_before_dark_at"] = (int(run.estimates[restarts[-1]].frame_index)
                                           if restarts else None)
    before = alignment_estimates(run.estimates, first_dark)
    if len(before) >= 3:
        out["alignment_frames"] = [int(before[0].frame_index), int(before[-1].frame_index)]
    if len(before) < 3:
        return out
    scale, R, t = pose_alignment(np.stack([e.T_w_c for e in before]),
                                 np.stack([truth(e) for e in before]))
    last = before[-TRACKING_WINDOW:]
    out["tracking_error_before_dark_m"] = float(np.mean(
        [np.linalg.norm(scale * R @ e.T_w_c[:3, 3] + t - truth(e)[:3, 3]) for e in last]))
    if not back:
        return out
    e = back[0]
    T_gt = truth(e)
    out.update(relocalised_frame=int(e.frame_index),
               frames_after_light=int(e.frame_index) - (last_dark + 1),
               position_error_m=float(np.linalg.norm(scale * R @ e.T_w_c[:3, 3] + t
                                                     - T_gt[:3, 3])),
               rotation_error_deg=rotation_angle_deg(R @ e.T_w_c[:3, :3], T_gt[:3, :3]))
    return out


def blacked_out(frames: list[Any], start: int, length: int) -> list[Any]:
    """``frames`` with frames ``start .. start + length - 1`` (positions in the list)
    replaced by black images of the same size, e.g. a real sequence made dark for the
    dark benchmark. ValueError when the span leaves no lit frame before or after it."""
    if start < 1 or length < 1 or start + length >= len(frames):
        raise ValueError(f"blackout {start}:{length} needs lit frames before and after it "
                         f"({len(frames)} frames)")
    return [dataclasses.replace(f, gray=np.zeros_like(f.gray))
            if start <= n < start + length else f for n, f in enumerate(frames)]


def bench_dark(config: Config, dataset_path: str, max_frames: int | None = None,
               blackout: tuple[int, int] | None = None, seed: int = 0,
               clean: bool = False) -> dict[str, Any]:
    """A sequence with black frames, the map off then on (see the module docstring).
    ``blackout`` (start, length) blacks those frames of any dataset first; ``clean``
    also runs the map on the frames without the blackout (``clean``: the ATE the dark
    run is compared with, ``ate_ratio_to_clean``); ``seed``: the front end's."""
    from monoslam.tools.io.datasets import open_dataset
    from monoslam.tools.offline import (
        finish_keyframe_map,
        open_keyframe_map,
        run_frontend,
        summarise,
    )

    dataset = open_dataset(dataset_path, max_frames=max_frames)
    gt = dataset.groundtruth
    if gt is None:
        raise ValueError(f"{dataset_path}: the dark benchmark needs ground truth")
    lit = dataset_frames(dataset)
    frames = lit if blackout is None else blacked_out(lit, *blackout)
    first_dark, last_dark = dark_span(frames)
    out: dict[str, Any] = {"dark_frames": [first_dark, last_dark], "seed": seed}
    for mode in ("off", "map", *(("clean",) if clean else ())):
        reloc = (open_keyframe_map(dataset.camera, config.keyframe_map, lossless=True)
                 if mode != "off" else None)
        run = run_frontend(InMemorySequence(dataset.camera, None,
                                            lit if mode == "clean" else frames),
                           config.frontend, seed=seed, progress=False, relocaliser=reloc)
        if reloc is not None:
            finish_keyframe_map(run, reloc)
        summary = summarise(run, gt)
        out[mode] = {
            # the ATE rows of the two runs are over the frames each one scored, in its
            # own alignment: read them with the tracked fraction and the end state
            "tracked_fraction": summary["tracked_fraction"],
            "frames_scored": summary["associated_poses"],
            "state_at_end": str(run.estimates[-1].state) if run.estimates else None,
            "reinitialisations": run.reinitialisations,
            "relocalisations": run.relocalisations,
            "relocalised_frames": summary["relocalised_frames"],
            "ate_rmse_m": summary["ate_rmse_m"],
            "ate_percent_of_path": summary["ate_percent_of_path"],
            "reanchors": summary["reanchors"],
            "ate_corrected_rmse_m": summary["ate_corrected_rmse_m"],
            **relocalisation_error(run, gt, first_dark, last_dark),
        }
    if clean and out["map"]["ate_rmse_m"] is not None and out["clean"]["ate_rmse_m"]:
        out["ate_ratio_to_clean"] = out["map"]["ate_rmse_m"] / out["clean"]["ate_rmse_m"]
    return out


def format_bench(result: dict[str, Any]) -> str:
    lines = []
    q = result.get("query")
    if q:
        err = q["position_error_m_median"]
        lines += [
            f"relocalisation query ({q['size']}, {q['keyframes']} keyframes, "
            f"{q['points']} points, built in {q['build_s']:.1f} s)",
            f"  query ms median {q['query_ms_median']:.2f}  p99 {q['query_ms_p99']:.2f}"
            f"  (CPU ms median {q['query_cpu_ms_median']:.2f}  p99 "
            f"{q['query_cpu_ms_p99']:.2f})",
            f"  relocalised {q['relocalised']} of {q['queries']}; position error median "
            + ("n/a" if err is None else f"{err * 1e3:.1f} mm, max "
               f"{q['position_error_m_max'] * 1e3:.1f} mm"),
        ]
    live = result.get("live")
    if live:
        lines.append("front end with the keyframe map | median ms | mean ms | p99 ms | ratio "
                     "median | ratio mean | CPU ms per frame (this process) | keyframes | "
                     "dropped")
        for mode in ("off", "inline", "process", "off_again"):
            e = live[mode]
            lines.append(f"  {mode:9s} | {e['ms_median']:.2f} | {e['ms_mean']:.2f} | "
                         f"{e['ms_p99']:.2f} | {e.get('ratio_median', 1.0):.3f} | "
                         f"{e.get('ratio_mean', 1.0):.3f} | {e['cpu_ms_per_frame']:.2f} | "
                         f"{e.get('keyframes', '-')} | {e.get('dropped', '-')}")
    saved = result.get("saved_map")
    if saved:
        first = saved["first"]
        lines.append(f"saved map: first run ATE {first['ate_own_alignment_m']:.4f} m (its "
                     f"keyframes in the map {first['map_keyframes_ate_m']:.4f} m)")
        for name in ("first", "second"):
            e = saved[name]
            lines.append(f"  {name} run: ATE in the map's frame {e['ate_in_map_frame_m']:.4f} "
                         f"m (own alignment {e['ate_own_alignment_m']:.4f} m), relocalised "
                         f"first at frame {e['first_relocalised_frame']}, re-initialisations "
                         f"{e['reinitialisations']}")
        lines.append(f"  ratio second (map frame) / first {saved['ratio']:.2f}")
    dark = result.get("dark")
    if dark:
        first, last = dark["dark_frames"]
        lines.append(f"dark frames {first}..{last} (first lit frame {last + 1}) | "
                     "lost at | re-inits | relocalised at | frames after light | "
                     "tracking error before mm | position error mm | "
                     "rotation error deg | ATE mm | ATE % path | re-anchors | corrected ATE mm"
                     " | tracked fraction | frames scored | state at end")
        notes = []
        for mode, label in (("off", "off"), ("map", "on"), ("clean", "lit")):
            e = dark.get(mode)
            if e is None:
                continue
            pos, rot, ate = e["position_error_m"], e["rotation_error_deg"], e["ate_rmse_m"]
            before = e.get("tracking_error_before_dark_m")
            end = e.get("state_at_end")
            lines.append(
                f"  map {label:3s} | {e.get('lost_frame')} | {e['reinitialisations']} | "
                f"{e['relocalised_frame']} | {e['frames_after_light']} | "
                + ("-" if before is None else f"{before * 1e3:.1f}") + " | "
                + ("-" if pos is None else f"{pos * 1e3:.1f}") + " | "
                + ("-" if rot is None else f"{rot:.2f}") + " | "
                + ("- | -" if ate is None else f"{ate * 1e3:.1f} | "
                   f"{e['ate_percent_of_path']:.2f}")
                + f" | {e['reanchors']} | " + ("-" if e["ate_corrected_rmse_m"] is None
                                               else f"{e['ate_corrected_rmse_m'] * 1e3:.1f}")
                + f" | {e['tracked_fraction']:.2f} | {e['frames_scored']} | {end}"
                + (" (LOST AT THE END)" if end == "lost" else ""))
            fitted = e.get("alignment_frames")
            if e.get("reinitialised_before_dark_at") is not None and fitted is not None:
                notes.append(f"  map {label}: re-initialised at frame "
                             f"{e['reinitialised_before_dark_at']} before the dark; the "
                             f"relocalisation error is aligned on frames {fitted[0]}.."
                             f"{fitted[1]} only (that EKF map)")
        lines += notes
        if "ate_ratio_to_clean" in dark:
            lines.append(f"  ATE map on / same run without the blackout: "
                         f"{dark['ate_ratio_to_clean']:.2f}")
        lines.append("  (each ATE is over the frames that run scored, in its own Sim(3) "
                     "alignment: compare rows only with their tracked fractions)")
    return "\n".join(lines)


# ---------------------------------------------------------------- command line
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
    parser.add_argument("--blackout", metavar="START:LEN",
                        help="--dark: black frames START..START+LEN-1 of DATASET first (any "
                             "dataset, e.g. a real one)")
    parser.add_argument("--clean", action="store_true",
                        help="--dark: also run the map on DATASET without the blackout")
    parser.add_argument("--seed", type=int, default=0, help="--dark: the front end's seed")
    parser.add_argument("--map-file", default="keyframe-map-bench.map",
                        help="where --saved-map writes the map")
    parser.add_argument("--max-frames", type=int, help="frames read from the datasets")
    parser.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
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
        span = None
        if args.blackout:
            start, _, length = args.blackout.partition(":")
            span = (int(start), int(length))
        result["dark"] = bench_dark(config, args.dark, args.max_frames, span, args.seed,
                                    args.clean)
    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return 0
