"""Outlier rejection and the EKF update, behind one interface.

Each strategy takes the working set after search, decides which matches are inliers,
updates the filter with them (``FilterState`` stays the only writer of x and P; the
update is the sparse one of ``update``) and returns the accepted rows:

- ``ransac``: 1-point RANSAC with rescue of high-innovation inliers (Civera et al. 2010,
  Algorithm 1 and sec. 3.3); it makes its own two updates;
- ``jcbb``: the largest jointly compatible subset (Neira & Tardos 2001; Liu et al. 2014),
  then one update;
- ``gate``: every match inside its search gate, one update.

The iterated EKF (``iterated.iterations`` > 1, Liu et al. 2014) replaces the single update
of ``jcbb`` and ``gate``, and each of 1-point RANSAC's two partial updates (the hypotheses
stay single-step corrections). With a pixel noise near the images' own (``noise``) the
single linearisation of a partial update is no longer good enough (see
``noise_adaptation``).

A new strategy is a class with ``update(state, camera, frame, rng) -> accepted (N,)``
registered in :data:`STRATEGIES`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from .camera import CameraModel
from .configuration import ConfigError
from .frame import FrameFeatures
from .gating import nis
from .iterated import IteratedConfig, iterated_ekf_update
from .jcbb import JcbbConfig, jcbb_matches
from .ransac import RansacConfig, one_point_ransac
from .state import FilterState
from .update import ekf_update

if TYPE_CHECKING:
    from .config import FrontendConfig


class OutlierRejection(Protocol):
    """Decide the inliers of a searched frame and update the filter with them."""

    def update(self, state: FilterState, camera: CameraModel, frame: FrameFeatures,
               rng: np.random.Generator) -> np.ndarray:
        """Update ``state`` (n,) / (n, n) with the inliers among the found, visible rows of
        ``frame`` (N features: ``frame.search.uv_px`` (N, 2), ``frame.pred``, ``frame.S``
        (N, 2, 2)). Returns (N,) bool, the rows accepted and used by the update."""
        ...


class _Strategy:
    """The shared frame: the found, visible matches in, the accepted rows out."""

    def update(self, state: FilterState, camera: CameraModel, frame: FrameFeatures,
               rng: np.random.Generator) -> np.ndarray:
        """(N,) bool accepted rows of ``frame`` (N features), see
        :meth:`OutlierRejection.update`."""
        matched = np.asarray(frame.search.found & frame.pred.visible)
        accepted = np.zeros(frame.n, dtype=bool)
        if matched.any():
            accepted[self._inliers(state, camera, frame, matched, rng)] = True
        return accepted

    def _inliers(self, state: FilterState, camera: CameraModel, frame: FrameFeatures,
                 matched: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Rows (M,) int accepted among ``matched`` (N,) bool, after updating ``state``
        with them."""
        raise NotImplementedError


class _SingleUpdate(_Strategy):
    """Update once (plain or iterated EKF) with the rows :meth:`keep` keeps."""

    def __init__(self, sigma_px: float, iterated: IteratedConfig) -> None:
        self.sigma_px = sigma_px
        self.iterated = iterated

    def keep(self, state: FilterState, frame: FrameFeatures, matched: np.ndarray) -> np.ndarray:
        """(N,) bool: the rows of ``matched`` (N,) bool to update with (here all)."""
        return matched

    def _inliers(self, state: FilterState, camera: CameraModel, frame: FrameFeatures,
                 matched: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        rows = np.flatnonzero(self.keep(state, frame, matched))
        z = frame.search.uv_px[rows]
        if rows.size and self.iterated.iterations > 1:
            iterated_ekf_update(state, camera, frame.pred, rows, z, self.sigma_px,
                                iterations=self.iterated.iterations,
                                step_tolerance=self.iterated.step_tolerance)
        elif rows.size:
            ekf_update(state, frame.pred, rows, z, self.sigma_px, frame.shared_gain)
        return rows


class GateRejection(_SingleUpdate):
    """Every match found inside its search gate is an inlier."""


class JcbbRejection(_SingleUpdate):
    """JCBB over the matches (Neira & Tardos 2001)."""

    def __init__(self, sigma_px: float, iterated: IteratedConfig, config: JcbbConfig) -> None:
        super().__init__(sigma_px, iterated)
        self.config = config

    def keep(self, state: FilterState, frame: FrameFeatures, matched: np.ndarray) -> np.ndarray:
        """(N,) bool: the rows of ``matched`` (N,) bool in the largest jointly compatible
        set."""
        return matched & jcbb_matches(state, frame.pred, frame.search.uv_px, matched,
                                      self.sigma_px, self.config).compatible


class RansacRejection(_Strategy):
    """1-point RANSAC with rescue (Civera et al. 2010)."""

    def __init__(self, sigma_px: float, config: RansacConfig,
                 iterated: IteratedConfig | None = None) -> None:
        self.sigma_px = sigma_px
        self.config = config
        self.iterated = iterated

    def _inliers(self, state: FilterState, camera: CameraModel, frame: FrameFeatures,
                 matched: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        probe_x = frame.probe_x if self.config.probe_hypothesis else None
        res = one_point_ransac(state, camera, frame.pred, frame.S, frame.search.uv_px,
                               matched, self.sigma_px, rng, self.config, self.iterated,
                               hypothesis_x=probe_x, shared_gain=frame.shared_gain)
        return np.asarray(res.inliers, dtype=int)


STRATEGIES = ("ransac", "jcbb", "gate")


def make_rejection(config: FrontendConfig) -> OutlierRejection:
    """The strategy named by ``config.outlier_rejection``."""
    kind = config.outlier_rejection
    if kind == "ransac":
        return RansacRejection(config.sigma_pixel, config.ransac, config.iterated)
    if kind == "jcbb":
        return JcbbRejection(config.sigma_pixel, config.iterated, config.jcbb)
    if kind == "gate":
        return GateRejection(config.sigma_pixel, config.iterated)
    raise ConfigError(f"frontend.outlier_rejection: {kind!r}; allowed {STRATEGIES}")


def reject_and_update(frame: FrameFeatures, state: FilterState, camera: CameraModel,
                      strategy: OutlierRejection, rng: np.random.Generator) -> None:
    """Run the strategy on ``frame`` (N features) and update ``state``; fill
    ``frame.accepted`` (N,) bool and ``frame.nis_mean`` (float, the mean NIS of the
    accepted matches at the prior prediction ``frame.pred.uv_px`` (N, 2) with ``frame.S``
    (N, 2, 2), for the health monitor; None when nothing was accepted)."""
    frame.accepted = strategy.update(state, camera, frame, rng)
    if frame.accepted.any():
        rows = np.flatnonzero(frame.accepted)
        innov = frame.search.uv_px[rows] - frame.pred.uv_px[rows]
        frame.nis_mean = float(nis(innov, frame.S[rows]).mean())
    else:
        frame.nis_mean = None
