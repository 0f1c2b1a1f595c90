"""Configuration of the keyframe map (the ``keyframe_map:`` section of the YAML file).

    keyframe_map:
      enabled: true           # feed a keyframe map and relocalise from it when lost
      worker: process         # process | inline (in the caller's thread)
      orb: {features: 600}
      ...

Nothing here imports gtsam or OpenCV: the tools read this section whether or not a map runs.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import ClassVar

from monoslam.filters.configuration import setting


@dataclass(frozen=True)
class OrbConfig:
    """ORB corners and descriptors of a keyframe or a query (``keyframe_map.orb``)."""

    features: int = setting(600, low=50, high=5000, doc="ORB keypoints per image at most")
    levels: int = setting(4, low=1, high=12, doc="pyramid levels")
    scale_factor: float = setting(1.2, low=1.05, high=2.0, doc="pyramid scale step")
    fast_threshold: int = setting(12, low=1, high=100, doc="FAST corner threshold")


@dataclass(frozen=True)
class KeyframeSelectionConfig:
    """When a tracked frame becomes a map keyframe (``keyframe_map.keyframes``).

    A frame is a candidate while the filter tracks, measures ``min_measured`` features and
    is ``min_frames_between`` frames after the last keyframe. It becomes a keyframe when the
    camera moved by ``min_parallax`` of the median scene depth (the parallax a new point
    needs to be triangulated), turned by ``min_rotation_deg``, or when more than
    ``max_turnover`` of the last keyframe's EKF features are no longer measured. The names
    mean what they mean in the backend's policy (``backend.keyframes``).
    """

    min_frames_between: int = setting(4, low=1, high=10000)
    min_measured: int = setting(8, low=3, high=1000)
    min_parallax: float = setting(0.03, low=0.0, high=10.0,
                                  doc="translation over median depth")
    min_rotation_deg: float = setting(5.0, low=0.0, high=180.0)
    max_turnover: float = setting(0.4, low=0.0, high=1.0,
                                  doc="a keyframe once more than this fraction of the last "
                                      "keyframe's features is no longer measured (0: off)")

    moved_keys: ClassVar[Mapping[str, str]] = MappingProxyType({
        "max_overlap": "max_turnover: 1 - max_overlap"})


@dataclass(frozen=True)
class TriangulationConfig:
    """New map points from ORB matches between keyframes (``keyframe_map.triangulation``)."""

    neighbours: int = setting(3, low=1, high=20,
                              doc="newest and most covisible keyframes matched per new one")
    max_hamming: int = setting(50, low=1, high=256, doc="descriptor distance of a match")
    ratio: float = setting(0.8, low=0.1, high=1.0, doc="Lowe ratio of best to second")
    min_parallax_deg: float = setting(1.5, low=0.0, high=90.0, doc="ray angle of a new point")
    max_reprojection_px: float = setting(2.0, low=0.1, high=50.0)
    ekf_max_rel_sigma: float = setting(0.05, low=0.0, high=10.0,
                                       doc="EKF features enter the map when their position "
                                           "std is below this fraction of their depth")


@dataclass(frozen=True)
class VerificationConfig:
    """Geometric verification of a place candidate (``keyframe_map.verification``)."""

    candidates: int = setting(4, low=1, high=50, doc="best-scoring keyframes tried")
    min_score: float = setting(0.02, low=0.0, high=1.0, doc="BoW score a candidate needs")
    max_hamming: int = setting(64, low=1, high=256)
    ratio: float = setting(0.85, low=0.1, high=1.0)
    ransac_px: float = setting(4.0, low=0.5, high=50.0, doc="PnP RANSAC inlier threshold")
    ransac_iterations: int = setting(300, low=10, high=100000)
    min_inliers: int = setting(30, low=6, high=10000, doc="inliers a fit needs")
    min_inlier_ratio: float = setting(0.25, low=0.0, high=1.0)
    max_rms_px: float = setting(2.0, low=0.1, high=50.0,
                                doc="RMS reprojection error of the refined inliers")
    max_sigma_rel: float = setting(0.01, low=0.0, high=10.0,
                                   doc="position sigma of the fit over the median depth")
    refine_max_rel_sigma: float = setting(0.05, low=0.0, high=10.0,
                                          doc="the final pose is refined on the inliers whose "
                                              "depth std is under this fraction of their "
                                              "depth, when there are enough of them")


@dataclass(frozen=True)
class LocalMapConfig:
    """A relocalisation (or re-anchoring) candidate tracked in its local map before it is
    accepted (``keyframe_map.local_map``, ``backends/mapping/local_map.py``)."""

    keyframes: int = setting(10, low=0, high=200,
                             doc="most covisible keyframes of the candidate in the local map")
    rounds: int = setting(2, low=1, high=10,
                          doc="rounds of projection, matching and pose refinement")
    radius_px: float = setting(8.0, low=0.5, high=200.0,
                               doc="matching window of the first round (halved per round)")
    min_radius_px: float = setting(4.0, low=0.5, high=200.0,
                                   doc="the window is never smaller than this")
    max_view_angle_deg: float = setting(60.0, low=1.0, high=180.0,
                                        doc="a point counts as predicted in the image when "
                                            "seen within this angle of its keyframes' rays")
    pnp_min_inliers: int = setting(
        12, low=6, high=10000,
        doc="relocalisation: PnP inliers a candidate needs to be tracked in its local map")
    pnp_max_sigma_rel: float = setting(
        0.03, low=0.0, high=10.0,
        doc="relocalisation: position sigma of the PnP fit over the median depth")
    min_inliers: int = setting(30, low=6, high=10000,
                               doc="local-map inliers a relocalisation needs")
    min_inlier_ratio: float = setting(0.05, low=0.0, high=1.0,
                                      doc="inliers over the local points predicted in the "
                                          "image")
    max_rms_px: float = setting(3.0, low=0.1, high=50.0,
                                doc="RMS reprojection error of the PnP fit and of the "
                                    "local-map track (real images: blur, calibration)")


@dataclass(frozen=True)
class LocalBundleConfig:
    """Local bundle adjustment after each keyframe (``keyframe_map.local_ba``,
    ``backends/mapping/local_ba.py``; ORB-SLAM's local mapping, Mur-Artal et al. 2015
    sec. VI-D): the newest keyframe and its most covisible ones move, with the points they
    see; the other keyframes that see those points hold still."""

    enabled: bool = setting(
        False, doc="refine the newest keyframes and their points after each keyframe (off: "
                   "on the rendered sequences the refined keyframes end farther from the "
                   "truth than the EKF's own poses, and relocalisations in the refined map "
                   "farther from the EKF's frame; backends/README.md)")
    keyframes: int = setting(10, low=1, high=200,
                             doc="the newest keyframe and up to this many minus one of its "
                                 "most covisible keyframes move")
    max_points: int = setting(1000, low=10, high=100000,
                              doc="at most this many points move (most observed first): "
                                  "bounds the graph and its build time")
    fixed_keyframes: int = setting(10, low=0, high=500,
                                   doc="at most this many other keyframes (most shared "
                                       "points first) hold the gauge")
    iterations: int = setting(10, low=1, high=200, doc="Levenberg-Marquardt iterations")
    time_budget_ms: float = setting(
        60.0, low=1.0, high=1e6,
        doc="live maps stop iterating past this (offline, lossless maps run every "
            "iteration so that results are reproducible)")
    sigma_pixel: float = setting(1.0, low=0.05, high=50.0, doc="reprojection noise std, px")
    huber_k: float = setting(1.345, low=0.0, high=100.0,
                             doc="Huber threshold in sigmas (0: plain least squares)")
    outlier_chi2: float = setting(5.991, low=0.1, high=1000.0,
                                  doc="an observation whose squared error over sigma^2 "
                                      "exceeds this (chi2, 2 dof, 95 %) is detached")
    min_observations: int = setting(2, low=2, high=100,
                                    doc="views of a point in the window for it to move")


@dataclass(frozen=True)
class LoopConfig:
    """Loop detection while tracking (``keyframe_map.loops``)."""

    enabled: bool = setting(True)
    min_frames_back: int = setting(150, low=1, high=10**7,
                                   doc="a loop candidate is at least this many frames older")
    min_inliers: int = setting(60, low=6, high=10000)
    max_sigma_rel: float = setting(0.005, low=0.0, high=10.0,
                                   doc="position sigma of the loop's fit over the depth")
    max_sim3_rms_rel: float = setting(0.05, low=0.0, high=10.0,
                                      doc="scatter of the depth ratios that estimate the "
                                          "loop's scale change (median absolute deviation)")
    max_rotation_drift_deg: float = setting(15.0, low=0.0, high=180.0,
                                            doc="loop vs EKF relative rotation")
    max_drift_rel: float = setting(0.3, low=0.0, high=10.0,
                                   doc="loop correction of the position over the path since")
    min_scale_change: float = setting(0.03, low=0.0, high=1.0,
                                      doc="|log scale change| below which the scale is kept")
    min_correction_deg: float = setting(1.0, low=0.0, high=180.0,
                                        doc="rotation error that makes a loop correct the map")
    min_correction_rel: float = setting(0.01, low=0.0, high=10.0,
                                        doc="position error over the path since the old "
                                            "keyframe that makes a loop correct the map")
    bundle_adjust: bool = setting(True, doc="batch BA over the map after a loop correction")
    reanchor: bool = setting(True, doc="merge a new map (started after relocalisation failed) "
                                       "into the old one when it recognises it "
                                       "(backends/mapping/reanchor.py)")
    reanchor_ekf: bool = setting(
        False, doc="after a merge, move the EKF itself (camera, features, covariance) into "
                   "the map's frame (filters/change_of_frame.py) instead of carrying "
                   "ekf_to_map along (backends/mapping/ekf_frames.py)")
    reanchor_ekf_after_loops: bool = setting(
        False, doc="the same after a loop correction of the map")
    min_keyframes_between: int = setting(5, low=1, high=10**6,
                                         doc="keyframes after a closure before the next")


@dataclass(frozen=True)
class KeyframeMapConfig:
    """The keyframe map: place recognition, relocalisation, loop closure, saved maps."""

    enabled: bool = setting(True, doc="run the keyframe map beside the front end")
    worker: str = setting("process", choices=("process", "inline"),
                          doc="where the map runs: its own process or the caller's thread")
    queue_size: int = setting(16, low=1, high=10000, doc="keyframes waiting for the worker")
    worker_niceness: int = setting(10, low=0, high=19,
                                   doc="a live map worker process runs this much nicer than "
                                       "its front end (0: at the same priority)")
    vocabulary_words: int = setting(500, low=16, high=100000,
                                    doc="words of the k-majority vocabulary")
    vocabulary_min_keyframes: int = setting(4, low=1, high=10000,
                                            doc="keyframes before the first training")
    vocabulary_retrain_growth: float = setting(2.0, low=1.1, high=100.0,
                                               doc="retrain when the map grew by this factor")
    vocabulary_max_keyframes: int = setting(120, low=1, high=100000,
                                            doc="no retraining beyond this many keyframes")
    max_keyframes: int = setting(400, low=2, high=100000, doc="hard bound on the keyframes")
    cull_redundancy: float = setting(0.9, low=0.0, high=1.0,
                                     doc="a keyframe whose points are this fraction seen by "
                                         "3 other keyframes is culled (0: never)")
    seed_sigma_rel: float = setting(0.02, low=0.0, high=1.0,
                                    doc="seed point std floor over its depth")
    orb: OrbConfig = field(default_factory=OrbConfig)
    keyframes: KeyframeSelectionConfig = field(default_factory=KeyframeSelectionConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    local_map: LocalMapConfig = field(default_factory=LocalMapConfig)
    local_ba: LocalBundleConfig = field(default_factory=LocalBundleConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
