"""The filter-vs-smoother comparison behind ``monoslam compare DATASET``: the EKF
alone, EKF + iSAM2 and EKF + batch BA on the same frames (the question of Strasdat,
Montiel and Davison 2010, "Real-time monocular SLAM: why filter?", asked on our own runs).

The front end runs once; its keyframes (``backend.keyframes`` policy) go to iSAM2 (one
update per keyframe, as live) and to batch Levenberg-Marquardt (once over all keyframes).
Each method is scored twice against the ground truth, Sim(3)-aligned:

- ``ate_rmse_m``: every frame. The EKF's own poses; for a backend, each frame's EKF pose
  corrected by the last optimised keyframe (``monoslam.backends.smoother.offline.corrected_poses``).
- ``ate_kf_rmse_m``: the keyframes only, the same stamps for all three methods.
- ``ate_interp_rmse_m`` / ``rpe_interp_trans_rmse_m`` (backends): every frame, with the
  keyframe corrections interpolated in time (offline only: it uses the next keyframe).

The ``isam2`` row corrects each frame by its keyframe's *final* optimised pose (after
every later keyframe). What a live system publishes is causal: ``live_isam2`` corrects a
frame by the newest keyframe's pose as iSAM2 had it right after that keyframe's update,
and ``live_optimised`` is the keyframe map's causal stream (local BA and loop corrections,
``backends/mapping/optimised.py``; ``ate_live_optimised_rmse_m`` of ``monoslam run``).

Time: ``frontend_ms_per_frame`` is the EKF's wall time per frame; ``backend_ms_total`` the
backend's (graph building, updates, optimisation); ``ms_per_frame`` their sum per frame,
the cost of the method. ``--sweep`` repeats this over feature budgets
(``frontend.map.target_measured``) and keyframe intervals (one keyframe every N frames),
the two axes of Strasdat et al.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.backends.smoother.config import BackendConfig, KeyframePolicyConfig
from monoslam.service.trajectory import Trajectory
from monoslam.tools.config import Config

METHODS = ("ekf", "isam2", "batch")
# need the keyframe map (monoslam.backends.mapping.offline, .optimised)
MAP_METHODS = ("loop", "map_ba", "live_optimised")
LIVE_METHODS = ("live_isam2",)  # causal: each keyframe's pose as iSAM2 had it then
ALL_METHODS = ("ekf", "isam2", "batch", "fixed_lag", *MAP_METHODS, *LIVE_METHODS)
log = logging.getLogger(__name__)


def _trajectory(stamps: np.ndarray, T_w_c: np.ndarray) -> Trajectory:
    return Trajectory.from_poses(np.asarray(stamps), np.asarray(T_w_c))


def _evaluate(gt: Trajectory | None, traj: Trajectory) -> dict[str, Any]:
    from monoslam.tools.io.evaluation import EvaluationError, evaluate

    out: dict[str, Any] = {"ate_rmse_m": None, "ate_percent_of_path": None,
                           "rpe_trans_rmse_m": None, "rpe_rot_rmse_deg": None, "scale": None}
    if gt is None or len(traj) < 3:
        return out
    try:
        res = evaluate(gt, traj, align="sim3")
    except EvaluationError as exc:
        log.warning("evaluation failed: %s", exc)
        return out
    out.update(ate_rmse_m=res.ate_rmse_m, ate_percent_of_path=res.ate_percent_of_path,
               rpe_trans_rmse_m=res.rpe_trans_rmse_m, rpe_rot_rmse_deg=res.rpe_rot_rmse_deg,
               scale=res.scale)
    return out


def compare_run(run: Any, groundtruth: Trajectory | None, backend: BackendConfig,
                methods: Sequence[str] = METHODS) -> dict[str, Any]:
    """Score the EKF and each backend on one finished front-end run.

    Args:
        run: a ``monoslam.tools.offline.OfflineRun`` (``estimates``, ``ms_per_frame``,
            ``camera``).
        groundtruth: metres, or None (then the ATE fields are None).
        backend: the ``backend`` section (noise, priors, keyframe policy).
        methods: any of ``ekf``, ``isam2``, ``batch``, ``fixed_lag``.
    Returns:
        {method: {ate_rmse_m, ms_per_frame, ...}, "_trajectories": {method: Trajectory}}.
    """
    from monoslam.backends.smoother.offline import corrected_poses, smooth_estimates

    estimates = [e for e in run.estimates if e.n_features_in_state > 0]
    if len(estimates) < 3:
        raise ValueError(f"the front end produced only {len(estimates)} started frames")
    n_frames = len(run.estimates)
    fe_ms = np.asarray(run.ms_per_frame, dtype=np.float64)
    fe_per_frame = float(fe_ms.mean()) if fe_ms.size else 0.0
    stamps = np.array([e.timestamp for e in estimates])
    T_ekf = np.stack([e.T_w_c for e in estimates])
    features = float(np.mean([e.n_features_in_state for e in estimates]))
    measured = float(np.mean([e.n_measured for e in estimates]))
    ekf_traj = _trajectory(stamps, T_ekf)
    result: dict[str, Any] = {}
    trajectories: dict[str, Trajectory] = {}
    kf_stamps: np.ndarray | None = None
    for method in methods:
        entry: dict[str, Any] = {
            "frames": n_frames, "features_mean": features, "measured_mean": measured,
            "frontend_ms_per_frame": fe_per_frame, "frontend_ms_total": float(fe_ms.sum()),
        }
        if method == "ekf":
            entry.update(_evaluate(groundtruth, ekf_traj))
            entry.update(backend_ms_total=0.0, ms_per_frame=fe_per_frame, keyframes=0)
            trajectories["ekf"] = ekf_traj
            result["ekf"] = entry
            continue
        if method in MAP_METHODS:
            traj = _map_method(run, estimates, stamps, method, backend, entry, n_frames)
            if traj is not None:
                trajectories[method] = traj
                entry.update(_evaluate(groundtruth, traj))
            result[method] = entry
            continue
        if method == "live_isam2":
            traj = _live_isam2(run, estimates, stamps, backend, entry, n_frames)
            trajectories[method] = traj
            entry.update(_evaluate(groundtruth, traj))
            result[method] = entry
            continue
        # the frames before a multi-view start carry the features of the provisional
        # map it replaced (never seen again): no keyframe of the smoother among them
        smoothed = smooth_estimates(_keyframe_candidates(run, estimates), run.camera,
                                    backend, method)
        timing = smoothed.timing.summary()
        entry.update(_evaluate(groundtruth, _trajectory(
            stamps, corrected_poses(estimates, smoothed))))
        kf = _evaluate(groundtruth, _trajectory(smoothed.stamps_s, smoothed.T_w_c))
        interp = _evaluate(groundtruth, _trajectory(
            stamps, corrected_poses(estimates, smoothed, "interpolated")))
        entry.update(
            ate_kf_rmse_m=kf["ate_rmse_m"],
            ate_interp_rmse_m=interp["ate_rmse_m"],
            rpe_interp_trans_rmse_m=interp["rpe_trans_rmse_m"],
            keyframes=len(smoothed.keyframes),
            landmarks=int(timing["n_landmarks"]),
            backend_ms_total=timing["total_ms"],
            backend_cpu_s=timing["cpu_s"],
            backend_update_ms_median=timing["update_ms_median"],
            backend_update_ms_p99=timing["update_ms_p99"],
            backend_optimise_ms=timing["optimise_ms_total"],
            ms_per_frame=fe_per_frame + timing["total_ms"] / max(n_frames, 1),
            error=smoothed.error,
        )
        if smoothed.ok:
            trajectories[method] = _trajectory(stamps, corrected_poses(estimates, smoothed))
            if kf_stamps is None:
                kf_stamps = smoothed.stamps_s
        result[method] = entry
    if "ekf" in result and kf_stamps is not None:
        keep = np.isin(stamps, kf_stamps)
        result["ekf"]["ate_kf_rmse_m"] = _evaluate(
            groundtruth, _trajectory(stamps[keep], T_ekf[keep]))["ate_rmse_m"]
        result["ekf"]["keyframes"] = int(keep.sum())
    result["_trajectories"] = trajectories
    return result


def causal_isam2_updates(estimates: Sequence[Any], camera: Any, backend: BackendConfig
                         ) -> tuple[list[Any], list[float]]:
    """iSAM2 fed keyframe by keyframe as live (``backend.keyframes`` policy); after each
    update, the new keyframe's optimised pose as a ``KeyframeUpdate`` (source ``isam2``)
    that frames from that keyframe on may use (``backends/mapping/optimised.py``). A
    failed update (too few landmarks yet) gives none. Returns the updates and the update
    times, ms."""
    import time

    from monoslam.backends.mapping.optimised import KeyframeUpdate
    from monoslam.backends.smoother.factory import make_backend
    from monoslam.backends.smoother.graph import BackendError
    from monoslam.backends.smoother.keyframes import select_keyframes
    from monoslam.filters.sim3 import Sim3

    optimiser = make_backend(camera, backend, "isam2")
    updates, ms = [], []
    for kf in select_keyframes(list(estimates), backend.keyframes):
        t0 = time.perf_counter()
        try:
            optimiser.add_keyframe(kf)
            pose = optimiser.keyframe_poses().get(kf.frame_index)
        except BackendError:
            pose = None
        ms.append((time.perf_counter() - t0) * 1e3)
        if pose is None or len(optimiser.landmarks()) == 0:
            continue
        C = Sim3.from_pose(pose).compose(Sim3.from_pose(kf.T_w_c).inverse())
        updates.append(KeyframeUpdate(kf.frame_index, kf.frame_index, kf.timestamp, C, 0,
                                      "isam2"))
    return updates, ms


def _keyframe_candidates(run: Any, estimates: list[Any]) -> list[Any]:
    """The estimates a smoother may take keyframes from: not the frames before a
    multi-view start, which carry the features of the provisional map it replaced
    (never seen again) under the reconstruction's poses."""
    skip: set[int] = getattr(run, "reconstructed_frames", set())
    return [e for e in estimates if e.frame_index not in skip]


def _live_isam2(run: Any, estimates: list[Any], stamps: np.ndarray, backend: BackendConfig,
                entry: dict[str, Any], n_frames: int) -> Trajectory:
    """Every frame's causal iSAM2 pose (:func:`causal_isam2_updates`). Fills ``entry``."""
    from monoslam.backends.mapping.optimised import causal_optimised_poses

    updates, ms = causal_isam2_updates(_keyframe_candidates(run, estimates), run.camera,
                                       backend)
    total = float(sum(ms))
    entry.update(keyframes=len(ms), backend_ms_total=total,
                 backend_update_ms_median=float(np.median(ms)) if ms else None,
                 backend_update_ms_p99=float(np.percentile(ms, 99)) if ms else None,
                 ms_per_frame=entry["frontend_ms_per_frame"] + total / max(n_frames, 1),
                 error=None if updates else "iSAM2 gave no keyframe pose")
    poses = causal_optimised_poses(estimates, updates)
    return _trajectory(stamps, np.stack([p.T_w_c for p in poses]))


def _map_method(run: Any, estimates: list[Any], stamps: np.ndarray, method: str,
                backend: BackendConfig, entry: dict[str, Any], n_frames: int
                ) -> Trajectory | None:
    """``loop``: every frame corrected by the keyframe map's loop-corrected keyframes;
    ``map_ba``: then batch BA over the map's keyframes and points. Fills ``entry``."""
    import time

    from monoslam.backends.mapping.offline import bundle_adjusted_poses, corrected_poses

    arrays = getattr(run, "map_arrays", None)
    summary = getattr(run, "keyframe_map", None) or {}
    map_ms = float(summary.get("insert_ms_total", 0.0))
    changes = summary.get("ekf_frame_change_stamps_s", ())
    entry.update(keyframes=len(arrays["kf_id"]) if arrays is not None else 0,
                 loops_closed=int(summary.get("loops_closed", 0)), error=None,
                 backend_ms_total=map_ms, ms_per_frame=entry["frontend_ms_per_frame"]
                 + map_ms / max(n_frames, 1))
    if arrays is None:
        entry.update(error="the keyframe map did not run (keyframe_map.enabled)")
        return None
    if method == "loop":
        return _trajectory(stamps, corrected_poses(estimates, arrays, changes))
    if method == "live_optimised":
        from monoslam.backends.mapping.optimised import causal_optimised_poses

        # as published (the frames before a multi-view start had the provisional map's
        # pose then), as the run's summary scores it (offline.live_optimised_trajectory)
        published = run.started_as_published()
        live = causal_optimised_poses(published, getattr(run, "map_updates", None) or [],
                                      changes)
        return _trajectory(np.array([e.timestamp for e in published]),
                           np.stack([p.T_w_c for p in live]))
    t0 = time.perf_counter()
    poses, error, n_points = bundle_adjusted_poses(estimates, arrays, run.camera, backend,
                                                   changes)
    ba_ms = (time.perf_counter() - t0) * 1e3
    entry.update(error=error, landmarks=n_points, backend_ms_total=map_ms + ba_ms,
                 backend_optimise_ms=ba_ms,
                 ms_per_frame=entry["frontend_ms_per_frame"] + (map_ms + ba_ms) / n_frames)
    return _trajectory(stamps, poses)


def compare_dataset(path: str, config: Config, *, camera_path: str | None = None,
                    max_frames: int | None = None, fps: float | None = None,
                    target_path: Path | None = None,
                    seed: int = 0, sweep: bool = False,
                    budgets: Sequence[int] = (15, 25, 40),
                    intervals: Sequence[int] = (5, 10, 20),
                    methods: Sequence[str] = METHODS, topic: str | None = None,
                    groundtruth: Trajectory | None = None) -> dict[str, Any]:
    """Run the front end on ``path`` and compare the methods (see the module docstring).
    ``topic`` is the image topic of a bag; ``groundtruth`` replaces the dataset's own.

    Returns a JSON-ready mapping: ``ekf``, ``isam2``, ``batch`` (each with at least
    ``ate_rmse_m`` and ``ms_per_frame``), ``dataset``, and with ``sweep`` a ``sweep`` list
    of {budget, interval, method, ate_rmse_m, ms_per_frame, ...}. Trajectories for plots
    are under the private key ``_trajectories`` (with ``_groundtruth``).
    """
    from monoslam.tools.io.datasets import open_dataset
    from monoslam.tools.offline import (
        finish_keyframe_map,
        load_target,
        open_keyframe_map,
        run_frontend,
    )

    dataset = open_dataset(path, camera_path=camera_path, max_frames=max_frames, fps=fps,
                           topic=topic)
    target = load_target(target_path) if target_path else None
    progress = sys.stderr.isatty()
    use_map = bool(set(methods) & set(MAP_METHODS))
    reloc = open_keyframe_map(dataset.camera, config.keyframe_map) if use_map else None
    run = run_frontend(dataset, config.frontend, target=target, seed=seed, progress=progress,
                       relocaliser=reloc)
    if reloc is not None:
        finish_keyframe_map(run, reloc)
    if not run.estimates:
        raise ValueError("no frame was processed")
    gt = groundtruth if groundtruth is not None else dataset.groundtruth
    out = compare_run(run, gt, config.backend, methods)
    out["dataset"] = str(path)
    out["started_from_target"] = target is not None
    out["_groundtruth"] = gt
    if sweep:
        rows: list[dict[str, Any]] = []
        for budget in budgets:
            fe = dataclasses.replace(config.frontend, map=dataclasses.replace(
                config.frontend.map, target_measured=int(budget)))
            run_b = run_frontend(open_dataset(path, camera_path=camera_path,
                                              max_frames=max_frames, fps=fps, topic=topic),
                                 fe, target=target, seed=seed, progress=progress)
            for interval in intervals:
                policy = KeyframePolicyConfig(
                    min_translation_m=0.0, min_rotation_deg=0.0, min_parallax_px=0.0,
                    max_turnover=0.0, min_frames_between=int(interval),
                    max_frames_between=int(interval),
                    min_measured=config.backend.keyframes.min_measured)
                be = dataclasses.replace(config.backend, keyframes=policy)
                try:
                    res = compare_run(run_b, gt, be, methods)
                except ValueError as exc:
                    log.warning("sweep budget %s interval %s: %s", budget, interval, exc)
                    continue
                for method in methods:
                    if method == "ekf" and interval != intervals[0]:
                        continue  # the EKF does not depend on the keyframe interval
                    m = res[method]
                    rows.append({"budget": int(budget), "interval": int(interval),
                                 "method": method, "ate_rmse_m": m["ate_rmse_m"],
                                 "ms_per_frame": m["ms_per_frame"],
                                 "keyframes": m["keyframes"],
                                 "features_mean": m["features_mean"]})
        out["sweep"] = rows
    return out


def _fmt(v: Any, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def format_table(result: dict[str, Any]) -> str:
    """The markdown table of one comparison (and of the sweep, when present)."""
    lines = [
        "| method | ATE RMSE [m] | ATE [% path] | ATE keyframes [m] | ATE interp. [m] "
        "| RPE [m/frame] | RPE interp. [m/frame] "
        "| RPE [deg/frame] | front end [ms/frame] | backend total [ms] "
        "| backend update per keyframe median / p99 [ms] | total [ms/frame] "
        "| features | keyframes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method in (m for m in result if not m.startswith("_") and isinstance(result[m], dict)):
        r = result[method]
        if "ms_per_frame" not in r:
            continue
        upd = ("-" if method == "ekf" else
               f"{_fmt(r.get('backend_update_ms_median'), '.1f')} / "
               f"{_fmt(r.get('backend_update_ms_p99'), '.1f')}")
        lines.append(
            f"| {method} | {_fmt(r['ate_rmse_m'], '.4f')} | "
            f"{_fmt(r['ate_percent_of_path'], '.2f')} | {_fmt(r.get('ate_kf_rmse_m'), '.4f')} | "
            f"{_fmt(r.get('ate_interp_rmse_m'), '.4f')} | {_fmt(r['rpe_trans_rmse_m'], '.4f')} | "
            f"{_fmt(r.get('rpe_interp_trans_rmse_m'), '.4f')} | "
            f"{_fmt(r['rpe_rot_rmse_deg'], '.3f')} | "
            f"{r['frontend_ms_per_frame']:.2f} | {r['backend_ms_total']:.0f} | {upd} | "
            f"{r['ms_per_frame']:.2f} | {r['features_mean']:.1f} | {r['keyframes']} |"
        )
        if r.get("error"):
            first = " ".join(str(r["error"]).split())[:160]
            lines.append(f"|  | {method} failed: {first} |||||||||||||")
    if result.get("sweep"):
        lines += ["", "| budget | keyframe every N | method | ATE RMSE [m] | total [ms/frame] "
                  "| keyframes |", "|---|---|---|---|---|---|"]
        for row in result["sweep"]:
            lines.append(f"| {row['budget']} | {row['interval']} | {row['method']} | "
                         f"{_fmt(row['ate_rmse_m'], '.4f')} | {row['ms_per_frame']:.2f} | "
                         f"{row['keyframes']} |")
    return "\n".join(lines)


def public(result: dict[str, Any]) -> dict[str, Any]:
    """The JSON form: private keys (trajectories) left out."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


