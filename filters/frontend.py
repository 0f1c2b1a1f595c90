"""The MonoSLAM front end: one EKF over camera and map, driven frame by frame.

Per frame (Davison et al. 2007; Civera et al. 2010; Liu et al. 2014):

1. predict the camera with the constant-velocity model (``motion.predict``);
2. predict every feature's pixel and innovation covariance S (``measurement``);
3. active search: NCC of each feature's patch inside its chi2 gate (``search``);
4. when active search fails under a sudden motion, KLT tracks from the previous frame give
   a camera-only update whose velocity change becomes the mean of the process noise, and
   the frame is predicted and searched again (Liu et al. 2014, sec. III);
5. outlier rejection and update: 1-point RANSAC with rescue of high-innovation inliers
   (``ransac``), or JCBB, or a plain gated update;
6. map management: delete features found in fewer than half of their attempts, convert
   inverse-depth features with a low linearity index to XYZ, add new features in image
   regions away from the current ones (``map_management``, ``detection``);
7. tracking health; when lost, re-initialise at the last pose (``health``).

The front end owns the filter state (the only writer through ``FilterState``'s methods)
and the image-side records (patches) of the features. It does no I/O.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from . import measurement, motion
from .camera import CameraModel
from .config import FrontendConfig
from .delayed_init import DelayedInitialiser
from .detection import detect_corners
from .estimate import Estimate, FeatureReport, TrackingState
from .geometry import pose_matrix, rotmat_to_quat
from .health import HealthMonitor
from .inverse_depth import (
    init_inverse_depth,
    inverse_depth_to_xyz,
    linearity_indices,
)
from .iterated import iterated_ekf_update
from .jcbb import jcbb_matches
from .klt import klt_track
from .map_management import (
    FeatureTrack,
    features_to_delete,
    features_to_evict,
    n_features_to_add,
)
from .map_points import map_points, points_w
from .patches import FeatureAppearance, make_appearance, predict_templates
from .ransac import one_point_ransac
from .recovery import klt_motion_impulse
from .search import SearchResult, active_search
from .state import CAMERA_DIM, FeatureKind, FilterState
from .target import TargetSpec, detect_target
from .update import ekf_update, pose_covariance_w

log = logging.getLogger(__name__)

# Std of the first pose (position in m and each quaternion component). Targetless, the
# first pose defines the world frame: (near) zero covariance fixes the gauge (Civera et al.
# 2010). From a target, the pose comes from PnP, whose error depends on the board's size
# in the image (1.4 cm measured with a 0.63 m board 3.1 m away, a few mm with the larger
# synthetic board): it gets a covariance at that level and the known corners, which then
# hold the gauge, correct it.
GAUGE_POSE_SIGMA = 1e-9
TARGET_POSE_SIGMA = 0.02


@dataclass
class _FrameMatches:
    """Search outcome of one frame, aligned with the rows of a MeasurementPrediction."""

    pred: measurement.MeasurementPrediction
    S: np.ndarray  # (N, 2, 2)
    result: SearchResult
    accepted: np.ndarray  # (N,) bool, inliers used by the update
    nis: float | None


class FrameRejected(ValueError):
    """A frame the front end cannot use (wrong size or type, timestamp not increasing);
    the filter is unchanged."""


class Frontend:
    """EKF MonoSLAM over a stream of grey frames from one calibrated camera.

    Args:
        camera: the calibrated camera (images must have its size).
        config: the ``frontend`` configuration section.
        seed: seed of the random generator (RANSAC hypotheses, detection boxes).
        target: a known start-up target (metric scale), or None for a targetless start.
    """

    def __init__(
        self,
        camera: CameraModel,
        config: FrontendConfig,
        seed: int = 0,
        target: TargetSpec | None = None,
    ) -> None:
        self.camera = camera
        self.config = config
        self.target = target
        self._seed = seed
        self._next_feature_id = 0
        self.state: FilterState | None = None
        self.health = HealthMonitor(config.health)
        self.n_reinitialisations = 0
        self.reset()

    # ------------------------------------------------------------------ public API
    def reset(self) -> None:
        """Forget the map and the trajectory; the next frame starts a new run."""
        self._rng = np.random.default_rng(self._seed)
        self._drop_map()
        self._last_t: float | None = None
        self._prev_gray: np.ndarray | None = None
        self._last_T_w_c = np.eye(4)
        self._target_tries = 0

    def _drop_map(self) -> None:
        """No filter until the next frame initialises one (reset, or tracking lost)."""
        if self.state is not None:
            self._next_feature_id = self.state.next_feature_id
        self.state = None
        self.tracks: dict[int, FeatureTrack] = {}
        self.delayed = self._new_delayed()
        self.health.reset()

    def process(self, gray: np.ndarray, timestamp_s: float, frame_index: int) -> Estimate:
        """Run one frame.

        Args:
            gray: (H, W) uint8 image of the camera's size.
            timestamp_s: capture time, strictly increasing.
            frame_index: index of the frame (reported in the Estimate).
        Raises:
            FrameRejected: wrong image size or type, or a non-increasing timestamp (the
                frame is rejected and the filter is unchanged).
        """
        self._check_frame(gray, timestamp_s)
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        reinitialised = False
        matches: _FrameMatches | None = None

        if self.state is None:
            reinitialised = self._initialise(gray, frame_index, self._last_T_w_c)
            timing["map"] = (time.perf_counter() - t0) * 1e3
        else:
            assert self._last_t is not None
            dt_s = timestamp_s - self._last_t
            matches = self._track(gray, dt_s, frame_index, timing)
            t_map = time.perf_counter()
            self._manage_map(gray, frame_index, matches)
            timing["map"] = (time.perf_counter() - t_map) * 1e3

        if self.state is None:  # still looking for the start-up target: nothing to lose
            health = TrackingState.INITIALISING
        else:
            n_accepted = int(matches.accepted.sum()) if matches is not None else 0
            health = self.health.update(n_accepted, matches.nis if matches else None)
        t_out = time.perf_counter()
        estimate = self._estimate(timestamp_s, frame_index, matches, health, reinitialised,
                                  timing)
        # the Estimate holds this very dict: the last two entries land in it too
        timing["output"] = (time.perf_counter() - t_out) * 1e3
        timing["total"] = (time.perf_counter() - t0) * 1e3
        self._last_t = timestamp_s
        self._prev_gray = gray
        self._last_T_w_c = estimate.T_w_c
        if health == TrackingState.LOST:
            log.warning("frame %d: tracking lost; re-initialising at the last pose",
                        frame_index)
            self.n_reinitialisations += 1
            self._drop_map()
        return estimate

    def _new_delayed(self) -> DelayedInitialiser | None:
        cfg = self.config
        if cfg.features.method != "particles":
            return None
        return DelayedInitialiser(self.camera, cfg.features, cfg.search, cfg.sigma_pixel,
                                  self._rng)

    # ------------------------------------------------------------------ frame checks
    def _check_frame(self, gray: np.ndarray, timestamp_s: float) -> None:
        if not isinstance(gray, np.ndarray) or gray.dtype != np.uint8 or gray.ndim != 2:
            raise FrameRejected("frame must be a 2-d uint8 grey image")
        if gray.shape != (self.camera.height, self.camera.width):
            raise FrameRejected(
                f"frame is {gray.shape[1]}x{gray.shape[0]}, the camera is "
                f"{self.camera.width}x{self.camera.height}"
            )
        if not np.isfinite(timestamp_s):
            raise FrameRejected(f"timestamp {timestamp_s} is not finite")
        if self._last_t is not None and timestamp_s <= self._last_t:
            raise FrameRejected(
                f"timestamp {timestamp_s:.6f} s is not after the previous {self._last_t:.6f} s"
            )

    # ------------------------------------------------------------------ start-up
    def _initial_camera(self, T_w_c: np.ndarray, sigma_pose: float) -> FilterState:
        """A filter with the camera at ``T_w_c``, at rest, with the configured priors."""
        cfg = self.config
        x_v = np.zeros(CAMERA_DIM)
        x_v[0:3] = T_w_c[:3, 3]
        x_v[3:7] = rotmat_to_quat(T_w_c[:3, :3])
        P_vv = np.zeros((CAMERA_DIM, CAMERA_DIM))
        P_vv[0:7, 0:7] = np.eye(7) * sigma_pose**2
        P_vv[7:10, 7:10] = np.eye(3) * cfg.sigma_v_init_mps**2
        P_vv[10:13, 10:13] = np.eye(3) * cfg.sigma_omega_init_radps**2
        capacity = CAMERA_DIM + 6 * cfg.map.max_features + 16
        # Ids continue across restarts: the backend keys landmarks by feature id.
        return FilterState(x_v, P_vv, capacity=capacity, first_feature_id=self._next_feature_id)

    def _initialise(self, gray: np.ndarray, frame_index: int, T_w_c: np.ndarray) -> bool:
        """Start (or restart) the filter on this frame. Returns True when started."""
        if self.target is not None and self._target_tries < self.config.target_max_tries:
            self._target_tries += 1
            found = detect_target(gray, self.camera, self.target)
            if found is None:
                log.info("frame %d: start-up target not found (try %d)", frame_index,
                         self._target_tries)
                if self._target_tries < self.config.target_max_tries:
                    return False
                log.warning("start-up target never found; starting without it (no scale)")
            else:
                T_w_c_target, corners_px = found
                self.state = self._initial_camera(T_w_c_target, TARGET_POSE_SIGMA)
                self._add_known_features(gray, frame_index, corners_px)
                self._add_features(gray, frame_index, self._n_initial_features())
                return True
        self.state = self._initial_camera(T_w_c, GAUGE_POSE_SIGMA)
        self._add_features(gray, frame_index, self._n_initial_features())
        return True

    def _n_initial_features(self) -> int:
        """Features to start a map with: the measured target, within the state bound."""
        cfg = self.config.map
        return max(0, min(cfg.target_measured, cfg.max_features - len(self.tracks)))

    def _add_known_features(
        self, gray: np.ndarray, frame_index: int, corners_px: np.ndarray
    ) -> None:
        """The target's extreme inner corners as XYZ features with a small covariance."""
        assert self.state is not None and self.target is not None
        sigma = self.config.target_corner_sigma_m
        for i in self.target.key_corner_indices():
            appearance = self._appearance(gray, corners_px[i])
            if appearance is None:
                continue
            fid = self.state.add_feature(
                FeatureKind.XYZ, self.target.inner_corners_w[i],
                np.zeros((3, CAMERA_DIM)), np.eye(3), np.eye(3) * sigma**2,
            )
            self.tracks[fid] = FeatureTrack(
                fid, appearance, corners_px[i].copy(), frame_index, known=True
            )

    def _appearance(self, gray: np.ndarray, uv_px: np.ndarray) -> FeatureAppearance | None:
        return make_appearance(gray, uv_px, self.camera, self._T_w_c(), self.config.patches)

    # ------------------------------------------------------------------ tracking
    def _predicted_visible(self) -> tuple[measurement.MeasurementPrediction, np.ndarray]:
        assert self.state is not None
        pred = measurement.predict_measurements(self.state, self.camera)
        S = measurement.innovation_covariances(self.state, pred, self.config.sigma_pixel)
        return pred, S

    def _search(
        self, gray: np.ndarray, pred: measurement.MeasurementPrediction, S: np.ndarray
    ) -> SearchResult:
        """Active search of the chosen features (rows of ``pred``); the result has a row
        per row of ``pred`` (not searched where not chosen)."""
        assert self.state is not None
        rows = np.flatnonzero(self._select_for_search(pred, S))
        ids = pred.feature_ids[rows]
        appearances = [self.tracks[int(fid)].appearance for fid in ids]
        templates, _ = predict_templates(appearances, self.camera, self._T_w_c(),
                                         points_w(self.state, ids), self.config.patches)
        sub = active_search(gray, pred.uv_px[rows], S[rows], templates, self.config.search)
        n = len(pred.feature_ids)
        full = SearchResult(
            found=np.zeros(n, dtype=bool), uv_px=np.full((n, 2), np.nan),
            score=np.full(n, np.nan), searched=np.zeros(n, dtype=bool),
            ambiguous=np.zeros(n, dtype=bool),
        )
        for name in ("found", "uv_px", "score", "searched", "ambiguous"):
            getattr(full, name)[rows] = getattr(sub, name)
        return full

    def _select_for_search(
        self, pred: measurement.MeasurementPrediction, S: np.ndarray
    ) -> np.ndarray:
        """(N,) bool: the visible features to search this frame, at most
        ``max_searched_per_frame``. When there are more, the most uncertain predictions
        (largest trace of S, whose measurement carries the most information; Davison et
        al. 2007 sec. 3.7) among those whose gate fits the search box limit are chosen."""
        chosen = pred.visible.copy()
        limit = self.config.max_searched_per_frame
        if chosen.sum() <= limit:
            return chosen
        trace = np.trace(S, axis1=1, axis2=2)
        half_box = np.sqrt(np.maximum(trace, 0.0) * self.config.search.gate_chi2)
        fits = half_box * 2.0 <= self.config.search.max_box_px
        score = np.where(chosen & fits, trace, -np.inf)
        score = np.where(chosen & ~fits, -1e300, score)  # too large: last resort only
        order = np.argsort(-score, kind="stable")
        chosen[:] = False
        chosen[order[:limit]] = np.isfinite(score[order[:limit]])
        return chosen

    def _track(
        self, gray: np.ndarray, dt_s: float, frame_index: int, timing: dict[str, float]
    ) -> _FrameMatches:
        assert self.state is not None
        cfg = self.config
        t = time.perf_counter()
        before_predict = self.state.camera_rows() if cfg.klt_recovery else None
        motion.predict(self.state, dt_s, cfg.motion)
        timing["predict"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        pred, S = self._predicted_visible()
        result = self._search(gray, pred, S)
        n_searched = int(result.searched.sum())
        n_found = int(result.found.sum())
        if (
            before_predict is not None
            and n_searched >= cfg.health.min_measured
            and n_found < cfg.klt_trigger_ratio * n_searched
        ):
            recovered = self._klt_recovery(gray, dt_s, before_predict, frame_index)
            if recovered is not None:
                pred, S, result = recovered
        timing["search"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        accepted, nis = self._update(pred, S, result)
        timing["update"] = (time.perf_counter() - t) * 1e3

        for row, fid in enumerate(pred.feature_ids):
            track = self.tracks[int(fid)]
            if result.searched[row]:
                track.attempts += 1
            if accepted[row]:
                track.matches += 1
                track.last_seen_frame = frame_index
                track.last_uv_px = result.uv_px[row].copy()
        return _FrameMatches(pred, S, result, accepted, nis)

    def _klt_recovery(
        self,
        gray: np.ndarray,
        dt_s: float,
        before_predict: tuple[np.ndarray, np.ndarray],
        frame_index: int,
    ) -> tuple[measurement.MeasurementPrediction, np.ndarray, SearchResult] | None:
        """Liu et al. 2014: estimate the sudden velocity change from KLT tracks, use it as
        the mean of the process noise, predict again and search again."""
        assert self.state is not None and self._prev_gray is not None
        ids = [fid for fid, tr in self.tracks.items()
               if tr.last_seen_frame == frame_index - 1 and tr.last_uv_px is not None]
        if len(ids) < self.config.health.min_measured:
            return None
        uv_prev = np.array([self.tracks[f].last_uv_px for f in ids])
        guess = measurement.predict_measurements(self.state, self.camera, feature_ids=ids,
                                               with_jacobians=False)
        uv_guess = np.where(guess.visible[:, None], guess.uv_px, uv_prev)
        uv_klt, ok = klt_track(self._prev_gray, gray, uv_prev, uv_guess, self.config.klt)
        if ok.sum() < self.config.health.min_measured:
            return None
        self.state.restore_camera_rows(*before_predict)
        mean_impulse = klt_motion_impulse(self.state, self.camera, ids, uv_klt, ok, dt_s,
                                          self.config, self._rng)
        if mean_impulse is None:
            motion.predict(self.state, dt_s, self.config.motion)
            return None
        log.debug("frame %d: KLT recovery, mean impulse %s", frame_index, mean_impulse)
        motion.predict(self.state, dt_s, self.config.motion, mean_impulse=mean_impulse)
        pred2, S2 = self._predicted_visible()
        return pred2, S2, self._search(gray, pred2, S2)

    def _update(
        self, pred: measurement.MeasurementPrediction, S: np.ndarray, result: SearchResult
    ) -> tuple[np.ndarray, float | None]:
        """Outlier rejection and the EKF update. Returns (accepted (N,) bool, mean NIS)."""
        assert self.state is not None
        cfg = self.config
        found = result.found & pred.visible
        accepted = np.zeros(len(found), dtype=bool)
        if not found.any():
            return accepted, None
        innov = result.uv_px - pred.uv_px
        nis_all = np.einsum("ni,nij,nj->n", innov, np.linalg.inv(S), innov)
        if cfg.outlier_rejection == "ransac":
            res = one_point_ransac(self.state, self.camera, pred, S, result.uv_px, found,
                                   cfg.sigma_pixel, self._rng, cfg.ransac)
            accepted[np.asarray(res.inliers, dtype=int)] = True
        else:
            if cfg.outlier_rejection == "jcbb":  # Liu et al. 2014; Neira & Tardos 2001
                found &= jcbb_matches(self.state, pred, result.uv_px, found,
                                      cfg.sigma_pixel, cfg.jcbb).compatible
            rows = np.flatnonzero(found)
            if rows.size:
                if cfg.iterated.iterations > 1:  # iterated EKF (Liu et al. 2014)
                    iterated_ekf_update(self.state, self.camera, pred, rows,
                                        result.uv_px[rows], cfg.sigma_pixel,
                                        iterations=cfg.iterated.iterations,
                                        step_tolerance=cfg.iterated.step_tolerance)
                else:
                    ekf_update(self.state, pred, rows, result.uv_px[rows], cfg.sigma_pixel)
            accepted[rows] = True
        nis = float(nis_all[accepted].mean()) if accepted.any() else None
        return accepted, nis

    # ------------------------------------------------------------------ map management
    def _manage_map(self, gray: np.ndarray, frame_index: int, matches: _FrameMatches) -> None:
        assert self.state is not None
        cfg = self.config
        self._remove(features_to_delete(self.tracks, cfg.map))
        self._convert_low_linearity()
        n_measured = int(matches.accepted.sum())
        n_add = n_features_to_add(n_measured, len(self.tracks), cfg.map)
        wanted = cfg.map.target_measured - n_measured
        if wanted > n_add and len(self.tracks) >= cfg.map.max_features:
            self._remove(features_to_evict(self.tracks, wanted - n_add, frame_index, cfg.map))
            n_add = n_features_to_add(n_measured, len(self.tracks), cfg.map)
        if self.delayed is not None:
            n_add -= self._promote_delayed(gray, frame_index)
        if n_add > 0:
            self._add_features(gray, frame_index, n_add, matches.pred,
                               delayed=self.delayed is not None)

    def _promote_delayed(self, gray: np.ndarray, frame_index: int) -> int:
        """Davison's delayed initialisation: step the partial features, add the converged
        ones as XYZ features. Returns how many were added."""
        assert self.state is not None and self.delayed is not None
        promoted = self.delayed.step(gray, self.state.x_v, self.state.P_vv)
        room = self.config.map.max_features - len(self.tracks)
        for p in promoted[:max(room, 0)]:
            fid = self.state.add_feature(FeatureKind.XYZ, p.y, p.dy_dxv, p.dy_dm, p.R_m)
            self.tracks[fid] = FeatureTrack(fid, p.appearance, p.uv_px, frame_index)
        return min(len(promoted), max(room, 0))

    def _remove(self, feature_ids: list[int]) -> None:
        """Delete features from the state (one compaction) and their image records."""
        assert self.state is not None
        self.state.remove_features(feature_ids)
        for fid in feature_ids:
            del self.tracks[fid]

    def _convert_low_linearity(self) -> None:
        """Inverse depth -> XYZ when the linearity index is low (Civera et al. 2008).
        An inverse-depth feature whose inverse depth went negative (behind the camera that
        first saw it) is deleted: no consistent point explains it."""
        assert self.state is not None
        slots = [sl for sl in self.state.slots() if sl.kind == FeatureKind.INVERSE_DEPTH]
        if not slots:
            return
        starts = np.array([sl.start for sl in slots])
        Y = self.state.x[starts[:, None] + np.arange(6)]
        var_rho = self.state.P[starts + 5, starts + 5]
        L = linearity_indices(Y, var_rho, self.state.x_v[0:3])
        self._remove([sl.feature_id for sl, y in zip(slots, Y) if y[5] <= 0.0])
        threshold = self.config.features.linearity_threshold
        # slots move as features change size: look each one up anew
        for fid in [sl.feature_id for sl, y, li in zip(slots, Y, L)
                    if y[5] > 0.0 and li < threshold]:
            y = self.state.x[self.state.slot(fid).sl]
            p_w, dp_dy = inverse_depth_to_xyz(y)
            self.state.reparametrise(fid, FeatureKind.XYZ, p_w, dp_dy)

    def _add_features(
        self,
        gray: np.ndarray,
        frame_index: int,
        n_wanted: int,
        pred: measurement.MeasurementPrediction | None = None,
        delayed: bool = False,
    ) -> None:
        """Detect up to ``n_wanted`` corners away from the current features and start
        them: undelayed inverse-depth features, or (``delayed``) particle sets."""
        assert self.state is not None
        cfg = self.config
        if pred is None or list(pred.feature_ids) != self.state.feature_ids():
            # features were deleted, converted or promoted since: predict the current map
            pred = measurement.predict_measurements(self.state, self.camera,
                                                    with_jacobians=False)
        avoid = pred.uv_px[pred.visible] if len(pred.feature_ids) else np.zeros((0, 2))
        if self.delayed is not None:
            avoid = np.concatenate([avoid, self.delayed.pixels()])
            if delayed:
                n_wanted = min(n_wanted, cfg.max_partial_features - len(self.delayed.partials))
                if n_wanted <= 0:
                    return
        corners = detect_corners(gray, n_wanted, avoid, cfg.detection, self._rng)
        rho0, sigma_rho = self._inverse_depth_prior(pred)
        for uv in corners[:n_wanted]:
            appearance = self._appearance(gray, uv)
            if appearance is None:
                continue
            if delayed:
                assert self.delayed is not None
                self.delayed.start(self.state.x_v, self.state.P_vv, uv, appearance)
                continue
            y, dy_dxv, dy_dm, R_m = init_inverse_depth(
                self.state.x_v, uv, self.camera, rho0, sigma_rho, cfg.sigma_pixel,
            )
            fid = self.state.add_feature(FeatureKind.INVERSE_DEPTH, y, dy_dxv, dy_dm, R_m)
            self.tracks[fid] = FeatureTrack(fid, appearance, np.asarray(uv, float).copy(),
                                            frame_index)

    def _inverse_depth_prior(
        self, pred: measurement.MeasurementPrediction
    ) -> tuple[float, float]:
        """Prior (rho0, sigma_rho) of a new inverse-depth feature, 1/m.

        Departure from Civera et al. 2008, who use one fixed prior: a new feature most
        likely lies at the depth of the scene already mapped, so rho0 is the inverse of the
        median depth of the visible XYZ features (the start-up target, converted
        features), with the configured relative spread. A prior far from the scene's
        depth biases every new feature the same way, and the filter then explains their
        image motion with a wrongly scaled translation (seen with a metric target start:
        translation underestimated threefold). Without XYZ features the configured prior
        holds (its value then sets the map's arbitrary scale).
        """
        cfg = self.config.features
        assert self.state is not None
        if not self.config.adaptive_depth_prior:
            return cfg.rho0_inv_m, cfg.sigma_rho_inv_m
        depths = [
            float(pred.p_c[row, 2])
            for row, fid in enumerate(pred.feature_ids)
            if pred.visible[row] and self.state.slot(int(fid)).kind == FeatureKind.XYZ
        ]
        if len(depths) < 3:
            return cfg.rho0_inv_m, cfg.sigma_rho_inv_m
        rho0 = 1.0 / max(float(np.median(depths)), 1e-6)
        return rho0, rho0 * cfg.sigma_rho_inv_m / cfg.rho0_inv_m

    # ------------------------------------------------------------------ output
    def _T_w_c(self) -> np.ndarray:
        assert self.state is not None
        return pose_matrix(self.state.x_v[0:3], self.state.x_v[3:7])

    def _estimate(
        self,
        timestamp_s: float,
        frame_index: int,
        matches: _FrameMatches | None,
        health: TrackingState,
        reinitialised: bool,
        timing: dict[str, float],
    ) -> Estimate:
        if self.state is None:  # still waiting for the target
            return Estimate(timestamp_s, frame_index, self._last_T_w_c.copy(),
                            np.eye(6) * 1e6, np.zeros(3), np.zeros(3),
                            TrackingState.INITIALISING, (), timing, False)
        x_v = self.state.x_v
        rows: dict[int, int] = {}
        if matches is not None:
            rows = {int(fid): r for r, fid in enumerate(matches.pred.feature_ids)}
        points, covs_w, kinds = map_points(self.state)
        reports = []
        for slot, p_w, cov, kind in zip(self.state.slots(), points, covs_w, kinds):
            r = rows.get(slot.feature_id)
            if r is not None and matches is not None and matches.pred.visible[r]:
                res = matches.result
                reports.append(FeatureReport(
                    slot.feature_id, p_w, cov, kind,
                    uv_predicted=matches.pred.uv_px[r].copy(), S=matches.S[r].copy(),
                    uv_measured=res.uv_px[r].copy() if res.found[r] else None,
                    matched=bool(matches.accepted[r]), searched=bool(res.searched[r]),
                ))
            else:
                reports.append(FeatureReport(slot.feature_id, p_w, cov, kind))
        return Estimate(
            timestamp=timestamp_s,
            frame_index=frame_index,
            T_w_c=pose_matrix(x_v[0:3], x_v[3:7]),
            pose_cov_w=pose_covariance_w(x_v, self.state.P_vv),
            v_w=x_v[7:10].copy(),
            omega_c=x_v[10:13].copy(),
            state=health,
            features=tuple(reports),
            timing_ms=timing,
            reinitialised=reinitialised,
        )
