"""The MonoSLAM front end: one EKF over camera and map, driven frame by frame.

This module only orchestrates; each stage is a function over the frame's working set
(``frame.FrameFeatures``) and the feature store (``features.FeatureStore``), see
``filters/README.md``. Per processed frame (Davison et al. 2007; Civera et al. 2010; Liu et
al. 2014):

0. a targetless map starts on one frame with features of unknown depth; on the next
   frame the rest prior on the velocity is replaced by the two-view motion of the first
   frame pair when it shows parallax (``first_motion``), and that interval is predicted
   without process noise (its velocity is measured). With
   ``multiview_start.enabled`` a multi-view reconstruction is pending meanwhile
   (``multiview_start``): when it completes (within ``max_wait_s``) the map is replaced
   on that frame by the reconstruction's pose, velocity and triangulated points with
   their joint covariance (``start_map``), and the frames before it get the
   reconstruction's poses (``start_poses``); otherwise the single-frame map goes on
   (pure rotation, a planar scene seen without parallax);
1. predict the camera with the constant-velocity model (``motion.predict``);
2. predict every feature's pixel and innovation covariance S (``frame.predict_frame``);
3. select the features to search and search them by NCC inside their chi2 gates
   (``selection``, ``matching``, ``search``, ``gating``);
   When the gates are wide (low frame rate, dropped frames, jolts, a vehicle), KLT
   tracks from the previous processed frame first re-predict the frame and narrow the
   search gates (``recovery.klt_search_prior``);
4. when active search fails under a sudden motion, KLT tracks from the previous processed
   frame re-predict the frame (``recovery.klt_recover``, Liu et al. 2014 sec. III);
5. outlier rejection and update: 1-point RANSAC, JCBB or the gate (``rejection``);
6. map management: delete, convert, evict, promote, add (``map_management``);
7. tracking health (``health``); when lost, relocalise in a map if the front end has a
   ``Relocaliser`` (``relocalisation``), otherwise (or after ``relocalisation.queries``
   failed queries, or the timeout) re-initialise at the last pose with a new map. A frame
   without information (``health.carries_information``: black, saturated, uniform; or
   ``health.blind_search``) leaves the map unmanaged, loses the filter within
   ``health.blind_frames_to_lose`` frames, is never relocalised or started from, and
   neither counts as a query nor runs down the relocalisation timeout.

The front end counts its own processed frames (``n_processed``): feature ages, eviction and
KLT recovery use that count; the caller's ``frame_index`` is only a label in the Estimate.
It does no I/O.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from . import motion
from .bundle_adjustment import compile_kernels as compile_bundle_kernels
from .camera import CameraModel
from .change_of_frame import transform_pose
from .config import FrontendConfig
from .delayed_init import DelayedInitialiser
from .detection import compile_kernels as compile_detection_kernels
from .estimate import Estimate, FeatureReport, TrackingState
from .features import FeatureStore
from .first_motion import first_motion, measured_interval_motion, velocity_prior
from .frame import FrameFeatures, predict_frame, predict_pixels
from .gain_terms import compile_kernels as compile_gain_kernels
from .gain_terms import shared_gain
from .geometry import pose_matrix, rotmat_to_quat
from .health import HealthMonitor, blind_search, carries_information
from .map_management import add_new_features, manage_map
from .map_points import map_points
from .matching import search_frame
from .measurement import compile_kernels as compile_measurement_kernels
from .measurement import innovation_covariances, predict_measurements
from .motion_models import MotionModelMixture
from .multiview_start import MultiViewInitialiser
from .noise_adaptation import PixelNoiseEstimator
from .patches import compile_kernels as compile_patch_kernels
from .patches import make_appearance
from .recovery import (
    KltContext,
    gates_are_wide,
    klt_recover,
    klt_search_prior,
    needs_recovery,
)
from .rejection import make_rejection, reject_and_update
from .relocalisation import Relocalisation, Relocaliser, can_resume, resume_at_pose
from .search import compile_kernels as compile_search_kernels
from .start_map import kinds_count, start_store
from .state import CAMERA_DIM, FeatureKind, FilterState
from .state import compile_kernels as compile_state_kernels
from .target import TargetSpec, detect_target
from .update import compile_kernels as compile_update_kernels
from .update import pose_covariance_w

log = logging.getLogger(__name__)

# Std of the first pose (position in m and each quaternion component). Targetless, the
# first pose defines the world frame: (near) zero covariance fixes the gauge (Civera et al.
# 2010). From a target, the pose comes from PnP, whose error depends on the board's size
# in the image (centimetres for a small board a few metres away): it gets a covariance at
# that level and the known corners, which then hold the gauge, correct it.
GAUGE_POSE_SIGMA = 1e-9
TARGET_POSE_SIGMA = 0.02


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
        relocaliser: a map to feed and to relocalise in when lost (``relocalisation``), or
            None (lost means a new map, as without relocalisation).
    """

    def __init__(
        self,
        camera: CameraModel,
        config: FrontendConfig,
        seed: int = 0,
        target: TargetSpec | None = None,
        relocaliser: Relocaliser | None = None,
    ) -> None:
        self.camera = camera
        self.config = config
        self.target = target
        self.relocaliser = relocaliser
        self.rejection = make_rejection(config)
        self._seed = seed
        self._next_feature_id = 0
        self.store: FeatureStore | None = None
        self.health = HealthMonitor(config.health)
        self.motion_models = MotionModelMixture(
            config.motion, config.sigma_pixel,
            config.noise.low_pixel_ratio if config.noise.adaptation == "motion_models" else None)
        self.pixel_noise = (PixelNoiseEstimator(config.noise, config.sigma_pixel)
                            if config.noise.adaptation == "residuals" else None)
        self.n_reinitialisations = 0
        self.n_relocalisations = 0
        self.n_frame_changes = 0  # re-anchored into the map's frame (change_of_frame.py)
        self.n_klt_priors = 0  # frames searched with the KLT search prior
        self.n_klt_recoveries = 0  # frames re-predicted by Liu's KLT recovery
        self.n_first_motions = 0  # maps whose first velocity came from two views
        self.n_multiview_starts = 0  # maps started from a multi-view reconstruction
        # caller's frame label -> T_w_c (4, 4) of the frames before a multi-view start,
        # from its reconstruction (their Estimates were given while it was not known)
        self.start_poses: dict[int, np.ndarray] = {}
        # numba's kernels: loaded once per process (microseconds after that), here rather
        # than on the first frame
        compile_search_kernels()
        compile_detection_kernels()
        compile_measurement_kernels()
        compile_state_kernels()
        compile_update_kernels()
        compile_gain_kernels()
        compile_patch_kernels()
        compile_bundle_kernels()  # the multi-view start's adjustment
        self.reset()

    @property
    def state(self) -> FilterState | None:
        """The filter (None until a map is started, and while relocalising)."""
        return self.store.state if self.store is not None else None

    # ------------------------------------------------------------------ public API
    def reset(self) -> None:
        """Forget the map and the trajectory; the next frame starts a new run."""
        self._rng = np.random.default_rng(self._seed)
        self.motion_models.reset()
        if self.pixel_noise is not None:
            self.pixel_noise.reset()
        self._drop_map()
        self._last_t: float | None = None
        self._prev_gray: np.ndarray | None = None
        self._last_T_w_c = np.eye(4)
        self._target_tries = 0
        self.n_processed = 0  # the front end's clock: frames processed since reset
        self._started = False  # a map has been started since reset
        self._relocalise_until_s: float | None = None  # relocalising until this time
        self._failed_queries = 0  # relocalisation queries answered None since lost
        # the filter lost on frames without information, and when (``_lose``)
        self._suspended: tuple[FeatureStore, float] | None = None
        self._at_rest_since: int | None = None  # targetless map started on this frame
        self._multiview: MultiViewInitialiser | None = None  # a multi-view start pending
        self._multiview_poses: dict[int, np.ndarray] = {}  # label -> T_w_c while pending
        # (reinitialised, relocalised) of frames the map did not see (_observe)
        self._unobserved_restart = (False, False)

    def _drop_map(self) -> None:
        """No filter until a later frame starts one (reset, or tracking lost)."""
        if self.store is not None:
            self._next_feature_id = self.store.state.next_feature_id
        self.store = None
        self.health.reset()

    def process(self, gray: np.ndarray, timestamp_s: float, frame_index: int) -> Estimate:
        """Run one frame.

        Args:
            gray: (H, W) uint8 image of the camera's size.
            timestamp_s: capture time, strictly increasing.
            frame_index: label of the frame, reported in the Estimate (any integers, gaps
                allowed: the front end counts processed frames itself).
        Raises:
            FrameRejected: wrong image size or type, or a non-increasing timestamp (the
                frame is rejected and the filter is unchanged).
        """
        self._check_frame(gray, timestamp_s)
        frame_no = self.n_processed
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        cpu0 = time.thread_time()
        reinitialised = relocalised = multiview_start = False
        frame: FrameFeatures | None = None
        informative = carries_information(gray, self.config.health)

        resumed_dt_s: float | None = None
        if self.store is None:
            relocalised, reinitialised, resumed_dt_s = self._start(
                gray, timestamp_s, frame_no, frame_index, informative)
            timing["map"] = (time.perf_counter() - t0) * 1e3
        elif self._multiview is not None and self._multiview_step(gray, timestamp_s,
                                                                  frame_no, frame_index):
            reinitialised = multiview_start = True
            timing["map"] = (time.perf_counter() - t0) * 1e3
        if self.store is not None and (resumed_dt_s is not None
                                       or not (relocalised or reinitialised)):
            assert self._last_t is not None
            dt_s = timestamp_s - self._last_t if resumed_dt_s is None else resumed_dt_s
            frame = self._track(gray, dt_s, frame_no, timing)
            informative = informative and not blind_search(
                frame.search.searched, frame.search.found, frame.S,
                self.config.search.gate_chi2, self.config.health)
            t_map = time.perf_counter()
            if informative:  # features that failed on a blank frame are not to blame
                map_cfg = self._map_config()
                manage_map(self.store, frame, gray, self.camera, self._rng, frame_no,
                           map_config=map_cfg.map, features=map_cfg.features,
                           detection=map_cfg.detection, patches=map_cfg.patches,
                           sigma_pixel=map_cfg.sigma_pixel)
            timing["map"] = (time.perf_counter() - t_map) * 1e3

        if self.store is None:  # looking for the target, relocalising, or in the dark
            health = (TrackingState.LOST if (self._relocalise_until_s is not None
                                             or self._suspended is not None)
                      and self._started else TrackingState.INITIALISING)
        elif frame is None:
            health = self.health.update(0, None, timestamp_s, informative)
        else:
            health = self.health.update(frame.n_accepted, frame.nis_mean, timestamp_s,
                                        informative)
        t_out = time.perf_counter()
        estimate = self._estimate(timestamp_s, frame_index, frame, health, reinitialised,
                                  relocalised, timing, multiview_start)
        # the Estimate holds this very dict: the last entries land in it too
        timing["output"] = (time.perf_counter() - t_out) * 1e3
        timing["total"] = (time.perf_counter() - t0) * 1e3
        timing["cpu"] = (time.thread_time() - cpu0) * 1e3
        self._last_t = timestamp_s
        self._prev_gray = gray
        self._last_T_w_c = estimate.T_w_c
        if self._multiview is not None:
            self._multiview_poses[int(frame_index)] = estimate.T_w_c
        self.n_processed += 1
        if health == TrackingState.LOST and self.store is not None:
            self._lose(timestamp_s, frame_index, blind=not informative)
        if self.relocaliser is not None:
            self._observe(gray, estimate)
            self._change_frame()
        return estimate

    def _observe(self, gray: np.ndarray, estimate: Estimate) -> None:
        """Hand the frame to the map. A map pending a multi-view start is provisional
        (the reconstruction replaces it and its frames' poses): none of its frames
        becomes a keyframe. A restart flagged meanwhile (the provisional map's own start)
        is carried to the next frame the map sees, so that the map still learns of a new
        map when the start expires and the provisional map goes on."""
        assert self.relocaliser is not None
        if self._multiview is not None:
            self._unobserved_restart = (self._unobserved_restart[0] or estimate.reinitialised,
                                        self._unobserved_restart[1] or estimate.relocalised)
            return
        reinitialised, relocalised = self._unobserved_restart
        if reinitialised or relocalised:
            estimate = dataclasses.replace(
                estimate, reinitialised=estimate.reinitialised or reinitialised,
                relocalised=estimate.relocalised or relocalised)
            self._unobserved_restart = (False, False)
        self.relocaliser.observe(gray, estimate)

    def _change_frame(self) -> None:
        """The map re-anchored the filter (``relocalisation.py``): the whole state, the
        patches' geometry and the last pose move into the map's frame, once."""
        assert self.relocaliser is not None
        change = self.relocaliser.take_frame_change()
        if change is None:
            return
        if self.store is not None:
            self.store.change_frame(change)
        self._last_T_w_c = transform_pose(change, self._last_T_w_c)
        self._multiview_poses = {label: transform_pose(change, T)
                                 for label, T in self._multiview_poses.items()}
        self.n_frame_changes += 1

    def _lose(self, timestamp_s: float, frame_index: int, blind: bool = False) -> None:
        """Tracking lost on this frame: drop the map; relocalise or start anew next frame.
        A relocaliser with nothing to relocalise against (no keyframes yet) is not waited
        for: that would only add ``timeout_s`` of lost frames. Lost on frames without
        information (``blind``), the filter is kept aside: the first informative frame
        relocalises, or else resumes it (predicted over the gap), instead of a new map."""
        if blind and self.config.health.resume_after_dark:
            log.warning("frame %d: tracking lost (no information in the image); waiting "
                        "for the light", frame_index)
            assert self.store is not None
            self._suspended = (self.store, timestamp_s)
            self._drop_map()
            return
        if self.relocaliser is None or not self.relocaliser.can_relocalise():
            log.warning("frame %d: tracking lost; re-initialising at the last pose",
                        frame_index)
            self.n_reinitialisations += 1
        else:
            timeout = self.config.relocalisation.timeout_s
            log.warning("frame %d: tracking lost; relocalising on up to %d frames "
                        "within %.1f s", frame_index, self.config.relocalisation.queries,
                        timeout)
            self._relocalise_until_s = timestamp_s + timeout
            self._failed_queries = 0
        self._multiview = None  # its reference frame belongs to the lost map
        self._drop_map()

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
    def _start(self, gray: np.ndarray, timestamp_s: float, frame_no: int,
               frame_index: int, informative: bool = True
               ) -> tuple[bool, bool, float | None]:
        """No filter: relocalise, resume, keep waiting, or start a map. Returns
        (relocalised, reinitialised, resumed: the seconds to predict the resumed filter
        over, else None). A frame without information is only waited through: the
        relocalisation timeout counts from the next informative frame."""
        if not informative:
            if self._relocalise_until_s is not None:
                self._relocalise_until_s = max(
                    self._relocalise_until_s,
                    timestamp_s + self.config.relocalisation.timeout_s)
            return False, False, None
        if self._suspended is not None:  # lost in the dark: relocalise, else resume
            (store, lost_t), self._suspended = self._suspended, None
            found = (self.relocaliser.relocalise(gray, timestamp_s)
                     if self.relocaliser is not None and self.relocaliser.can_relocalise()
                     else None)
            if found is not None and can_resume(found, store.state, self.camera,
                                                self.config.relocalisation):
                # the kept filter, its camera at the relocalised pose: its own features
                # go on in the old frame and scale
                self.store = store
                resume_at_pose(store.state, found, self.config.relocalisation,
                               self.config.sigma_v_init_mps, self.config.sigma_omega_init_radps)
                self._count_relocalisation()
                previous_t = lost_t if self._last_t is None else self._last_t
                return True, False, timestamp_s - previous_t
            if found is not None:
                self._start_from_relocalisation(gray, frame_no, found)
                return True, False, None
            log.info("frame %d: no relocalisation; resuming the filter over %.3f s",
                     frame_no, timestamp_s - lost_t)
            self.store = store
            self._relocalise_until_s = None
            return False, False, timestamp_s - lost_t
        if self._wants_relocalisation(timestamp_s):
            assert self.relocaliser is not None
            found = self.relocaliser.relocalise(gray, timestamp_s)
            if found is not None:
                self._start_from_relocalisation(gray, frame_no, found)
                return True, False, None
            if not self._started:  # start-up with a loaded map: the timeout only
                return False, False, None
            self._failed_queries += 1
            if self._failed_queries < self.config.relocalisation.queries:
                return False, False, None
            # given up on this very frame: the new map starts from it (below)
        if self._relocalise_until_s is not None:  # given up (queries or timeout)
            self._relocalise_until_s = None
            if self._started:
                log.warning("no relocalisation (%d queries); starting a new map at the "
                            "last pose", self._failed_queries)
                self.n_reinitialisations += 1
        started = self._initialise(gray, frame_no, self._last_T_w_c, timestamp_s,
                                   frame_index)
        self._started = self._started or started
        return False, started, None

    def _wants_relocalisation(self, timestamp_s: float) -> bool:
        """True while this frame should try the relocaliser: lost and within the timeout,
        or at start-up while the relocaliser holds a (loaded) map, within the timeout."""
        if self.relocaliser is None:
            return False
        if self._relocalise_until_s is None:
            if self._started or not self.relocaliser.can_relocalise():
                return False
            self._relocalise_until_s = timestamp_s + self.config.relocalisation.timeout_s
        if timestamp_s > self._relocalise_until_s:
            return False
        return self.relocaliser.can_relocalise()

    def _initial_camera(self, T_w_c: np.ndarray, sigma_position: float,
                        sigma_quaternion: float) -> FilterState:
        """A filter with the camera at ``T_w_c``, at rest, with the configured priors
        (stds of position, m, and of each quaternion component)."""
        cfg = self.config
        x_v = np.zeros(CAMERA_DIM)
        x_v[0:3] = T_w_c[:3, 3]
        x_v[3:7] = rotmat_to_quat(T_w_c[:3, :3])
        P_vv = np.zeros((CAMERA_DIM, CAMERA_DIM))
        P_vv[0:3, 0:3] = np.eye(3) * sigma_position**2
        P_vv[3:7, 3:7] = np.eye(4) * sigma_quaternion**2
        P_vv[7:10, 7:10] = np.eye(3) * cfg.sigma_v_init_mps**2
        P_vv[10:13, 10:13] = np.eye(3) * cfg.sigma_omega_init_radps**2
        capacity = CAMERA_DIM + 6 * cfg.map.max_features + 16
        # Ids continue across restarts: the backend keys landmarks by feature id.
        return FilterState(x_v, P_vv, capacity=capacity, first_feature_id=self._next_feature_id)

    def _new_store(self, T_w_c: np.ndarray, sigma_position: float,
                   sigma_quaternion: float) -> FeatureStore:
        self.store = FeatureStore(self._initial_camera(T_w_c, sigma_position,
                                                       sigma_quaternion),
                                  self._new_delayed())
        return self.store

    def _initialise(self, gray: np.ndarray, frame_no: int, T_w_c: np.ndarray,
                    timestamp_s: float, frame_index: int) -> bool:
        """Start (or restart) the filter with a new map on this frame (and a pending
        multi-view start when enabled), or keep waiting for the target. Returns True
        when started."""
        if self.target is not None and self._target_tries < self.config.target_max_tries:
            self._target_tries += 1
            found = detect_target(gray, self.camera, self.target)
            if found is None:
                log.info("frame %d: start-up target not found (try %d)", frame_no,
                         self._target_tries)
                if self._target_tries < self.config.target_max_tries:
                    return False
                log.warning("start-up target never found; starting without it (no scale)")
            else:
                T_w_c_target, corners_px = found
                store = self._new_store(T_w_c_target, TARGET_POSE_SIGMA, TARGET_POSE_SIGMA)
                self._add_known_features(gray, frame_no, corners_px)
                self._top_up(store, gray, frame_no)
                return True
        store = self._new_store(T_w_c, GAUGE_POSE_SIGMA, GAUGE_POSE_SIGMA)
        self._top_up(store, gray, frame_no)
        self._at_rest_since = frame_no
        if self.config.multiview_start.enabled:
            cfg = self.config
            self._multiview = MultiViewInitialiser(
                self.camera, cfg.multiview_start, cfg.klt, 1.0 / cfg.features.rho0_inv_m)
            self._multiview_poses = {}
            self._multiview.process(gray, timestamp_s, frame_index)
        return True

    def _multiview_step(self, gray: np.ndarray, timestamp_s: float, frame_no: int,
                        frame_index: int) -> bool:
        """Feed this frame to the pending multi-view start (the single-frame map runs
        meanwhile). When it completes, the map is replaced by the reconstruction's on
        this frame and True is returned; after ``max_wait_s`` the start is given up and
        the single-frame map goes on."""
        initialiser = self._multiview
        assert initialiser is not None
        cfg = self.config
        if initialiser.expired(timestamp_s):
            log.info("frame %d: no multi-view start within %.1f s (%s); the single-frame "
                     "map goes on", frame_no, cfg.multiview_start.max_wait_s,
                     initialiser.last_failure)
            self._multiview = None
            return False
        found = initialiser.process(gray, timestamp_s, frame_index)
        if found is None:
            return False
        self._multiview = None
        # the reconstruction's first view goes where the running map put that frame
        T_w_ref = self._multiview_poses.get(int(found.frame_indices[0]), self._last_T_w_c)
        self._drop_map()
        # the map kept must not depend on how long the discarded one ran: the random
        # stream and the motion-model weights start anew with it, as on a first start
        self._rng = np.random.default_rng(self._seed)
        self.motion_models.reset()
        self.store = start_store(found, gray, self.camera, cfg, T_w_ref, frame_no,
                                 self._next_feature_id, self._new_delayed())
        self._at_rest_since = None  # the velocity is the reconstruction's
        n_xyz, n_inverse = kinds_count(self.store)
        n_wanted = cfg.map.target_measured - len(self.store)
        if n_wanted > 0:
            self._top_up(self.store, gray, frame_no, n_wanted)
        for label, T in zip(found.frame_indices[:-1], found.T_w_c[:-1], strict=True):
            self.start_poses[int(label)] = T_w_ref @ T
        self.n_multiview_starts += 1
        log.info("frame %d: multi-view start from %d views (%s, parallax %.1f deg): %d XYZ "
                 "and %d inverse-depth points, %d features", frame_no, len(found.frame_indices),
                 found.model, found.parallax_deg, n_xyz, n_inverse, len(self.store))
        return True

    def _count_relocalisation(self) -> None:
        """A filter placed in the map (restarted or resumed): relocalising ends."""
        self._relocalise_until_s = None
        self._started = True
        self.n_relocalisations += 1

    def _start_from_relocalisation(self, gray: np.ndarray, frame_no: int,
                                   found: Relocalisation) -> None:
        """Williams, Klein and Reid 2007: restart the EKF at the relocalised pose in the
        map's frame, with XYZ features at the matched map points (patches cut from this
        image), then new inverse-depth features as usual (their depth prior follows the
        seeds' depths, so the map keeps its scale). A quaternion component's std is half
        the rotation std (dq = q * (0, dtheta / 2) to first order)."""
        cfg = self.config
        store = self._new_store(found.T_w_c, found.pose_sigma_m, 0.5 * found.pose_sigma_rad)
        n_max = min(cfg.relocalisation.max_seeds, cfg.map.max_features)
        for seed in found.seeds:
            if len(store) >= n_max:
                break
            appearance = make_appearance(gray, seed.uv_px, self.camera, found.T_w_c,
                                         cfg.patches)
            if appearance is None:
                continue
            store.add(FeatureKind.XYZ, seed.point_w, np.zeros((3, CAMERA_DIM)), np.eye(3),
                      np.eye(3) * seed.sigma_w**2, appearance, seed.uv_px, frame_no)
        self._top_up(store, gray, frame_no)
        self._count_relocalisation()
        log.info("frame %d: relocalised on keyframe %d (%d inliers, %d seeds)", frame_no,
                 found.keyframe_id, found.n_inliers, len(store))

    def _top_up(self, store: FeatureStore, gray: np.ndarray, frame_no: int,
                n_wanted: int | None = None) -> None:
        """New inverse-depth features up to the measured target (or ``n_wanted``),
        within the state bound."""
        cfg = self.config.map
        wanted = cfg.target_measured if n_wanted is None else n_wanted
        n = max(0, min(wanted, cfg.max_features - len(store)))
        add_new_features(store, gray, self.camera, self._rng, n, frame_no, map_config=cfg,
                         features=self.config.features, detection=self.config.detection,
                         patches=self.config.patches, sigma_pixel=self.config.sigma_pixel)

    def _add_known_features(self, gray: np.ndarray, frame_no: int,
                            corners_px: np.ndarray) -> None:
        """The target's extreme inner corners as XYZ features with a small covariance."""
        assert self.store is not None and self.target is not None
        store = self.store
        sigma = self.config.target_corner_sigma_m
        T_w_c = self._T_w_c()
        for i in self.target.key_corner_indices():
            appearance = make_appearance(gray, corners_px[i], self.camera, T_w_c,
                                         self.config.patches)
            if appearance is None:
                continue
            store.add(FeatureKind.XYZ, self.target.inner_corners_w[i],
                      np.zeros((3, CAMERA_DIM)), np.eye(3), np.eye(3) * sigma**2,
                      appearance, corners_px[i], frame_no, known=True)

    # ------------------------------------------------------------------ tracking
    def _track(self, gray: np.ndarray, dt_s: float, frame_no: int,
               timing: dict[str, float]) -> FrameFeatures:
        """Predict, search (with KLT recovery), reject outliers and update."""
        assert self.store is not None
        store, cfg = self.store, self.config
        state = store.state
        t = time.perf_counter()
        measured = False  # this interval's velocity measured by two views (first_motion)
        if self._at_rest_since is not None:
            if self._at_rest_since == frame_no - 1 and cfg.first_motion.enabled:
                measured = (self._set_first_velocity(gray, dt_s)
                            and cfg.first_motion.measured_interval)
            self._at_rest_since = None
        before_predict = state.camera_rows() if cfg.klt.enabled else None
        motion_cfg = self.motion_models.predict(state.x_v, dt_s)
        motion.predict(state, dt_s,
                       measured_interval_motion(motion_cfg) if measured else motion_cfg)
        sigma_px = self.motion_models.sigma_pixel
        if self.pixel_noise is not None:  # estimated from the residuals (noise_adaptation)
            sigma_px = self.pixel_noise.sigma_pixel
        if sigma_px != cfg.sigma_pixel:  # adaptive measurement noise this frame
            cfg = dataclasses.replace(cfg, sigma_pixel=sigma_px)
            rejection = make_rejection(cfg)
        else:
            rejection = self.rejection
        timing["predict"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        frame = predict_frame(store, self.camera, cfg.sigma_pixel)
        klt = None
        if before_predict is not None:
            assert self._prev_gray is not None
            klt = KltContext(gray, self._prev_gray, store, self.camera, dt_s,
                             before_predict, frame_no - 1, cfg, self._rng)
        guided = (klt is not None and cfg.klt.search_prior
                  and gates_are_wide(frame, cfg.search.gate_chi2, cfg.klt.prior_box_px)
                  and klt_search_prior(frame, klt))
        if guided:
            self.n_klt_priors += 1
        else:
            search_frame(frame, gray, store, self.camera, cfg.search, cfg.patches,
                         cfg.max_searched_per_frame)
        if (not guided and klt is not None
                and needs_recovery(frame, cfg.health.min_measured, cfg.klt.recovery_trigger_ratio)):
            # also on a measured interval: its search failed, so the two-view velocity is
            # in doubt, and the recovery re-predicts with the ordinary process noise
            recovered = klt_recover(klt, motion_cfg)
            if recovered is not None:
                log.debug("frame %d: KLT recovery", frame_no)
                frame = recovered
                self.n_klt_recoveries += 1
        timing["search"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        found = np.flatnonzero(frame.search.found & frame.pred.visible)
        # the model likelihoods assume the state was predicted with the mixed noise; a
        # measured interval was predicted without it, so it does not weigh the models
        weigh_models = self.motion_models.n_models > 1 and found.size >= 2 and not measured
        # P H^T and S of every match at the prior, once: the motion models' likelihoods
        # and a plain (not iterated) update of the inliers take theirs from them
        # (``gain_terms``)
        frame.shared_gain = (shared_gain(state, frame.pred, found, cfg.sigma_pixel)
                             if found.size and (weigh_models or cfg.iterated.iterations <= 1)
                             else None)
        S_found = frame.shared_gain.S if weigh_models and frame.shared_gain is not None else None
        reject_and_update(frame, state, self.camera, rejection, self._rng)
        if S_found is not None:
            keep = frame.accepted[found]
            kept = np.flatnonzero(np.repeat(keep, 2))
            self.motion_models.update(frame, found[keep], S_found[np.ix_(kept, kept)],
                                      frame.mean_impulse)
        if self.pixel_noise is not None:
            self._adapt_pixel_noise(frame, dt_s, cfg.sigma_pixel)
        timing["update"] = (time.perf_counter() - t) * 1e3
        store.record_frame(frame.feature_ids, frame.search.searched, frame.accepted,
                           frame.search.uv_px, frame_no)
        if frame.n_accepted < 2 * cfg.health.min_measured:
            # few matches: KLT on the next frame starts from the updated projections
            post = predict_pixels(store, self.camera)
            vis = np.flatnonzero(post.visible & ~frame.accepted)
            store.record_estimated_pixels(post.feature_ids[vis], post.uv_px[vis], frame_no)
        return frame

    def _set_first_velocity(self, gray: np.ndarray, dt_s: float) -> bool:
        """On the first frame after a targetless start: the velocity prior from the
        two-view motion of the start frame and this one (``first_motion``), or the rest
        prior kept when the flow shows no parallax. Returns True when the prior was
        replaced (the velocity of this frame's interval is then measured)."""
        assert self.state is not None and self._prev_gray is not None
        cfg = self.config
        found = first_motion(self._prev_gray, gray, self.camera, cfg.first_motion, cfg.klt)
        if found is None:
            return False
        prior = velocity_prior(found, self.state.x_v[3:7], dt_s, cfg.features.rho0_inv_m,
                               cfg.sigma_pixel, self.camera.focal_px,
                               cfg.sigma_v_init_mps, cfg.sigma_omega_init_radps,
                               cfg.first_motion)
        self.state.replace_velocity_prior(prior.v_w, prior.omega_c, prior.P)
        self.n_first_motions += 1
        log.debug("first velocity from two views: |v| %.3f m/s, |omega| %.3f rad/s, "
                  "%d inliers, parallax %.1f px", float(np.linalg.norm(prior.v_w)),
                  float(np.linalg.norm(prior.omega_c)), found.n_inliers, found.parallax_px)
        return True

    def _adapt_pixel_noise(self, frame: FrameFeatures, dt_s: float, sigma_px: float) -> None:
        """Feed the inliers' residuals after the update and H P+ H^T to the pixel-noise
        estimate (``noise_adaptation``, eqs. 2 and 3), and give every feature of the state
        its noise ratio for the next frame; ``sigma_px`` is the frame-wide pixel noise std
        the frame was updated with."""
        assert self.store is not None and self.pixel_noise is not None
        rows = np.flatnonzero(frame.accepted)
        state = self.store.state
        if rows.size >= 2 and frame.is_current(self.store):
            post = predict_measurements(state, self.camera).subset(rows)
            HPHt = innovation_covariances(state, post, 0.0)
            self.pixel_noise.update(frame.search.uv_px[rows] - post.uv_px, HPHt, dt_s,
                                    post.feature_ids,
                                    sigma_px * frame.pred.noise_ratio[rows])
        if not self.config.noise.per_feature:
            return  # every ratio stays 1
        ids = np.asarray(state.feature_ids(), dtype=np.intp)
        self.pixel_noise.forget(ids)
        if ids.size:
            state.set_pixel_noise_ratios(ids, self.pixel_noise.feature_ratios(ids))

    def _map_config(self) -> FrontendConfig:
        """The configuration map management adds features with: the adapted pixel noise
        (a new feature's ray uncertainty) when ``noise.adaptation`` is ``residuals``."""
        if self.pixel_noise is None:
            return self.config
        return dataclasses.replace(self.config, sigma_pixel=self.pixel_noise.sigma_pixel)

    # ------------------------------------------------------------------ output
    def _T_w_c(self) -> np.ndarray:
        assert self.state is not None
        return pose_matrix(self.state.x_v[0:3], self.state.x_v[3:7])

    def _estimate(
        self,
        timestamp_s: float,
        frame_index: int,
        frame: FrameFeatures | None,
        health: TrackingState,
        reinitialised: bool,
        relocalised: bool,
        timing: dict[str, float],
        multiview_start: bool = False,
    ) -> Estimate:
        state = self.state
        if state is None:  # waiting for the target, or relocalising
            return Estimate(timestamp_s, frame_index, self._last_T_w_c.copy(),
                            np.eye(6) * 1e6, np.zeros(3), np.zeros(3),
                            health, (), timing, False)
        x_v = state.x_v
        points, covs_w, kinds = map_points(state)
        reports = []
        if frame is None:
            reports = [FeatureReport(slot.feature_id, p_w, cov, kind) for slot, p_w, cov, kind
                       in zip(state.slots(), points, covs_w, kinds)]
        else:
            ids = np.asarray(frame.pred.feature_ids).tolist()
            rows = dict(zip(ids, range(len(ids))))  # frame.row_of(), from Python ints
            res = frame.search
            # one copy of each per-row array (the reports' rows are views of these, not of
            # the working set), and Python bools once
            uv_pred, S, uv_meas = frame.pred.uv_px.copy(), frame.S.copy(), res.uv_px.copy()
            visible, found = frame.pred.visible.tolist(), res.found.tolist()
            accepted, searched = frame.accepted.tolist(), res.searched.tolist()
            for slot, p_w, cov, kind in zip(state.slots(), points, covs_w, kinds):
                r = rows.get(slot.feature_id)
                if r is not None and visible[r]:
                    reports.append(FeatureReport(
                        slot.feature_id, p_w, cov, kind, uv_predicted=uv_pred[r], S=S[r],
                        uv_measured=uv_meas[r] if found[r] else None,
                        matched=bool(accepted[r]), searched=bool(searched[r]),
                    ))
                else:
                    reports.append(FeatureReport(slot.feature_id, p_w, cov, kind))
        return Estimate(
            timestamp=timestamp_s,
            frame_index=frame_index,
            T_w_c=pose_matrix(x_v[0:3], x_v[3:7]),
            pose_cov_w=pose_covariance_w(x_v, state.P_vv),
            v_w=x_v[7:10].copy(),
            omega_c=x_v[10:13].copy(),
            state=health,
            features=tuple(reports),
            timing_ms=timing,
            reinitialised=reinitialised,
            relocalised=relocalised,
            multiview_start=multiview_start,
        )
