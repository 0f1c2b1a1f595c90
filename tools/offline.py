"""Run the front end over a dataset offline and summarise the run.

BLAS is pinned to one thread while the filter runs: OpenBLAS spreads EKF-sized products
over threads and is several times slower for them.

With a keyframe map (``open_keyframe_map``, the ``keyframe_map`` section) the front end
feeds it and relocalises from it; ``finish_keyframe_map`` collects its counters, its
arrays (for ``--save-map`` and the loop-corrected trajectory) and closes it.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from monoslam.backends.mapping.config import KeyframeMapConfig
from monoslam.filters.camera import CameraModel
from monoslam.filters.config import FrontendConfig
from monoslam.filters.estimate import Estimate, TrackingState
from monoslam.filters.frontend import FrameRejected, Frontend
from monoslam.filters.relocalisation import Relocaliser
from monoslam.filters.target import TargetSpec
from monoslam.service.trajectory import Trajectory
from monoslam.tools.innovations import innovation_summary
from threadpoolctl import threadpool_limits
from tqdm import tqdm

if TYPE_CHECKING:
    from monoslam.backends.mapping.relocaliser import KeyframeRelocaliser

log = logging.getLogger(__name__)


@dataclass
class OfflineRun:
    """The result of one offline run.

    Attributes:
        estimates: one Estimate per processed frame.
        ms_per_frame: (N,) wall time of ``Frontend.process`` per frame, milliseconds.
        camera: the camera used.
        skipped_frames: frames rejected by the front end (bad size, timestamp), by index.
        used_target: True when the run started from a known target (metric scale).
        adapted_sigma_pixel: the pixel noise std the front end had adapted to at the end
            (``noise.adaptation: residuals``, filters/noise_adaptation.py), px; None when off.
        klt_search_priors: frames searched around the KLT probe (wide gates,
            ``recovery.klt_search_prior``).
        klt_recoveries: frames re-predicted by Liu et al.'s KLT recovery after a failed
            search.
        multiview_starts: maps started from a multi-view reconstruction
            (``frontend.multiview_start``).
        reconstructed_frames: labels of the frames before such a start, whose Estimates
            were replaced by the reconstruction's poses (:func:`apply_start_poses`).
        published: the Estimates so replaced as the front end gave them at their frame
            (by position in ``estimates``), for what a live user got
            (:meth:`as_published`).
        map_updates: the keyframe map's optimised keyframe poses in the order it made
            them (``backends/mapping/optimised.KeyframeUpdate``), for the causal optimised
            poses (:func:`live_optimised_trajectory`).
    """

    estimates: list[Estimate] = field(default_factory=list)
    ms_per_frame: np.ndarray = field(default_factory=lambda: np.zeros(0))
    camera: CameraModel | None = None
    skipped_frames: list[int] = field(default_factory=list)
    used_target: bool = False
    reinitialisations: int = 0
    relocalisations: int = 0
    keyframe_map: dict[str, Any] | None = None
    map_arrays: dict[str, np.ndarray] | None = None
    map_updates: list[Any] | None = None
    adapted_sigma_pixel: float | None = None
    klt_search_priors: int = 0
    klt_recoveries: int = 0
    multiview_starts: int = 0
    reconstructed_frames: set[int] = field(default_factory=set)
    published: dict[int, Estimate] = field(default_factory=dict)

    def started(self) -> list[Estimate]:
        """The Estimates of frames with a pose: a map was running (not waiting for a
        target), or a multi-view start reconstructed them."""
        return [e for e in self.estimates
                if e.n_features_in_state > 0 or e.frame_index in self.reconstructed_frames]

    def as_published(self) -> list[Estimate]:
        """One Estimate per processed frame as the front end gave it at that frame: the
        frames before a multi-view start keep the pose they were published with (the
        single-frame map's), not the reconstruction's that replaced it afterwards."""
        return [self.published.get(i, e) for i, e in enumerate(self.estimates)]

    def started_as_published(self) -> list[Estimate]:
        """The Estimates of frames that had a pose when they were published
        (:meth:`as_published` with a map running): the causal stream a live user got."""
        return [e for e in self.as_published() if e.n_features_in_state > 0]

    @property
    def trajectory(self) -> Trajectory:
        """Camera-to-world poses of the frames that were started (:meth:`started`)."""
        started = self.started()
        if not started:
            return Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))
        return Trajectory.from_poses(
            np.array([e.timestamp for e in started]), np.stack([e.T_w_c for e in started])
        )

    def stage_ms(self) -> dict[str, np.ndarray]:
        """Per-stage wall times, (N,) arrays in ms (0 where the stage did not run)."""
        names = sorted({k for e in self.estimates for k in e.timing_ms})
        return {n: np.array([e.timing_ms.get(n, 0.0) for e in self.estimates]) for n in names}


def load_target(path: str | Path) -> TargetSpec:
    """Read a ``target.yaml`` (as written by ``monoslam synth --target``)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"{path}: cannot read target file: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: target file is not a mapping")
    return TargetSpec.from_mapping(data)


def run_frontend(
    dataset: Any,
    config: FrontendConfig,
    *,
    target: TargetSpec | None = None,
    seed: int = 0,
    progress: bool = True,
    on_estimate: Callable[[Estimate, np.ndarray], None] | None = None,
    relocaliser: Relocaliser | None = None,
) -> OfflineRun:
    """Run the EKF front end over every frame of ``dataset``.

    Args:
        dataset: a ``monoslam.tools.io.datasets`` dataset (``camera``, iterable of Frames with
            ``index``, ``timestamp_s``, ``gray``) or a synthetic sequence with the same.
        config: the front-end configuration.
        target: a known start-up target (metric scale) or None.
        seed: seed of the front end's random choices.
        progress: show a tqdm bar on stderr.
        on_estimate: called with (estimate, gray image) after every frame (videos, sinks).
        relocaliser: a keyframe map the front end feeds and relocalises from.
    """
    camera: CameraModel = dataset.camera
    frontend = Frontend(camera, config, seed=seed, target=target, relocaliser=relocaliser)
    run = OfflineRun(camera=camera, used_target=target is not None)
    times: list[float] = []
    frames: Iterable[Any] = dataset
    total = len(dataset) if hasattr(dataset, "__len__") else None
    with threadpool_limits(limits=1):
        for frame in tqdm(frames, total=total, disable=not progress, unit="frame",
                          desc="frontend", leave=False):
            t0 = time.perf_counter()
            try:
                estimate = frontend.process(frame.gray, frame.timestamp_s, frame.index)
            except FrameRejected as exc:
                log.warning("frame %d skipped: %s", frame.index, exc)
                run.skipped_frames.append(frame.index)
                continue
            times.append((time.perf_counter() - t0) * 1e3)
            run.estimates.append(estimate)
            if on_estimate is not None:
                on_estimate(estimate, frame.gray)
    run.ms_per_frame = np.array(times)
    run.reinitialisations = frontend.n_reinitialisations
    run.relocalisations = frontend.n_relocalisations
    run.klt_search_priors = frontend.n_klt_priors
    run.klt_recoveries = frontend.n_klt_recoveries
    run.multiview_starts = frontend.n_multiview_starts
    apply_start_poses(run, frontend.start_poses)
    if frontend.pixel_noise is not None:
        run.adapted_sigma_pixel = frontend.pixel_noise.sigma_pixel
    if target is not None and not any(e.n_features_in_state for e in run.estimates):
        log.warning("the start-up target was never found")
    return run


def apply_start_poses(run: OfflineRun, start_poses: dict[int, np.ndarray]) -> None:
    """Give the frames before a multi-view start the poses of its reconstruction
    (``Frontend.start_poses``: frame label -> T_w_c (4, 4)): their Estimates, produced
    while the start was pending (by the single-frame map, or none while waiting after a
    loss), become tracked ones at those poses."""
    for i, e in enumerate(run.estimates):
        T_w_c = start_poses.get(int(e.frame_index))
        if T_w_c is None:
            continue
        run.published.setdefault(i, e)
        run.estimates[i] = dataclasses.replace(e, T_w_c=np.array(T_w_c, dtype=np.float64),
                                               state=TrackingState.TRACKING)
        run.reconstructed_frames.add(int(e.frame_index))


def open_keyframe_map(camera: CameraModel, config: KeyframeMapConfig,
                      map_file: str | Path | None = None, lossless: bool = True
                      ) -> KeyframeRelocaliser:
    """A keyframe map for an offline run, optionally starting from a saved map. Lossless
    by default: a full worker queue waits, so the run is reproducible."""
    from monoslam.backends.mapping.relocaliser import KeyframeRelocaliser

    return KeyframeRelocaliser(camera, config, map_file=map_file, lossless=lossless)


def finish_keyframe_map(run: OfflineRun, relocaliser: Any,
                        save_path: str | Path | None = None) -> None:
    """Collect the map's summary and arrays into ``run``, save it, close it. The summary
    waits for the keyframes still queued (``keyframe_map.drain_s``, wall seconds)."""
    try:
        t0 = time.perf_counter()
        run.keyframe_map = relocaliser.summary()
        run.keyframe_map["drain_s"] = time.perf_counter() - t0
        if relocaliser.failed is not None:
            if save_path is not None:
                raise ValueError(f"the keyframe map failed, nothing to save: "
                                 f"{relocaliser.failed}")
            return
        run.map_arrays = relocaliser.export()
        run.map_updates = relocaliser.updates()
        if save_path is not None:
            from monoslam.backends.mapping.files import save_map

            save_map(save_path, run.map_arrays)
    finally:
        relocaliser.close()


def corrected_trajectories(run: OfflineRun) -> dict[str, Trajectory]:
    """Every started frame corrected by the keyframe map when a loop moved it: ``loop``
    (the map's keyframe poses after its loop corrections, Sim(3) pose graph and local
    BAs, keyframe corrections interpolated) and ``map_ba`` (then batch BA over the map's
    keyframes and points; left out when BA fails). Empty when no loop was closed in this
    run (``monoslam compare --methods loop`` scores the map's keyframes all the same):
    the loops and keyframes of a loaded map (``--load-map``) belong to another run's
    frames. After a load only this run's keyframes correct the frames, and ``map_ba`` is
    left out (the map's keyframes are matched to estimates by frame index, which the
    loaded ones share with this run's). A re-anchoring (a new map merged into the old
    one, ``backends/mapping/reanchor.py``) corrects like a loop: the frames of the new map
    land in the old one's frame."""
    kmap = run.keyframe_map or {}
    if (run.map_arrays is None or not (kmap.get("loops_closed") or kmap.get("reanchors"))
            or run.camera is None):
        return {}
    from monoslam.backends.mapping.offline import bundle_adjusted_poses, corrected_poses
    from monoslam.backends.smoother.config import BackendConfig

    started = run.started()
    if not started:
        return {}
    stamps = np.array([e.timestamp for e in started])
    loaded = bool(kmap.get("keyframes_loaded"))
    arrays = run.map_arrays
    if loaded:
        mine = arrays["kf_id"] >= int(kmap.get("first_run_kf_id", 0))
        arrays = {k: arrays[k][mine] for k in ("kf_id", "kf_timestamp_s", "kf_sim3",
                                               "kf_T_w_c_ekf")}
    changes = kmap.get("ekf_frame_change_stamps_s", ())
    out = {"loop": Trajectory.from_poses(stamps, corrected_poses(started, arrays, changes))}
    if loaded:
        return out
    poses, error, _ = bundle_adjusted_poses(started, run.map_arrays, run.camera,
                                            BackendConfig(), changes)
    if error is None:
        out["map_ba"] = Trajectory.from_poses(stamps, poses)
    else:
        log.warning("bundle adjustment of the keyframe map failed: %s", error)
    return out


def live_optimised_trajectory(run: OfflineRun) -> Trajectory | None:
    """The causal optimised pose of every started frame (``backends/mapping/optimised.py``):
    the newest optimised keyframe the map had made from the keyframes up to that frame
    (an inline map's answer), composed with the EKF's motion since. None without a map."""
    if run.map_updates is None:
        return None
    from monoslam.backends.mapping.optimised import causal_optimised_poses

    # as published: a frame before a multi-view start had the single-frame map's pose
    # then (the reconstruction's came later)
    started = run.started_as_published()
    if not started:
        return None
    kmap = run.keyframe_map or {}
    poses = causal_optimised_poses(started, run.map_updates,
                                   kmap.get("ekf_frame_change_stamps_s", ()))
    return Trajectory.from_poses(np.array([e.timestamp for e in started]),
                                 np.stack([p.T_w_c for p in poses]))


def summarise(run: OfflineRun, groundtruth: Trajectory | None,
              corrected: dict[str, Trajectory] | None = None) -> dict[str, Any]:
    """The run's summary as JSON-ready data (keys documented in the README).
    ``corrected``: :func:`corrected_trajectories` of the run when the caller has it
    already (its batch BA takes 0.5-4 s on the loop sequences here), else computed."""
    from monoslam.tools.io.evaluation import evaluate

    est = run.estimates
    n = len(est)
    ms = run.ms_per_frame
    summary: dict[str, Any] = {
        "frames": n,
        "frames_skipped": len(run.skipped_frames),
        "tracked_fraction": (sum(e.state == TrackingState.TRACKING for e in est) / n
                             if n else 0.0),
        "lost_frames": sum(e.state == TrackingState.LOST for e in est),
        "reinitialisations": run.reinitialisations,
        "relocalisations": run.relocalisations,
        "relocalised_frames": [int(e.frame_index) for e in est if e.relocalised],
        "loops_closed": int(run.keyframe_map["loops_closed"]) if run.keyframe_map else 0,
        "reanchors": int(run.keyframe_map.get("reanchors", 0)) if run.keyframe_map else 0,
        "ekf_frame_changes": (int(run.keyframe_map.get("ekf_frame_changes", 0))
                              if run.keyframe_map else 0),
        "ate_corrected_rmse_m": None,
        "ms_per_frame_median": float(np.median(ms)) if n else None,
        "ms_per_frame_p99": float(np.percentile(ms, 99)) if n else None,
        "fps": float(1e3 / np.mean(ms)) if n else None,
        "features_in_state_mean": float(np.mean([e.n_features_in_state for e in est]))
        if n else 0.0,
        "features_measured_mean": float(np.mean([e.n_measured for e in est])) if n else 0.0,
        "ate_rmse_m": None,
        "ate_percent_of_path": None,
        "ate_se3_rmse_m": None,
        "scale": None,
        "path_length_m": None,
        "associated_poses": 0,
        "started_from_target": run.used_target,
        "adapted_sigma_pixel": run.adapted_sigma_pixel,
        "klt_search_priors": run.klt_search_priors,
        "klt_recoveries": run.klt_recoveries,
        **innovation_summary(est),
    }
    for stage, values in run.stage_ms().items():
        summary[f"ms_{stage}_median"] = float(np.median(values))
    traj = run.trajectory
    if groundtruth is not None and len(traj) >= 3:
        try:
            res = evaluate(groundtruth, traj, align="sim3")
        except ValueError as exc:
            log.warning("evaluation failed: %s", exc)
        else:
            summary.update(
                ate_rmse_m=res.ate_rmse, ate_percent_of_path=res.ate_percent_of_path,
                scale=res.scale, path_length_m=res.gt_path_length_m,
                associated_poses=res.n_associated,
            )
            if run.used_target:
                summary["ate_se3_rmse_m"] = evaluate(groundtruth, traj, align="se3").ate_rmse
    if groundtruth is not None:
        if corrected is None:
            corrected = corrected_trajectories(run)
        for name, trajectory in corrected.items():
            try:
                ate = evaluate(groundtruth, trajectory, align="sim3").ate_rmse
            except ValueError as exc:
                log.warning("evaluation of the %s trajectory failed: %s", name, exc)
                continue
            summary[f"ate_{name}_rmse_m"] = ate
        # the best correction the run has: BA over the loop-closed map, else the pose graph
        summary["ate_corrected_rmse_m"] = summary.get("ate_map_ba_rmse_m",
                                                      summary.get("ate_loop_rmse_m"))
        summary["ate_live_optimised_rmse_m"] = None
        summary["ate_live_optimised_percent_of_path"] = None
        live = live_optimised_trajectory(run)
        if live is not None and len(live) >= 3:
            try:
                res = evaluate(groundtruth, live, align="sim3")
            except ValueError as exc:
                log.warning("evaluation of the live optimised trajectory failed: %s", exc)
            else:
                summary["ate_live_optimised_rmse_m"] = res.ate_rmse
                summary["ate_live_optimised_percent_of_path"] = res.ate_percent_of_path
    if run.keyframe_map is not None:
        summary["keyframe_map"] = run.keyframe_map
    return summary
