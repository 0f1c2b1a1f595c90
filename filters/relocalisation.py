"""The contract between the front end and a map that can relocalise it.

``filters`` depends on nothing of ours, so the keyframe map (``monoslam.backends``) is
reached only through this protocol; the front end takes any object that implements it.

Williams, Klein and Reid 2007 ("Real-time SLAM relocalisation", ICCV): when MonoSLAM is
lost, find the camera's pose from matches of the current image against a map, then hand
the pose back to the EKF in the same frame. Here the map is a keyframe map with binary
descriptors and 3D points (Mur-Artal et al. 2015 style) that the front end feeds while it
tracks (``observe``) and queries while it is lost (``relocalise``).

The front end's side (``Frontend``):

- after every frame it calls ``observe(gray, estimate)`` (cheap: an implementation that
  does real work runs it elsewhere, e.g. in a worker process, and only enqueues here);
- when the health monitor declares the filter lost, it calls
  ``relocalise(gray, timestamp_s)`` on the next informative frames, at most
  ``relocalisation.queries`` of them and within ``relocalisation.timeout_s`` of frame
  time; on a result it restarts the EKF at ``T_w_c`` in the same world frame and scale,
  with XYZ features at the seeds' points (patches cut from this image at ``uv_px``), and
  the frame's ``Estimate`` says ``relocalised``; otherwise it starts a new map on the
  frame of the last failed query, and the map may re-anchor that new map later
  (``take_frame_change``, ``backends/mapping/reanchor.py``, in the spirit of ORB-SLAM3's
  Atlas, Campos et al. 2021, where a map started after a loss is merged when a place is
  recognised). Since a new map costs no history, waiting pays only when the camera is in
  a mapped place, which the first lit frame already shows; a camera in a place not mapped
  yet (a car driving on) is tracked again at once instead of coasting lost;
- at start-up, while ``can_relocalise()`` is true (a loaded map), it tries ``relocalise``
  before starting a map of its own, so a run localises in a saved map's frame;
- lost on frames without information (a dark gap), the filter is kept aside; when the
  first informative frame relocalises with a tight fit and the kept features in view
  (:func:`can_resume`), :func:`resume_at_pose` puts that kept filter's camera at the
  relocalised pose and tracking goes on with the filter's own features (their positions
  and joint covariance, in the old frame and scale) instead of a new filter on the
  seeds: the map's points, triangulated from two or three keyframes, are far less
  accurate relative to each other than the filter's converged features;
- after every frame (after ``observe``) it calls ``take_frame_change()``: when the map has
  moved under the filter (a new map merged into an old one) and wants the filter in its
  frame, it answers once with the similarity, and the front end applies it to its whole
  state (``change_of_frame.py``); later estimates are in the map's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .camera import CameraModel
from .configuration import setting
from .geometry import rotmat_to_quat
from .measurement import predict_measurements
from .sim3 import Sim3
from .state import FilterState
from .update import pose_error_jacobian

if TYPE_CHECKING:
    from .estimate import Estimate


@dataclass(frozen=True)
class RelocalisationConfig:
    """The front end's side of relocalisation (the ``frontend.relocalisation`` section).

    Used only when the front end is given a :class:`Relocaliser`; without one the filter
    starts a new map on the frame after it is lost, as before.
    """

    timeout_s: float = setting(
        3.0, low=0.0, high=3600.0,
        doc="when lost (or at start-up with a loaded map), try relocalising for at most "
            "this much frame time before starting a new map, s",
    )
    queries: int = setting(
        1, low=1, high=100_000,
        doc="when lost, informative frames on which the map is asked (within timeout_s) "
            "before a new map starts on the last of them; the map re-anchors the new map "
            "when it recognises an old place (start-up with a loaded map: timeout_s only)",
    )
    max_seeds: int = setting(
        40, low=3, high=1000,
        doc="map points taken as XYZ features when restarting from a relocalisation",
    )
    resume_sigma_factor: float = setting(
        5.0, low=1.0, high=1000.0,
        doc="a filter kept through a dark gap resumes at the relocalised pose with the "
            "PnP's stds times this (they count pixel noise only, not the map points' own "
            "errors): its features, searched in gates that wide, then correct the pose",
    )
    resume_max_rms_px: float = setting(
        2.0, low=0.0, high=100.0,
        doc="a filter kept through a dark gap resumes at the relocalised pose only when "
            "the fit's RMS reprojection error is at most this; a looser fit (a real camera's "
            "partial view of the map: its pose errs by degrees along the rotation-"
            "translation ambiguity, beyond the features' gates) restarts the filter on "
            "the map's points instead",
    )
    resume_min_visible: int = setting(
        10, low=1, high=10_000,
        doc="... and only when at least this many of its features project into the image "
            "at that pose (a camera moved elsewhere in the dark, a kidnap, sees none of "
            "them: it restarts on the map's points, which hold its scale)",
    )


@dataclass(frozen=True)
class MapSeed:
    """One map point matched in the current image, offered to the restarting filter.

    Attributes:
        point_w: (3,) position in the world frame, map units (metres when metric).
        uv_px: (2,) where it was matched in the current image (distorted pixels).
        sigma_w: std of the point's position in each axis, map units.
        landmark_id: the point's id in the map (kept so later observations can be tied).
    """

    point_w: np.ndarray
    uv_px: np.ndarray
    sigma_w: float
    landmark_id: int


@dataclass(frozen=True)
class Relocalisation:
    """A verified pose of the current frame in the map's world frame.

    Attributes:
        T_w_c: (4, 4) camera-to-world pose from PnP + RANSAC on matched map points.
        pose_sigma_m: std of the position, map units (rotation std follows from the fit).
        pose_sigma_rad: std of the orientation, radians.
        seeds: matched map points (inliers of the fit) to start the EKF's features from.
        keyframe_id: the keyframe that was recognised.
        n_inliers: inliers of the geometric verification.
        fit_rms_px: RMS reprojection error of those inliers at ``T_w_c``, pixels (inf
            when the map does not say).
    """

    T_w_c: np.ndarray
    pose_sigma_m: float
    pose_sigma_rad: float
    seeds: tuple[MapSeed, ...]
    keyframe_id: int
    n_inliers: int
    fit_rms_px: float = float("inf")


class Relocaliser(Protocol):
    """A map that the front end feeds while tracking and asks while lost."""

    def observe(self, gray: np.ndarray, estimate: Estimate) -> None:
        """Take one processed frame ((H, W) uint8) and its estimate; must return quickly."""
        ...

    def can_relocalise(self) -> bool:
        """True when the map holds anything to relocalise against."""
        ...

    def relocalise(self, gray: np.ndarray, timestamp_s: float) -> Relocalisation | None:
        """A verified pose of this (H, W) uint8 frame in the map, or None."""
        ...

    def take_frame_change(self) -> Sim3 | None:
        """A change of world frame the front end must apply to its filter now (given once),
        or None."""
        ...


def can_resume(found: Relocalisation, state: FilterState, camera: CameraModel,
               config: RelocalisationConfig) -> bool:
    """True when the filter ``state`` kept through a dark gap should resume at ``found``
    (:func:`resume_at_pose`) rather than restart on the map's points: a tight fit
    (``resume_max_rms_px``) and enough of its features in view at that pose
    (``resume_min_visible``)."""
    if not found.fit_rms_px <= config.resume_max_rms_px:
        return False
    x = state.x.copy()
    x[0:3] = found.T_w_c[:3, 3]
    x[3:7] = rotmat_to_quat(found.T_w_c[:3, :3])
    pred = predict_measurements(state, camera, x=x, with_jacobians=False)
    return int(np.count_nonzero(pred.visible)) >= config.resume_min_visible


# The kept filter's pose prior is widened to at least this many times the relocalised pose's
# std before the pose is applied, so that the result is the relocalised pose (the prior
# predicted over a dark gap is no information worth keeping).
_PRIOR_OVER_MEASUREMENT = 100.0


def resume_at_pose(state: FilterState, found: Relocalisation, config: RelocalisationConfig,
                   sigma_v_mps: float, sigma_omega_radps: float) -> None:
    """Put the camera of a filter kept through a dark gap at the relocalised pose.

    The features keep their means; the camera's velocity becomes a rest prior (stds
    ``sigma_v_mps``, ``sigma_omega_radps``: unknown after the gap), its pose prior is widened
    (its rows and columns scaled, which keeps its correlations with the features) and moved
    onto ``found.T_w_c``, and the relocalised pose, with the PnP's stds times
    ``config.resume_sigma_factor``, is applied as an EKF measurement of the pose
    (position r_w and world-frame rotation error, ``update.pose_error_jacobian``). With the
    widened prior this is the limit of an EKF update by the relocalised pose: the camera is
    at that pose with about its covariance, and each feature's covariance becomes the one
    given the camera (the cross terms that tied it to the camera's old pose are spent).
    The next update by the features' own measurements then corrects the pose in the
    filter's own frame and scale (Williams, Klein and Reid 2007 restart from the map's
    points instead; here the filter's features are the map points around the pose, with
    their joint covariance).

    Args:
        state: the kept filter (changed in place).
        found: the relocalisation (pose in the filter's world frame).
        config: the ``frontend.relocalisation`` section.
        sigma_v_mps, sigma_omega_radps: stds of the rest prior on the velocity.
    """
    n = state.n
    state.replace_velocity_prior(np.zeros(3), np.zeros(3), np.diag(
        [sigma_v_mps**2] * 3 + [sigma_omega_radps**2] * 3))
    sigma_m = config.resume_sigma_factor * found.pose_sigma_m
    sigma_rad = config.resume_sigma_factor * found.pose_sigma_rad
    q_old = state.x_v[3:7]
    q_new = rotmat_to_quat(found.T_w_c[:3, :3])
    if float(q_new @ q_old) < 0:  # the same rotation, the sign the filter has
        q_new = -q_new
    P_vv = state.P_vv
    prior_m = float(np.sqrt(max(np.max(np.diag(P_vv)[0:3]), 1e-300)))
    # a quaternion component's std is about half the rotation std (dq = (0, dtheta / 2))
    prior_q = float(np.sqrt(max(np.max(np.diag(P_vv)[3:7]), 1e-300)))
    J = np.eye(n)
    J[0:3, 0:3] *= max(1.0, _PRIOR_OVER_MEASUREMENT * sigma_m / prior_m)
    J[3:7, 3:7] *= max(1.0, _PRIOR_OVER_MEASUREMENT * 0.5 * sigma_rad / prior_q)
    x_new = state.x.copy()
    x_new[0:3] = found.T_w_c[:3, 3]
    x_new[3:7] = q_new
    state.apply_change_of_coordinates(x_new, J)
    # the pose measurement, its innovation zero at the moved mean: the covariance only
    H = np.zeros((6, n))
    H[0:3, 0:3] = np.eye(3)
    H[3:6, 3:7] = pose_error_jacobian(q_new)
    R = np.diag([sigma_m**2] * 3 + [sigma_rad**2] * 3)
    PHt = state.P @ H.T
    L = np.linalg.cholesky(H @ PHt + R)
    B = np.linalg.solve(L, PHt.T).T  # P H^T L^-T: P - K S K^T = P - B B^T
    state.apply_update(np.zeros(n), downdate=B)

