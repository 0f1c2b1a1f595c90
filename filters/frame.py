"""The per-frame working set: what one frame knows about every feature of the store.

Built from the :class:`~monoslam.filters.features.FeatureStore` by :func:`predict_frame`
(Davison 2007 sec. 3.4: the predicted pixel h_i and innovation covariance
S_i = H_i P H_i^T + R of every feature, ``measurement``), then filled in by the stages in
order: ``selected`` (:mod:`~monoslam.filters.selection`), ``search``
(:mod:`~monoslam.filters.matching`), ``accepted`` and ``nis_mean``
(:mod:`~monoslam.filters.rejection`). Every array has one row per feature, in the state
order of the layout it was built from (``feature_ids``); rows never move.

A working set belongs to one layout of the store (``layout``): after features are added,
removed or converted its slots and Jacobians describe a state that no longer exists
(:meth:`FrameFeatures.is_current` is False and the state-side stages refuse it). Its
predicted pixels stay those of the current features across a conversion
(:meth:`FrameFeatures.has_same_features`), which is all that placing new corners needs;
after an addition or removal a new prediction is made.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import measurement
from .camera import CameraModel
from .features import FeatureStore
from .gain_terms import SharedGain
from .search import SearchResult


def empty_search(n: int) -> SearchResult:
    """A search outcome of ``n`` rows where nothing was searched."""
    return SearchResult(
        found=np.zeros(n, dtype=bool), uv_px=np.full((n, 2), np.nan),
        score=np.full(n, np.nan), searched=np.zeros(n, dtype=bool),
        ambiguous=np.zeros(n, dtype=bool),
    )


@dataclass
class FrameFeatures:
    """One frame's predictions and decisions, a row per feature.

    Attributes:
        layout: the store layout the rows follow.
        members: the store's feature membership the rows follow.
        pred: predictions with Jacobians (``pred.feature_ids`` are the rows' ids).
        S: (N, 2, 2) innovation covariances, pixels^2.
        selected: (N,) bool, chosen for active search.
        search: search outcome, (N,) rows (not searched where not selected).
        accepted: (N,) bool, inliers used by the update.
        nis_mean: mean NIS of the accepted matches at the prior (None when none).
        klt_recovered: the frame was re-predicted from KLT tracks (Liu et al. 2014).
        S_search: (N, 2, 2) search gates when they differ from ``S`` (a KLT search prior,
            ``recovery``), else None. Only where to look: the update weighs every match
            with ``S``, the prior of the filter.
        uv_search: (N, 2) centres of the search gates when they differ from the
            prediction ``pred.uv_px`` (the KLT search prior), else None.
        mean_impulse: (6,) the mean of the process noise this frame was predicted with
            (KLT, ``recovery``), or None (zero).
        probe_x: (n,) the state mean of the KLT probe of the search prior
            (``recovery.klt_search_prior``), RANSAC's hypothesis 0; None without one.
        noise_excess_px2: (N,) the part of each feature's measurement variance above the
            frame-wide sigma^2 (per-feature noise, ``noise_adaptation``), px^2: it widens
            S without making the feature more informative. None when every ratio is 1.
        shared_gain: P H^T and S of the found matches at the predicted state, computed
            once for the motion models and the update (``gain_terms``); None before.
    """

    layout: int
    members: int
    pred: measurement.MeasurementPrediction
    S: np.ndarray
    selected: np.ndarray
    search: SearchResult
    accepted: np.ndarray
    nis_mean: float | None = None
    klt_recovered: bool = False
    S_search: np.ndarray | None = None
    uv_search: np.ndarray | None = None
    mean_impulse: np.ndarray | None = None
    probe_x: np.ndarray | None = None
    noise_excess_px2: np.ndarray | None = None
    shared_gain: SharedGain | None = None

    @property
    def gates(self) -> np.ndarray:
        """(N, 2, 2) the covariances whose chi2 ellipses the search looks in."""
        return self.S if self.S_search is None else self.S_search

    @property
    def gate_centres(self) -> np.ndarray:
        """(N, 2) the pixels the search gates are centred on."""
        return self.pred.uv_px if self.uv_search is None else self.uv_search

    @property
    def n(self) -> int:
        return len(self.pred)

    @property
    def feature_ids(self) -> np.ndarray:
        return self.pred.feature_ids

    @property
    def n_accepted(self) -> int:
        return int(self.accepted.sum())

    def is_current(self, store: FeatureStore) -> bool:
        """True while the store's layout is the one these rows follow."""
        return self.layout == store.layout

    def has_same_features(self, store: FeatureStore) -> bool:
        """True while no feature was added to or removed from the store (the predicted
        pixels are still those of its features; slots may have moved)."""
        return self.members == store.members

    def row_of(self) -> dict[int, int]:
        """{feature id: row}."""
        return {int(fid): r for r, fid in enumerate(self.pred.feature_ids)}


def predict_frame(store: FeatureStore, camera: CameraModel, sigma_px: float) -> FrameFeatures:
    """A fresh working set: h, H and S of every feature of the store at the current mean."""
    pred = measurement.predict_measurements(store.state, camera)
    S = measurement.innovation_covariances(store.state, pred, sigma_px)
    n = len(pred)
    excess = (pred.pixel_variances(sigma_px) - sigma_px**2
              if np.any(pred.noise_ratio != 1.0) else None)
    return FrameFeatures(store.layout, store.members, pred, S, np.zeros(n, dtype=bool),
                         empty_search(n), np.zeros(n, dtype=bool),
                         noise_excess_px2=excess)


def predict_pixels(store: FeatureStore, camera: CameraModel) -> measurement.MeasurementPrediction:
    """Pixels (no Jacobians) of every feature of the store's current layout."""
    return measurement.predict_measurements(store.state, camera, with_jacobians=False)
