"""JSON messages the service publishes: pose, map and status (documented in README.md).

Each ``*_message`` function builds a plain dict (numbers and lists only) from the front
end's :class:`~monoslam.filters.estimate.Estimate`; :func:`to_json` / :func:`from_json`
are the byte encodings. Quaternions are ``q_wc`` scalar first (w, x, y, z), named so.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from monoslam.filters.estimate import Estimate, TrackingState, mean_inlier_nis
from monoslam.filters.geometry import rotmat_to_quat

POSE_SCHEMA = "monoslam/pose/1"
POSE_OPTIMISED_SCHEMA = "monoslam/pose_optimised/1"
MAP_SCHEMA = "monoslam/map/1"
STATUS_SCHEMA = "monoslam/status/1"


def _floats(a: np.ndarray | None, ndigits: int = 9) -> list[float] | None:
    if a is None:
        return None
    return [round(float(v), ndigits) for v in np.asarray(a, dtype=np.float64).ravel()]


def _round(v: float | None, ndigits: int = 4) -> float | None:
    return None if v is None else round(v, ndigits)


NO_POSE_VARIANCE = 1e5
"""m^2: a position this uncertain is no pose (the placeholder's is 1e6)."""


def has_pose(estimate: Estimate) -> bool:
    """False for the placeholder estimate of a front end that has no filter (looking for
    its target, initialising, relocalising: ``filters/frontend._estimate`` then repeats
    the last pose, the origin after a start or a reset, with no feature in its state and
    a covariance of 1e6 m^2, rad^2)."""
    if estimate.state == TrackingState.TRACKING or estimate.n_features_in_state > 0:
        return True
    cov = estimate.pose_cov_w
    return cov is not None and bool(np.max(np.diag(np.asarray(cov))) < NO_POSE_VARIANCE)


def pose_message(
    camera: str,
    estimate: Estimate,
    seq: int,
    latency_ms: dict[str, float],
    sent_ns: int,
) -> dict[str, Any]:
    """One pose message.

    Args:
        camera: camera name.
        estimate: the front end's output for the frame.
        seq: sequence number of the frame (from its header).
        latency_ms: ``receive_to_start`` (waiting), ``frontend`` and ``total`` (sample
            received to pose published), milliseconds.
        sent_ns: the frame's publish wall-clock time (header), echoed so that a client
            can measure end-to-end latency on the same clock.
    """
    T = np.asarray(estimate.T_w_c, dtype=np.float64)
    valid = has_pose(estimate)
    return {
        "schema": POSE_SCHEMA,
        "camera": camera,
        "seq": int(seq),
        "stamp_s": float(estimate.timestamp),
        # no pose (null position, orientation and covariance) while the front end has no
        # filter: never a made-up pose at the origin
        "valid": valid,
        "position_w": _floats(T[:3, 3]) if valid else None,
        "q_wc_wxyz": _floats(rotmat_to_quat(T[:3, :3])) if valid else None,
        "pose_cov_w": _floats(estimate.pose_cov_w, 12) if valid else None,
        "v_w": _floats(estimate.v_w),
        "omega_c": _floats(estimate.omega_c),
        "state": str(estimate.state),
        "n_features": int(estimate.n_features_in_state),
        "n_matched": int(estimate.n_measured),
        "reinitialised": bool(estimate.reinitialised),
        # the new map is a multi-view start replacing the provisional one, not a restart
        # after a loss (``Estimate.multiview_start``; false for other front ends)
        "multiview_start": bool(estimate.multiview_start),
        # the front end re-found its pose in its map (Williams et al. 2007) on this frame;
        # False for front ends that cannot relocalise
        "relocalised": bool(estimate.relocalised),
        "nis": _round(mean_inlier_nis(estimate)),
        "latency_ms": {k: round(float(v), 3) for k, v in latency_ms.items()},
        "sent_ns": int(sent_ns),
    }


def optimised_pose_message(pose: dict[str, Any], optimised: Any) -> dict[str, Any]:
    """The optimised pose of one frame (``monoslam/<camera>/pose_optimised``): the frame's
    pose message (:func:`pose_message`) with the pose replaced by ``optimised``
    (``backends/mapping/optimised.OptimisedPose``: the newest optimised keyframe composed
    with the EKF's motion since, in the map's frame), plus ``source`` (``ekf`` while no
    optimised keyframe applies, ``local_ba``, ``loop``, ``reanchor``), ``keyframe_age_s``
    (frame time minus that keyframe's, s; null for ``ekf``), ``keyframe_stamp_s`` and
    ``scale`` (map units per EKF unit). The covariance is the EKF's (null when
    ``source`` is not ``ekf``: the optimisation gives none here)."""
    message = dict(pose)
    T = np.asarray(optimised.T_w_c, dtype=np.float64)
    valid = bool(message["valid"]) and bool(np.all(np.isfinite(T)))
    message.update(
        schema=POSE_OPTIMISED_SCHEMA, valid=valid,
        position_w=_floats(T[:3, 3]) if valid else None,
        q_wc_wxyz=_floats(rotmat_to_quat(T[:3, :3])) if valid else None,
        pose_cov_w=message["pose_cov_w"] if optimised.source == "ekf" else None,
        source=str(optimised.source),
        keyframe_age_s=_round(optimised.keyframe_age_s, 6),
        keyframe_stamp_s=optimised.keyframe_stamp_s,
        scale=_round(float(optimised.scale), 9),
    )
    return message


def map_message(camera: str, estimate: Estimate, seq: int) -> dict[str, Any]:
    """The map of one frame: every feature with id, position, 3x3 covariance (row-major)
    and status (``parametrisation``, ``matched``, ``predicted`` in view, ``searched``:
    false for a feature predicted in view but not searched this frame)."""
    features = []
    for f in estimate.features:
        features.append({
            "id": int(f.feature_id),
            "p_w": _floats(f.p_w),
            "cov_p_w": _floats(f.cov_p_w, 12),
            "parametrisation": f.parametrisation,
            "matched": bool(f.matched),
            "predicted": f.uv_predicted is not None,
            "searched": bool(f.searched) and f.S is not None,
        })
    return {
        "schema": MAP_SCHEMA,
        "camera": camera,
        "seq": int(seq),
        "stamp_s": float(estimate.timestamp),
        "features": features,
    }


def to_json(message: dict[str, Any]) -> bytes:
    """Compact UTF-8 JSON bytes."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode("utf-8")


def from_json(data: bytes) -> dict[str, Any]:
    """Parse a message; ValueError when it is not a JSON object."""
    value = json.loads(data.decode("utf-8"))
    if not isinstance(value, dict):
        raise ValueError("message is not a JSON object")
    return value


def safe_json(message: dict[str, Any]) -> bytes:
    """Like :func:`to_json` but non-finite numbers (a diverged filter) become null."""

    def clean(v: Any) -> Any:
        if isinstance(v, float):
            return v if np.isfinite(v) else None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    return to_json(clean(message))
