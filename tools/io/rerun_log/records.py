"""What the Rerun logger draws, as plain arrays: one camera pose, one map, one frame's
feature overlay, one backend snapshot. Built from the front end's
:class:`~monoslam.filters.estimate.Estimate` offline (here) or from the service's JSON
messages live (``monoslam.tools.live.viewer``), so both paths log the same entities.

Also the geometry the drawing needs: 3-sigma ellipsoids of 3x3 covariances, 3-sigma
ellipses of 2x2 innovation covariances as polylines, and the per-frame NIS.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.estimate import Estimate
from monoslam.filters.estimate import mean_inlier_nis as nis_per_measurement
from monoslam.filters.geometry import rotmat_to_quat
from monoslam.service.annotate import feature_status

N_SIGMA = 3.0
# The search outcome of a feature in its frame, as monoslam.service.annotate names it.
FEATURE_STATUSES = ("matched", "rejected", "missed", "not_searched", "not_predicted")
TRACKING_LEVELS = {"lost": 0.0, "initialising": 1.0, "tracking": 2.0}


@dataclass(frozen=True)
class PoseRecord:
    """One processed frame of one camera.

    Attributes:
        frame: sequence number (service) or frame index (offline).
        stamp_s: capture time, s.
        position_w: (3,) camera centre in the world frame.
        q_wc_wxyz: (4,) camera-to-world orientation, scalar first.
        cov_position_w: (3, 3) position covariance, world frame, or None.
        state: ``initialising`` / ``tracking`` / ``lost``.
        n_features: features in the state; n_matched: measured (inliers) this frame.
        latency_ms: named latencies (``frontend``, ``total``, ``end_to_end``...), ms.
        nis: mean normalised innovation squared per measurement (chi2(2): 2 expected),
            or None when not known.
        reinitialised / relocalised: events of this frame.
        multiview_start: the new map of this frame is a multi-view start replacing the
            provisional map (``Estimate.multiview_start``; ``reinitialised`` too).
    """

    frame: int
    stamp_s: float
    position_w: np.ndarray
    q_wc_wxyz: np.ndarray
    cov_position_w: np.ndarray | None
    state: str
    n_features: int
    n_matched: int
    latency_ms: dict[str, float] = field(default_factory=dict)
    nis: float | None = None
    reinitialised: bool = False
    relocalised: bool = False
    multiview_start: bool = False

    @property
    def finite(self) -> bool:
        return bool(np.all(np.isfinite(self.position_w)) and np.all(np.isfinite(self.q_wc_wxyz)))


@dataclass(frozen=True)
class MapRecord:
    """The map of one frame: N features.

    Attributes:
        frame, stamp_s: the frame it belongs to.
        ids: (N,) feature ids; p_w: (N, 3) positions; cov_p_w: (N, 3, 3) covariances.
        inverse_depth: (N,) True for inverse-depth features, False for XYZ.
        status: (N,) one of FEATURE_STATUSES (live: ``matched`` / ``not_searched``
            (predicted in view, not matched) / ``not_predicted``).
    """

    frame: int
    stamp_s: float
    ids: np.ndarray
    p_w: np.ndarray
    cov_p_w: np.ndarray
    inverse_depth: np.ndarray
    status: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class OverlayRecord:
    """The image-plane drawing of one frame (offline only: the live map message carries
    no pixels). M features predicted in view.

    Attributes:
        ids: (M,); status: (M,) FEATURE_STATUSES; inverse_depth: (M,) bool.
        uv_predicted: (M, 2) px; S: (M, 2, 2) innovation covariances (NaN when none);
        uv_measured: (M, 2) px, NaN where nothing was measured.
    """

    ids: np.ndarray
    status: np.ndarray
    inverse_depth: np.ndarray
    uv_predicted: np.ndarray
    S: np.ndarray
    uv_measured: np.ndarray


@dataclass(frozen=True)
class BackendRecord:
    """One optimised snapshot of the backend (``monoslam/<camera>/backend/trajectory``).

    Attributes:
        kind: ``isam2`` / ``batch`` / ``fixed_lag``.
        frame_indices: (K,) keyframe frame numbers; stamps_s: (K,).
        T_w_c: (K, 4, 4) optimised keyframe poses; landmarks_p_w: (L, 3).
        loop_closures: (C, 2) pairs of keyframe frame numbers joined by a loop closure
            (empty when the message has none).
    """

    kind: str
    frame_indices: np.ndarray
    stamps_s: np.ndarray
    T_w_c: np.ndarray
    landmarks_p_w: np.ndarray
    loop_closures: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=int))


def pose_from_estimate(estimate: Estimate, latency_ms: dict[str, float] | None = None
                       ) -> PoseRecord:
    T = np.asarray(estimate.T_w_c, dtype=np.float64)
    return PoseRecord(
        frame=int(estimate.frame_index), stamp_s=float(estimate.timestamp),
        position_w=T[:3, 3].copy(), q_wc_wxyz=rotmat_to_quat(T[:3, :3]),
        cov_position_w=np.asarray(estimate.pose_cov_w, dtype=np.float64)[:3, :3].copy(),
        state=str(estimate.state), n_features=estimate.n_features_in_state,
        n_matched=estimate.n_measured, latency_ms=dict(latency_ms or {}),
        nis=nis_per_measurement(estimate), reinitialised=bool(estimate.reinitialised),
        relocalised=bool(estimate.relocalised),
        multiview_start=bool(estimate.multiview_start),
    )


def map_from_estimate(estimate: Estimate) -> MapRecord:
    feats = estimate.features
    n = len(feats)
    return MapRecord(
        frame=int(estimate.frame_index), stamp_s=float(estimate.timestamp),
        ids=np.array([f.feature_id for f in feats], dtype=np.int64),
        p_w=np.array([f.p_w for f in feats], dtype=np.float64).reshape(n, 3),
        cov_p_w=np.array([f.cov_p_w for f in feats], dtype=np.float64).reshape(n, 3, 3),
        inverse_depth=np.array([f.parametrisation == "inverse_depth" for f in feats], bool),
        status=np.array([feature_status(f) for f in feats], dtype=object),
    )


def overlay_from_estimate(estimate: Estimate) -> OverlayRecord:
    feats = [f for f in estimate.features if f.uv_predicted is not None]
    m = len(feats)
    nan2 = np.full(2, np.nan)
    return OverlayRecord(
        ids=np.array([f.feature_id for f in feats], dtype=np.int64),
        status=np.array([feature_status(f) for f in feats], dtype=object),
        inverse_depth=np.array([f.parametrisation == "inverse_depth" for f in feats], bool),
        uv_predicted=np.array([f.uv_predicted for f in feats], dtype=np.float64).reshape(m, 2),
        S=np.array([f.S if f.S is not None else np.full((2, 2), np.nan) for f in feats],
                   dtype=np.float64).reshape(m, 2, 2),
        uv_measured=np.array([f.uv_measured if f.uv_measured is not None else nan2
                              for f in feats], dtype=np.float64).reshape(m, 2),
    )


def ellipsoids(cov: np.ndarray, n_sigma: float = N_SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """Half-sizes and orientations of the ``n_sigma`` ellipsoids of 3x3 covariances.

    Args:
        cov: (N, 3, 3) symmetric covariances (non-finite entries give zero-size ellipsoids).
    Returns:
        half_sizes: (N, 3) along the principal axes; q_xyzw: (N, 4) rotations taking the
        ellipsoid's axes to the world (Rerun's quaternion order, scalar last).
    """
    cov = np.asarray(cov, dtype=np.float64).reshape(-1, 3, 3)
    good = np.all(np.isfinite(cov), axis=(1, 2))
    safe = np.where(good[:, None, None], 0.5 * (cov + np.swapaxes(cov, 1, 2)), np.eye(3))
    vals, vecs = np.linalg.eigh(safe)
    half = n_sigma * np.sqrt(np.clip(vals, 0.0, None))
    half[~good] = 0.0
    det = np.linalg.det(vecs)
    vecs[:, :, 2] *= np.sign(det)[:, None]  # a proper rotation
    q_wxyz = rotmat_to_quat(vecs).reshape(-1, 4)
    return half, q_wxyz[:, [1, 2, 3, 0]]


def ellipse_polylines(centres_px: np.ndarray, S: np.ndarray, n_sigma: float = N_SIGMA,
                      n_points: int = 33) -> np.ndarray:
    """(M, n_points, 2) closed polylines of the ``n_sigma`` ellipses of 2x2 covariances
    around ``centres_px`` (M, 2): ``c + n_sigma * L [cos t, sin t]`` with ``S = L L^T``."""
    S = np.asarray(S, dtype=np.float64).reshape(-1, 2, 2)
    vals, vecs = np.linalg.eigh(0.5 * (S + np.swapaxes(S, 1, 2)))
    L = vecs * np.sqrt(np.clip(vals, 0.0, None))[:, None, :]
    t = np.linspace(0.0, 2.0 * np.pi, n_points)
    unit = np.stack([np.cos(t), np.sin(t)])  # (2, n_points)
    return np.asarray(centres_px)[:, None, :] + n_sigma * np.einsum("mij,jt->mti", L, unit)


def overlay_from_map(m: MapRecord, T_w_c: np.ndarray, camera: CameraModel) -> OverlayRecord:
    """The image-plane drawing of a map message (live, where no pixels are sent): each
    feature in front of the camera and inside the image, projected through the camera
    model at pose ``T_w_c`` (4, 4). Without ellipses: the search ellipse S needs the
    camera-feature cross-covariances, which the map message does not carry, and the
    projected marginal ``J cov_p_w J^T`` is no substitute (the world-frame marginals
    grow with the camera's drift while S stays small: they are correlated)."""
    T = np.asarray(T_w_c, dtype=np.float64)
    R_wc, t_w = T[:3, :3], T[:3, 3]
    p_c = (m.p_w - t_w) @ R_wc  # R_wc^T (p_w - t_w), row-wise
    uv, _ = camera.project(p_c)
    ok = (p_c[:, 2] > 1e-9) & camera.in_image(uv) & np.all(np.isfinite(uv), axis=1)
    k = int(ok.sum())
    return OverlayRecord(ids=m.ids[ok], status=m.status[ok], inverse_depth=m.inverse_depth[ok],
                         uv_predicted=uv[ok], S=np.full((k, 2, 2), np.nan),
                         uv_measured=np.full((k, 2), np.nan))
