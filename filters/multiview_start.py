"""The multi-view start of a targetless map (PTAM / ORB-SLAM style).

Instead of starting the EKF on the first frame with features of guessed depth, corners of
a reference frame are tracked (``corner_tracks``) until the two-view test between the
reference and the current frame accepts the motion (``two_view_model``: ORB-SLAM's
homography / essential-matrix selection, the parallax and ambiguity checks; Mur-Artal et
al. 2015 sec. IV). Then (:func:`reconstruct`):

1. the accepted hypothesis fixes the last view and the points (unit baseline); every
   frame in between is resected from them by PnP (SQPnP, Terzakis and Lourakis 2020);
   an ambiguous planar pair goes through steps 2-3 under each solution, and the one
   that explains the tracks best is kept (:func:`hypothesis_cost`: the third and later
   views are what separates the two planar solutions);
2. the points are triangulated again from all views (DLT), and those with little
   parallax between the first and the last view (the two-view test's
   ``resolved_parallax_sigmas`` angular noise stds) are left out, as ORB-SLAM leaves them
   out of its first map;
3. a bundle adjustment over all views and points (``bundle_adjustment``) refines them
   and drops outlier tracks; its covariance is taken in the gauge first view fixed,
   baseline to the last view fixed;
4. the reconstruction is scaled to the convention below, and the EKF camera state at the
   last frame (pose, and velocity from the last two views, ``start_state``) is computed
   with the joint covariance of the camera state and the well-triangulated points.

Scale convention: the median depth of the reconstructed points in the last view (the
frame the EKF starts on) is ``median_depth_m``. The caller passes the inverse of the
depth prior's mode, 1 / ``features.rho0_inv_m``: new inverse-depth features then start
at the depth the map already has in the frame where they are added, before the adaptive
prior (``map_management.inverse_depth_prior``, the median depth of the visible mapped
features) takes over, and the two agree from the first frame. It is the convention of
ORB-SLAM's first map (median depth 1) and of ``first_motion`` (which scales the first
velocity so that the median corner lies at 1 / rho0), taken in the last view instead of
the first because that is where the filter continues. The covariance is in the gauge of
the first view and the baseline to the last view (``bundle_adjustment``): the map's scale
then has no uncertainty of its own, it is carried by the points' shared errors.

Which points enter the filter as XYZ: those whose depth std from the last view is below
``max_depth_rel_sigma`` of their depth (Civera et al. 2008: L = 4 sigma_d / d |cos a|
below 0.1 makes XYZ adequate, hence 0.025); the other adjusted points in inverse depth
anchored at the first view's centre, with the covariance the adjustment gives them
(:meth:`MultiViewStart.filter_coordinates`). The pixels in the last frame of the tracks
left out (too little parallax, outliers) are returned for ordinary new features.

When to start (:class:`MultiViewInitialiser`): the two-view test passes, the
reconstruction spans at least ``min_views`` views and keeps ``min_points`` points. A new
reference frame is taken when fewer than ``min_points`` tracks survive (ORB-SLAM's
rule); the caller gives up after ``max_wait_s`` and starts as without this module.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .bundle_adjustment import (
    POSE_DIM,
    BundleConfig,
    BundleCovariance,
    BundleResult,
    bundle_adjust,
    gauge_covariance,
)
from .camera import CameraModel
from .configuration import setting
from .corner_tracks import CornerTrackConfig, CornerTracks
from .gating import chi2_quantile
from .geometry import invert_pose
from .klt import KltConfig
from .start_rolling_shutter import corrected_pixels
from .start_state import camera_state, inverse_depth_from_points
from .state import CAMERA_DIM, FeatureKind
from .triangulation import (
    camera_centres_w,
    parallax_angles_rad,
    points_in_cameras,
    triangulate,
)
from .two_view_model import TwoViewConfig, TwoViewSolution, two_view_reconstruction

# failure reasons of reconstruct(), besides two_view_model's
RESECTION_FAILED = "resection failed"
FEW_POINTS_AFTER_BA = "few points after bundle adjustment"


@dataclass(frozen=True)
class MultiViewStartConfig:
    """The multi-view start (the ``frontend.multiview_start`` section)."""

    enabled: bool = setting(True, doc="start a targetless map from a multi-view "
                                       "reconstruction (multiview_start)")
    max_wait_s: float = setting(
        2.0, low=0.0, high=60.0,
        doc="give up (the caller starts as without it) when no start was found this long "
            "after the first frame, s")
    min_views: int = setting(
        3, low=2, high=1000,
        doc="views a start needs at least: in two, a track that slid along its epipolar "
            "line looks like a point at another depth; a third view tells them apart")
    min_points: int = setting(
        100, low=5, high=10000,
        doc="points the adjustment must keep (ORB-SLAM's 100 of its first map)")
    max_depth_rel_sigma: float = setting(
        0.025, low=1e-4, high=1.0,
        doc="XYZ points only below this depth std / depth (Civera 2008's linearity "
            "index 0.1 / 4)")
    rolling_shutter_passes: int = setting(
        2, low=0, high=10,
        doc="a rolling-shutter camera: corrections of the tracks to a global shutter, "
            "each followed by the reconstruction again (start_rolling_shutter)")
    corners: CornerTrackConfig = field(default_factory=CornerTrackConfig)
    two_view: TwoViewConfig = field(default_factory=TwoViewConfig)
    bundle: BundleConfig = field(default_factory=BundleConfig)


@dataclass(frozen=True)
class FilterCoordinates:
    """A start in the EKF's own coordinates: x = [x_v (13) | y_1 | ... | y_N] (n,) with
    y_i a point in XYZ (3) or inverse depth (6), ``kinds`` (N,), and the joint
    covariance P (n, n); the order is that of ``MultiViewStart.points_w``."""

    kinds: tuple[FeatureKind, ...]
    x: np.ndarray
    P: np.ndarray


@dataclass(frozen=True)
class MultiViewStart:
    """A reconstruction to start the EKF from, in the world frame of its first view.

    Attributes:
        frame_indices: (F,) the caller's labels of the views, reference first; the EKF
            starts on the last one.
        timestamps_s: (F,) their times.
        T_w_c: (F, 4, 4) camera-to-world pose of every view (T_w_c[0] = I).
        x_v: (13,) EKF camera state at the last view (r_w, q_wc, v_w, omega_c).
        P: (13 + 3N, 13 + 3N) joint covariance of x_v and the points (point i in rows
            13 + 3i .. 13 + 3i + 2).
        points_w: (N, 3) the adjusted points.
        xyz: (N,) bool, the points linear enough for XYZ (module docstring); the others
            are meant for inverse depth (:meth:`filter_coordinates`).
        track_index: (N,) each point's track (column of the ``uv_px`` given to
            :func:`reconstruct`).
        uv_px: (N, 2) their pixels in the last view (distorted, as tracked).
        uv_other_px: (M, 2) pixels in the last view of the other tracked corners (too
            little parallax, or outliers of the adjustment).
        model: "essential" or "homography", the two-view model that started it.
        parallax_deg: its parallax (``TwoViewSolution.parallax_deg``).
        sigma_px: the pixel noise std the covariance assumes.
        rms_px: the adjustment's final RMS residual per pixel coordinate.
        median_depth_m: the scale convention: median depth of the points in the last view.
    """

    frame_indices: np.ndarray
    timestamps_s: np.ndarray
    T_w_c: np.ndarray
    x_v: np.ndarray
    P: np.ndarray
    points_w: np.ndarray
    xyz: np.ndarray
    track_index: np.ndarray
    uv_px: np.ndarray
    uv_other_px: np.ndarray
    model: str
    parallax_deg: float
    sigma_px: float
    rms_px: float
    median_depth_m: float

    @property
    def start_frame(self) -> int:
        """The caller's label of the frame the EKF starts on."""
        return int(self.frame_indices[-1])

    @property
    def P_vv(self) -> np.ndarray:
        """(13, 13) covariance of the camera state."""
        return self.P[:CAMERA_DIM, :CAMERA_DIM]

    def point_covariances(self) -> np.ndarray:
        """(N, 3, 3) each point's marginal covariance."""
        n = self.points_w.shape[0]
        blocks = self.P[CAMERA_DIM:, CAMERA_DIM:].reshape(n, 3, n, 3)
        return np.asarray(blocks[np.arange(n), :, np.arange(n), :])

    def point_camera_covariances(self) -> np.ndarray:
        """(N, 3, 13) each point's cross-covariance with the camera state."""
        n = self.points_w.shape[0]
        return np.asarray(self.P[CAMERA_DIM:, :CAMERA_DIM].reshape(n, 3, CAMERA_DIM))

    def filter_coordinates(self, points: np.ndarray | None = None) -> FilterCoordinates:
        """The start as EKF state and covariance: XYZ points as they are, the others in
        inverse depth anchored at the first view's centre (``start_state``), the joint
        covariance carried through the (block-diagonal) Jacobian of that change.

        ``points`` (K,) indices into ``points_w``: only those points, in that order (the
        rows of the others are not formed; the filter carries a few dozen of the
        hundreds adjusted); None: all of them."""
        n = self.points_w.shape[0]
        chosen = np.arange(n) if points is None else np.asarray(points, dtype=np.intp)
        Y, J_y = inverse_depth_from_points(self.points_w[chosen], self.T_w_c[0, :3, 3])
        kinds = tuple(FeatureKind.XYZ if self.xyz[i] else FeatureKind.INVERSE_DEPTH
                      for i in chosen)
        sizes = np.array([k.value for k in kinds], dtype=np.intp)
        dim = CAMERA_DIM + int(sizes.sum())
        k = chosen.size
        J = np.zeros((dim, CAMERA_DIM + 3 * k))
        J[:CAMERA_DIM, :CAMERA_DIM] = np.eye(CAMERA_DIM)
        x = np.zeros(dim)
        x[:CAMERA_DIM] = self.x_v
        row = CAMERA_DIM
        for j, (i, kind) in enumerate(zip(chosen, kinds, strict=True)):
            col = CAMERA_DIM + 3 * j
            if kind == FeatureKind.XYZ:
                x[row:row + 3] = self.points_w[i]
                J[row:row + 3, col:col + 3] = np.eye(3)
            else:
                x[row:row + 6] = Y[j]
                J[row:row + 6, col:col + 3] = J_y[j]
            row += kind.value
        rows = np.concatenate([np.arange(CAMERA_DIM),
                               (CAMERA_DIM + 3 * chosen[:, None] + np.arange(3)).ravel()])
        P = J @ self.P[np.ix_(rows, rows)] @ J.T
        return FilterCoordinates(kinds, x, 0.5 * (P + P.T))


def _resect(points_w: np.ndarray, m: np.ndarray, focal_px: float) -> np.ndarray | None:
    """T_c_w (4, 4) of a view of points (K, 3) at normalised m (K, 2), or None.
    PnP works on ideal pixels (its convergence tests are in pixel units)."""
    K = np.array([[focal_px, 0.0, 0.0], [0.0, focal_px, 0.0], [0.0, 0.0, 1.0]])
    ok, rvec, tvec = cv2.solvePnP(points_w, m * focal_px, K, None, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec).reshape(3)
    return T


def _views_from_solution(sol: TwoViewSolution, m: np.ndarray, focal_px: float
                         ) -> tuple[np.ndarray, float] | None:
    """Poses (F, 4, 4) T_c_w of every view under a two-view hypothesis (first and last
    from it, the rest resected) and the total squared reprojection error of the
    resected views (normalised units), or None when a resection fails."""
    idx = np.flatnonzero(sol.triangulated)
    n_views = m.shape[0]
    T = np.tile(np.eye(4), (n_views, 1, 1))
    T[-1, :3, :3] = sol.R_c1_c0
    T[-1, :3, 3] = sol.t_c1_c0
    pts = sol.points_c0[idx]
    err = 0.0
    for j in range(1, n_views - 1):
        T_j = _resect(pts, m[j, idx], focal_px)
        if T_j is None:
            return None
        T[j] = T_j
        p_c = points_in_cameras(T_j[None], pts)[0]
        err += float(np.sum((p_c[:, :2] / p_c[:, 2:3] - m[j, idx]) ** 2))
    return T, err


def _adjust(T_c_w: np.ndarray, m: np.ndarray, uv_px: np.ndarray, inliers: np.ndarray,
            camera: CameraModel, config: MultiViewStartConfig
            ) -> tuple[np.ndarray, BundleResult] | None:
    """Steps 2-3 of the module docstring under one hypothesis (poses T_c_w (F, 4, 4)):
    the tracks (indices into the K of ``uv_px`` (F, K, 2), ``m`` their normalised
    coordinates) that enter and the adjustment, or None when too few points remain."""
    n_views, n_tracks = m.shape[:2]
    seen = np.broadcast_to(inliers, (n_views, n_tracks))
    points, ok = triangulate(T_c_w, m, seen)
    centres = camera_centres_w(T_c_w)
    safe = np.where(ok[:, None], points, 1.0)
    depth_ok = np.all(points_in_cameras(T_c_w, safe)[..., 2] > 0, axis=0)
    parallax = np.degrees(parallax_angles_rad(safe, centres[0], centres[-1]))
    min_parallax = np.degrees(config.two_view.resolved_parallax_sigmas
                              * config.two_view.track_sigma_px / camera.focal_px)
    idx = np.flatnonzero(ok & inliers & depth_ok & (parallax >= min_parallax))
    if idx.size < config.min_points:
        return None
    ba = bundle_adjust(T_c_w, points[idx], uv_px[:, idx], camera, config.bundle)
    if int(ba.kept.sum()) < config.min_points:
        return None
    return idx[ba.kept], ba


def hypothesis_cost(ba: BundleResult, n_tracks: int, n_views: int, sigma_px: float,
                    config: BundleConfig) -> float:
    """Negative log-likelihood (up to a constant) of ``n_tracks`` tracks seen in
    ``n_views`` views under an adjusted hypothesis: the kept points' squared residuals
    over ``sigma_px``^2, and for every other track (not triangulated, or dropped as an
    outlier) the chi2 bound of its 2 F residuals at ``outlier_probability``, the most an
    inlier costs (the truncated quadratic of MSAC, Torr and Zisserman 2000). Choosing
    the hypothesis of least adjusted cost alone would reward one that explains fewer
    tracks: a wrong planar solution keeps a consistent subset and drops the rest."""
    n_out = n_tracks - int(ba.kept.sum())
    bound = chi2_quantile(config.outlier_probability, 2 * n_views)
    return ba.cost / sigma_px**2 + n_out * bound


@dataclass(frozen=True)
class _Adjusted:
    """The chosen hypothesis after its adjustment.

    Attributes:
        T_c_w: (F, 4, 4) views, scaled to the convention (module docstring).
        points_w: (N, 3) the kept points, scaled alike.
        track_index: (N,) each point's track (column of the tracks given).
        ba: the adjustment's result, in its own (unscaled) units: its sigma_px, rms_px
            and cost are what the start reports.
        model: the two-view model ("essential" or "homography").
        parallax_deg: its parallax.
    """

    T_c_w: np.ndarray
    points_w: np.ndarray
    track_index: np.ndarray
    ba: BundleResult
    model: str
    parallax_deg: float


def reconstruct(uv_px: np.ndarray, timestamps_s: np.ndarray, frame_indices: np.ndarray,
                camera: CameraModel, config: MultiViewStartConfig, median_depth_m: float
                ) -> MultiViewStart | str:
    """The start from tracks seen in every view (module docstring), or the reason why
    not (a failure string of ``two_view_model`` or of this module).

    With a rolling shutter the tracks are corrected to the global-shutter camera of
    each view and reconstructed again, ``rolling_shutter_passes`` times
    (``start_rolling_shutter``); when a pass fails, so does the start (the parallax a
    rolling shutter fakes under rotation is gone from the corrected tracks). The
    covariance is the last pass's, of the tracks it adjusted. The result's ``uv_px``
    and ``uv_other_px`` are the tracked pixels all the same: they are where the
    features' patches are in the image, and the filter's own rolling-shutter model
    predicts them from the poses at the frames' timestamps.

    Args:
        uv_px: (F, K, 2) distorted pixels of K tracks in F >= 2 views, reference first.
        timestamps_s: (F,) times of the views, s, increasing.
        frame_indices: (F,) the caller's labels of the views.
        camera: the camera model.
        config: settings.
        median_depth_m: the scale convention (module docstring), m.
    """
    tracked = np.asarray(uv_px, dtype=np.float64)
    stamps = np.asarray(timestamps_s, dtype=np.float64)
    uv_fit = tracked
    found = _adjust_views(uv_fit, camera, config, median_depth_m)
    passes = config.rolling_shutter_passes if camera.rolling_shutter else 0
    for _ in range(passes):
        if isinstance(found, str):
            break
        uv_fit = corrected_pixels(tracked, invert_pose(found.T_c_w), stamps, camera)
        found = _adjust_views(uv_fit, camera, config, median_depth_m)
    if isinstance(found, str):
        return found
    return _start(found, uv_fit, tracked[-1], stamps, np.asarray(frame_indices), camera,
                  config, median_depth_m)


def _adjust_views(uv_px: np.ndarray, camera: CameraModel, config: MultiViewStartConfig,
                  median_depth_m: float) -> _Adjusted | str:
    """Steps 1-3 of the module docstring on tracks seen by a global shutter (uv_px
    (F, K, 2)), scaled to the convention, or the failure."""
    n_views, n_tracks = uv_px.shape[:2]
    rays, _ = camera.unproject(uv_px.reshape(-1, 2))
    m = rays[:, :2].reshape(n_views, n_tracks, 2)
    focal = camera.focal_px
    two_view = two_view_reconstruction(m[0], m[-1], focal, config.two_view)
    if two_view.failure is not None:
        return two_view.failure
    candidates = [c for c in (_views_from_solution(s, m, focal) for s in two_view.solutions)
                  if c is not None]
    if not candidates:
        return RESECTION_FAILED
    adjusted = [a for a in (_adjust(c[0], m, uv_px, two_view.inliers, camera, config)
                            for c in candidates) if a is not None]
    if not adjusted:
        return FEW_POINTS_AFTER_BA
    sigma = max(ba.sigma_px for _, ba in adjusted)
    idx, ba = min(adjusted, key=lambda a: hypothesis_cost(
        a[1], int(two_view.inliers.sum()), n_views, sigma, config.bundle))
    # the scale convention: median depth in the last view
    depth_last = points_in_cameras(ba.T_c_w[-1:], ba.points_w)[0, :, 2]
    k = median_depth_m / float(np.median(depth_last))
    T = ba.T_c_w.copy()
    T[:, :3, 3] *= k
    return _Adjusted(T, ba.points_w * k, idx, ba, two_view.model,
                     two_view.solutions[0].parallax_deg)


def _start(adjusted: _Adjusted, uv_fit_px: np.ndarray, uv_last_px: np.ndarray,
           timestamps_s: np.ndarray, frame_indices: np.ndarray, camera: CameraModel,
           config: MultiViewStartConfig, median_depth_m: float) -> MultiViewStart:
    """Step 4 of the module docstring: the covariance of the adjustment to the tracks
    it fitted (uv_fit_px (F, K, 2)) and the start; ``uv_last_px`` (K, 2) the tracked
    pixels of the last view."""
    T, pts, idx, ba = adjusted.T_c_w, adjusted.points_w, adjusted.track_index, adjusted.ba
    cov = gauge_covariance(T, pts, uv_fit_px[:, idx], camera, ba.sigma_px)
    # linear in XYZ: depth std along the last view's ray (Civera's index with cos a = 1)
    ray_w = pts - camera_centres_w(T[-1:])[0]
    dist = np.linalg.norm(ray_w, axis=1)
    u = ray_w / dist[:, None]
    sigma_d = np.sqrt(np.einsum("ni,nij,nj->n", u, cov.point_blocks(), u))
    x_v, P = _camera_and_points_covariance(T, cov, float(timestamps_s[-1] - timestamps_s[-2]))
    others = np.setdiff1d(np.arange(uv_last_px.shape[0]), idx)
    return MultiViewStart(
        frame_indices=frame_indices.copy(), timestamps_s=timestamps_s.copy(),
        T_w_c=invert_pose(T), x_v=x_v, P=P, points_w=pts,
        xyz=sigma_d < config.max_depth_rel_sigma * dist, track_index=idx,
        uv_px=uv_last_px[idx].copy(), uv_other_px=uv_last_px[others].copy(),
        model=adjusted.model, parallax_deg=adjusted.parallax_deg,
        sigma_px=ba.sigma_px, rms_px=ba.rms_px, median_depth_m=median_depth_m)


def _camera_and_points_covariance(T_c_w: np.ndarray, cov: BundleCovariance, dt_s: float
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """x_v (13,) at the last view and the joint covariance (13 + 3N, 13 + 3N) of x_v and
    the points, from the adjustment's covariance of the free poses and points."""
    n_free = T_c_w.shape[0] - 1
    x_v, J = camera_state(T_c_w[-2], T_c_w[-1], dt_s)
    # perturbation columns of the last two views among the free poses (view 0 is fixed)
    if n_free >= 2:
        cols = np.arange(POSE_DIM * (n_free - 2), POSE_DIM * n_free)
    else:  # the previous view is view 0, fixed: no perturbation of its own
        cols, J = np.arange(POSE_DIM), J[:, POSE_DIM:]
    n = CAMERA_DIM + cov.C_pp.shape[0]
    P = np.zeros((n, n))
    P[:CAMERA_DIM, :CAMERA_DIM] = J @ cov.C_cc[np.ix_(cols, cols)] @ J.T
    P[:CAMERA_DIM, CAMERA_DIM:] = J @ cov.C_cp[cols]
    P[CAMERA_DIM:, :CAMERA_DIM] = P[:CAMERA_DIM, CAMERA_DIM:].T
    P[CAMERA_DIM:, CAMERA_DIM:] = cov.C_pp
    return x_v, 0.5 * (P + P.T)


class MultiViewInitialiser:
    """Frame by frame: track, test, and propose a start (module docstring).

    Args:
        camera: the camera model.
        config: settings.
        klt_config: KLT settings of the corner tracks.
        median_depth_m: the scale convention, m (1 / ``features.rho0_inv_m``).
    """

    def __init__(self, camera: CameraModel, config: MultiViewStartConfig,
                 klt_config: KltConfig, median_depth_m: float) -> None:
        self.camera = camera
        self.config = config
        self._klt = klt_config
        self.median_depth_m = float(median_depth_m)
        self._tracks: CornerTracks | None = None
        self._stamps: list[float] = []
        self._labels: list[int] = []
        self._first_s: float | None = None
        self.last_failure: str | None = None
        self.n_references = 0  # reference frames taken (1 + resets)

    def expired(self, timestamp_s: float) -> bool:
        """True when ``max_wait_s`` has passed since the first frame without a start."""
        return (self._first_s is not None
                and timestamp_s - self._first_s > self.config.max_wait_s)

    def _new_reference(self, gray: np.ndarray, timestamp_s: float, frame_index: int) -> None:
        self._tracks = CornerTracks(gray, self.config.corners, self._klt)
        self._stamps = [timestamp_s]
        self._labels = [frame_index]
        self.n_references += 1

    def process(self, gray: np.ndarray, timestamp_s: float, frame_index: int
                ) -> MultiViewStart | None:
        """Add a frame ((H, W) uint8); the start when this frame completes one, else
        None (``last_failure`` says why)."""
        if self._first_s is None:
            self._first_s = timestamp_s
        if self._tracks is None:
            self._new_reference(gray, timestamp_s, frame_index)
            return None
        tracks = self._tracks
        n_alive = tracks.track(gray)
        self._stamps.append(timestamp_s)
        self._labels.append(frame_index)
        if n_alive < self.config.min_points:  # ORB-SLAM: fewer than 100 matches
            self.last_failure = "tracks lost: new reference frame"
            self._new_reference(gray, timestamp_s, frame_index)
            return None
        if tracks.n_frames < self.config.min_views:
            self.last_failure = "too few views"
            return None
        found = reconstruct(tracks.alive_pixels(), np.asarray(self._stamps),
                            np.asarray(self._labels), self.camera, self.config,
                            self.median_depth_m)
        if isinstance(found, str):
            self.last_failure = found
            return None
        self.last_failure = None
        return found
