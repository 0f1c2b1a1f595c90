"""The per-frame output of the front end: what the service streams and the backend consumes.

Frames: ``T_w_c`` maps camera points to the world (camera z forward, x right, y down).
The 6x6 ``pose_cov_w`` is the covariance of the pose error (delta_r_w, delta_theta_w):
position error in the world frame (metres) first, then a small rotation in the world frame
(radians, left perturbation R = exp([delta_theta_w]x) R_hat). Backends that use another
tangent order (GTSAM: rotation first, body frame) convert in ``monoslam.backends``.
"""

from __future__ import annotations

import enum
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np


class TrackingState(enum.StrEnum):
    """Health of the filter: ``initialising`` until enough features are measured,
    ``tracking`` while they are, ``lost`` when measurements or innovation statistics fail
    (the front end then re-initialises)."""

    INITIALISING = "initialising"
    TRACKING = "tracking"
    LOST = "lost"


@dataclass(frozen=True)
class FeatureReport:
    """One map feature as seen in one frame.

    Attributes:
        feature_id: stable integer id (the landmark key for the backend).
        p_w: (3,) position in the world frame; for an inverse-depth feature the point at its
            current depth estimate.
        cov_p_w: (3, 3) position covariance in the world frame (first-order for
            inverse-depth features).
        parametrisation: ``"inverse_depth"`` or ``"xyz"``.
        uv_predicted: (2,) predicted pixel, or None when not predicted in view.
        S: (2, 2) innovation covariance in pixels^2 (the search ellipse), or None.
        uv_measured: (2,) matched pixel (distorted, as observed), or None.
        matched: True when the measurement was accepted by the update (an inlier).
        searched: False for a feature predicted in view but not searched this frame (its
            gate too large, or beyond ``max_searched_per_frame``); meaningful with ``S``.
    """

    feature_id: int
    p_w: np.ndarray
    cov_p_w: np.ndarray
    parametrisation: str
    uv_predicted: np.ndarray | None = None
    S: np.ndarray | None = None
    uv_measured: np.ndarray | None = None
    matched: bool = False
    searched: bool = True


@dataclass(frozen=True)
class Estimate:
    """The front end's result for one frame.

    Attributes:
        timestamp: capture time in seconds.
        frame_index: index of the frame in its sequence (or the service's sequence number).
        T_w_c: (4, 4) camera-to-world pose.
        pose_cov_w: (6, 6) covariance of (delta_r_w, delta_theta_w), see module docstring.
        v_w: (3,) linear velocity in the world frame, m/s (in map units when unscaled).
        omega_c: (3,) angular velocity in the camera frame, rad/s.
        state: tracking health.
        features: every feature in the state (and those reported in initialisation).
        timing_ms: per-stage wall time of this frame, e.g. predict/search/update/map,
            ``total``; and ``cpu``, the CPU time the front end's thread spent on the frame
            (on a shared, loaded machine wall times grow with the other processes' load,
            CPU times much less).
        reinitialised: True on the frame where the filter was restarted with a new map.
        multiview_start: True on the frame where a multi-view start replaced the
            provisional map that ran while it was pending (``reinitialised`` is True
            too: the map is new, in the provisional map's frame at the reconstruction's
            scale; not a loss of tracking).
        relocalised: True on the frame where the filter was restarted from a
            relocalisation in the map's world frame (``filters.relocalisation``).
    """

    timestamp: float
    frame_index: int
    T_w_c: np.ndarray
    pose_cov_w: np.ndarray
    v_w: np.ndarray
    omega_c: np.ndarray
    state: TrackingState
    features: tuple[FeatureReport, ...] = ()
    timing_ms: dict[str, float] = field(default_factory=dict)
    reinitialised: bool = False
    relocalised: bool = False
    multiview_start: bool = False

    @property
    def n_features_in_state(self) -> int:
        return len(self.features)

    @property
    def n_measured(self) -> int:
        return sum(1 for f in self.features if f.matched)

    def observations(self) -> dict[int, np.ndarray]:
        """Matched (inlier) pixel measurements by feature id: {id: (2,) pixel}."""
        return {
            f.feature_id: f.uv_measured
            for f in self.features
            if f.matched and f.uv_measured is not None
        }


def inlier_innovations(estimate: Estimate) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """(feature id, nu (2,), S (2, 2)) of each inlier of the frame that carries all three
    of ``uv_measured``, ``uv_predicted`` and ``S``: ``nu = uv_measured - uv_predicted``
    (pixels) and ``S`` the innovation covariance at the prediction."""
    for f in estimate.features:
        if f.matched and f.S is not None and f.uv_measured is not None \
                and f.uv_predicted is not None:
            nu = np.asarray(f.uv_measured, dtype=np.float64) - np.asarray(f.uv_predicted)
            yield int(f.feature_id), nu, np.asarray(f.S, np.float64)


def inlier_nis_values(estimate: Estimate) -> list[float]:
    """``nu^T S^-1 nu`` of each of :func:`inlier_innovations` (a singular S is left out):
    chi2(2) for a consistent filter."""
    values = []
    for _, nu, S in inlier_innovations(estimate):
        try:
            values.append(float(nu @ np.linalg.solve(S, nu)))
        except np.linalg.LinAlgError:
            continue
    return values


def mean_inlier_nis(estimate: Estimate) -> float | None:
    """Mean normalised innovation squared of the frame's inliers
    (:func:`inlier_nis_values`). chi2(2): about 2 for a consistent filter (1-point RANSAC
    keeps the low ones, so usually less). None when no inlier has them."""
    values = inlier_nis_values(estimate)
    return float(np.mean(values)) if values else None
