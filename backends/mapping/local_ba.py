"""Local bundle adjustment of the keyframe map after each keyframe: :func:`local_bundle_adjust`.

ORB-SLAM's local mapping (Mur-Artal, Montiel and Tardos 2015, sec. VI-D) is the model:

- the window: the newest keyframe and its most covisible keyframes of the same segment
  (``local_ba.keyframes`` in all) move, with the points they see from at least
  ``local_ba.min_observations`` keyframes of the graph (at most ``local_ba.max_points``,
  the most observed first);
- the anchors: the other keyframes of the segment that see those points (at most
  ``local_ba.fixed_keyframes``, most shared points first) enter with their observations
  but hold still, so the window cannot drift away from the rest of the map. A monocular
  reconstruction has seven gauge freedoms (pose and scale); one fixed keyframe leaves the
  scale free, so when fewer than two keyframes are fixed the oldest of the window are
  fixed too (ORB-SLAM fixes the map's first keyframe; here two, since nothing else
  holds the scale);
- the cost: a projection factor per observation on the keypoint's normalised
  undistorted coordinates (``xy_n``, the map's own triangulation works on them, so the
  lens model does not enter here), sigma ``local_ba.sigma_pixel`` times the ORB pyramid's
  scale to the keypoint's level (ORB-SLAM's weighting: a corner found at level l is
  located to a pixel of that level) divided by the focal lengths, under Huber's loss
  (``huber_k`` sigmas); a point also gets a very weak prior at its position (sigma its
  depth, as the backend's landmarks: ``backends/smoother/graph.py``) so that a point seen
  along nearly one ray does not make the system singular;
- the budget: at most ``local_ba.iterations`` Levenberg-Marquardt iterations and, when the
  caller gives a deadline (a live map), no iteration started past it. The worker skips the
  adjustment altogether when keyframes wait in its queue (``worker.py``), as ORB-SLAM
  aborts its local BA when a new keyframe arrives;
- afterwards observations whose squared error exceeds ``outlier_chi2`` sigmas^2 (5.991:
  chi2 95 % with 2 dof, ORB-SLAM's bound) are detached from their points.

Poses are optimised rigidly (``T_w_c``, the rigid part of the keyframe's Sim(3)); a
keyframe keeps its scale, as after the loop's batch BA (``engine.py``). Fixed keyframes
are variables with a tight prior rather than constants: gtsam's Python projection factor
needs a pose variable.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from monoslam.filters.camera import CameraModel
from monoslam.filters.sim3 import Sim3

from ..smoother.graph import pose_from_gtsam, pose_to_gtsam
from .config import LocalBundleConfig
from .keyframe_map import KeyframeMap

_FIXED_SIGMA = 1e-7  # rad and map units: a fixed keyframe's prior


@dataclass(frozen=True)
class LocalBundleResult:
    """What one local BA did.

    Attributes:
        moved: ids of the keyframes that were optimised (the newest among them).
        fixed: ids of the keyframes held still.
        n_points: points optimised.
        iterations: Levenberg-Marquardt iterations run.
        error_before, error_after: the graph's cost (0.5 sum of squared whitened
            residuals, robust) at the start and the end.
        outliers: observations detached afterwards.
        ms: wall time, milliseconds.
    """

    moved: tuple[int, ...]
    fixed: tuple[int, ...]
    n_points: int
    iterations: int
    error_before: float
    error_after: float
    outliers: int
    ms: float


def _window(kmap: KeyframeMap, newest: int, config: LocalBundleConfig
            ) -> tuple[list[int], list[int], list[int]]:
    """(moving keyframes, fixed keyframes, points) of the local BA about ``newest``."""
    moving = [newest, *kmap.best_covisible(newest, config.keyframes - 1)]
    moving_set = set(moving)
    segment = kmap.keyframes[newest].segment
    seen: set[int] = set()
    for k in moving:
        ids = kmap.keyframes[k].point_ids
        seen.update(int(p) for p in ids[ids >= 0])
    shared: dict[int, int] = {}
    for pid in seen:
        for k in kmap.points[pid].observations:
            if k not in moving_set and kmap.keyframes[k].segment == segment:
                shared[k] = shared.get(k, 0) + 1
    fixed = sorted(shared, key=lambda k: (-shared[k], -k))[:config.fixed_keyframes]
    if len(fixed) < 2:  # the gauge and the scale need two fixed views
        oldest = sorted(moving)
        while len(fixed) < 2 and len(oldest) > 1:
            k = oldest.pop(0)
            moving.remove(k)
            fixed.append(k)
    in_graph = set(moving) | set(fixed)
    views = {p: sum(k in in_graph for k in kmap.points[p].observations) for p in seen}
    points = sorted((p for p, n in views.items() if n >= config.min_observations),
                    key=lambda p: (-views[p], p))[:config.max_points]
    return moving, fixed, sorted(points)


def local_bundle_adjust(kmap: KeyframeMap, camera: CameraModel, newest: int,
                        config: LocalBundleConfig, deadline_s: float | None = None,
                        scale_factor: float = 1.2) -> LocalBundleResult | None:
    """Refine the keyframes about ``newest`` and their points in place (module docstring).

    Args:
        kmap: the map (keyframe poses and point positions are updated).
        camera: for the focal lengths (pixel noise to normalised coordinates).
        newest: the keyframe whose window is adjusted.
        scale_factor: the ORB pyramid's step (``orb.scale_factor``): a keypoint found at
            level l has the pixel std ``sigma_pixel * scale_factor**l``.
        deadline_s: ``time.perf_counter()`` past which no iteration starts (None: all
            ``config.iterations``).

    Returns:
        What was done, or None when there was nothing to adjust (no point seen twice, a
        single keyframe, or gtsam failed: the map is then unchanged).
    """
    t0 = time.perf_counter()
    moving, fixed, points = _window(kmap, newest, config)
    if not moving or not points:
        return None
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    calibration = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
    noises: dict[int, gtsam.noiseModel.Base] = {}

    def noise(octave: int) -> gtsam.noiseModel.Base:
        if octave not in noises:
            sigma = config.sigma_pixel * scale_factor**octave
            model: gtsam.noiseModel.Base = gtsam.noiseModel.Diagonal.Sigmas(
                np.array([sigma / camera.fx, sigma / camera.fy]))
            if config.huber_k > 0:
                model = gtsam.noiseModel.Robust.Create(
                    gtsam.noiseModel.mEstimator.Huber.Create(config.huber_k), model)
            noises[octave] = model
        return noises[octave]
    fixed_noise = gtsam.noiseModel.Isotropic.Sigma(6, _FIXED_SIGMA)
    for k in (*moving, *fixed):
        pose = pose_to_gtsam(kmap.keyframes[k].T_w_c)
        values.insert(X(k), pose)
        if k in fixed:
            graph.add(gtsam.PriorFactorPose3(X(k), pose, fixed_noise))
    in_graph = set(moving) | set(fixed)
    # (point, keyframe, keypoint, the level's pixel std over sigma_pixel)
    observations: list[tuple[int, int, int, float]] = []
    for pid in points:
        point = kmap.points[pid]
        values.insert(L(pid), point.p_w)
        for k, idx in point.observations.items():
            if k not in in_graph:
                continue
            features = kmap.keyframes[k].features
            xy = features.xy_n[idx]
            octave = int(features.octave[idx]) if features.octave is not None else 0
            graph.add(gtsam.GenericProjectionFactorCal3_S2(
                gtsam.Point2(float(xy[0]), float(xy[1])), noise(octave), X(k), L(pid),
                calibration))
            observations.append((pid, k, idx, scale_factor**octave))
        depth = float(np.linalg.norm(point.p_w - kmap.keyframes[newest].T_w_c[:3, 3]))
        graph.add(gtsam.PriorFactorPoint3(
            L(pid), point.p_w, gtsam.noiseModel.Isotropic.Sigma(3, max(depth, 1e-6))))
    params = gtsam.LevenbergMarquardtParams()
    try:
        optimiser = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        before = float(optimiser.error())
        previous = before
        iterations = 0
        while iterations < config.iterations:
            if deadline_s is not None and time.perf_counter() > deadline_s:
                break
            optimiser.iterate()
            iterations += 1
            error = float(optimiser.error())
            if previous - error <= params.getRelativeErrorTol() * previous:
                break
            previous = error
        result = optimiser.values()
    except RuntimeError:  # an indeterminate system: the map stays as it was
        return None
    after = float(optimiser.error())
    if iterations == 0 or not np.isfinite(after) or after > before:
        return None
    for k in moving:
        kf = kmap.keyframes[k]
        T = pose_from_gtsam(result.atPose3(X(k)))
        kf.set_pose(Sim3(kf.S_w_c.s, T[:3, :3].copy(), T[:3, 3].copy()))
    for pid in points:
        kmap.points[pid].p_w = np.asarray(result.atPoint3(L(pid)), dtype=np.float64).copy()
    outliers = _detach_outliers(kmap, camera, observations, config)
    return LocalBundleResult(tuple(moving), tuple(fixed), len(points), iterations, before,
                             after, outliers, (time.perf_counter() - t0) * 1e3)


def _detach_outliers(kmap: KeyframeMap, camera: CameraModel,
                     observations: list[tuple[int, int, int, float]],
                     config: LocalBundleConfig) -> int:
    """Detach the observations beyond the chi2 bound (module docstring); their count."""
    if not observations:
        return 0
    p_w = np.array([kmap.points[pid].p_w for pid, _, _, _ in observations])
    R = np.array([kmap.keyframes[k].T_w_c[:3, :3] for _, k, _, _ in observations])
    t = np.array([kmap.keyframes[k].T_w_c[:3, 3] for _, k, _, _ in observations])
    xy_obs = np.array([kmap.keyframes[k].features.xy_n[i] for _, k, i, _ in observations])
    level = np.array([s for _, _, _, s in observations])
    p_c = np.einsum("nji,nj->ni", R, p_w - t)  # R^T (p_w - t)
    z = p_c[:, 2]
    xy = p_c[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
    f = np.array([camera.fx, camera.fy]) / config.sigma_pixel
    chi2 = np.sum(((xy - xy_obs) * f / level[:, None]) ** 2, axis=1)
    bad = np.flatnonzero((z <= 0) | (chi2 > config.outlier_chi2))
    for n in bad:
        pid, k, _, _ = observations[n]
        kmap.detach(k, pid)
    return int(bad.size)
