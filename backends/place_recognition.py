"""Which keyframe is this image, and where is the camera: candidates, matches, verified PnP.

1. Candidates: the keyframes whose bag of words scores highest against the query's
   (Galvez-Lopez and Tardos 2012; :mod:`monoslam.backends.vocabulary`), at least
   ``min_score``, best ``candidates`` first. Before the vocabulary exists (a map of a few
   keyframes) every keyframe is a candidate, newest first.
2. Matches: the query's ORB descriptors against the keypoints with a map point in the
   candidate and its four most covisible keyframes (Lowe ratio, a second nearest of the
   same point does not count), one query keypoint per point.
3. Verification: PnP RANSAC on those 2D-3D matches, refinement, then the acceptance test:
   at least ``min_inliers`` inliers, an inlier ratio of ``min_inlier_ratio`` and an RMS
   reprojection error of at most ``max_rms_px``. Nothing is accepted without that fit
   (a random image or another room gives a handful of chance inliers at best).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from monoslam.filters.camera import CameraModel

from .keyframe_map import KeyframeMap
from .map_config import VerificationConfig
from .map_geometry import PnpResult, solve_pnp
from .orb_features import ImageFeatures, match_descriptors
from .vocabulary import scores


@dataclass(frozen=True)
class PlaceMatch:
    """A verified recognition.

    Attributes:
        keyframe_id: the candidate that was verified.
        score: its bag-of-words score (nan without a vocabulary).
        pnp: the fit (pose in the map frame, inliers, sigmas).
        query_index: (K,) inlier keypoints of the query.
        point_ids: (K,) the map points they matched.
        n_matches: 2D-3D matches tried by RANSAC.
    """

    keyframe_id: int
    score: float
    pnp: PnpResult
    query_index: np.ndarray
    point_ids: np.ndarray
    n_matches: int


def candidates(kmap: KeyframeMap, query: ImageFeatures, config: VerificationConfig,
               allowed: set[int] | None = None,
               min_score: float | None = None) -> list[tuple[int, float]]:
    """[(keyframe id, score)] best first (module docstring, step 1)."""
    floor = config.min_score if min_score is None else min_score
    if kmap.vocabulary is None:
        recent = sorted((k for k in kmap.keyframes if allowed is None or k in allowed),
                        reverse=True)
        return [(k, float("nan")) for k in recent[: config.candidates]]
    ids, db = kmap.bow_database()
    if ids.size == 0:
        return []
    bow, _ = kmap.vocabulary.transform(query.descriptors)
    s = scores(bow, db)
    order = np.argsort(-s, kind="stable")
    out = []
    for n in order:
        k = int(ids[n])
        if allowed is not None and k not in allowed:
            continue
        if s[n] < floor:
            break
        out.append((k, float(s[n])))
        if len(out) == config.candidates:
            break
    return out


def verify(kmap: KeyframeMap, camera: CameraModel, query: ImageFeatures, kf_id: int,
           config: VerificationConfig, min_inliers: int | None = None,
           seed: int = 0) -> tuple[PnpResult, np.ndarray, np.ndarray, int] | None:
    """Match ``query`` to keyframe ``kf_id``'s neighbourhood and fit a pose (steps 2-3).
    Returns (fit, query indices, point ids, matches) or None when the test fails."""
    need = config.min_inliers if min_inliers is None else min_inliers
    local = [kf_id, *kmap.best_covisible(kf_id, 4, same_segment=False)]
    desc, pids = kmap.local_rows(local)
    if len(pids) < need:
        return None
    qi, ti = match_descriptors(query.descriptors, desc, config.max_hamming, config.ratio,
                               train_groups=pids)
    if qi.size < need:
        return None
    # one query keypoint per point: the first (closest) match kept
    point = pids[ti]
    _, first = np.unique(point, return_index=True)
    first = np.sort(first)
    qi, point = qi[first], point[first]
    if qi.size < need:
        return None
    fit = solve_pnp(camera, query.xy_n[qi], kmap.point_positions(point), config.ransac_px,
                    config.ransac_iterations, seed)
    if fit is None:
        return None
    n_in = fit.inliers.size
    if (n_in < need or n_in < config.min_inlier_ratio * qi.size
            or fit.rms_px > config.max_rms_px):
        return None
    return fit, qi[fit.inliers], point[fit.inliers], int(qi.size)


def recognise(kmap: KeyframeMap, camera: CameraModel, query: ImageFeatures,
              config: VerificationConfig, allowed: set[int] | None = None,
              min_score: float | None = None, min_inliers: int | None = None,
              seed: int = 0) -> PlaceMatch | None:
    """The first candidate that passes verification, or None."""
    if len(query) < config.min_inliers:
        return None
    for kf_id, score in candidates(kmap, query, config, allowed, min_score):
        found = verify(kmap, camera, query, kf_id, config, min_inliers, seed)
        if found is not None:
            fit, qi, pids, n = found
            return PlaceMatch(kf_id, score, fit, qi, pids, n)
    return None
