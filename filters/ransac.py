"""1-point RANSAC for EKF filtering (Civera, Grasa, Davison, Montiel 2010, JFR 27(5)).

Algorithm 1 of the paper, then the rescue of high-innovation inliers (sec. 3.3):

1. Hypotheses from single matches. The EKF prior is strong enough that one match fixes the
   state: ``x_hyp = x + K_i (z_i - h_i)`` (mean only, P untouched;
   ``update.single_match_corrections``, a batch of hypotheses at once).
2. Support: re-predict every matched feature at ``x_hyp`` (no Jacobians) and count those whose
   reprojection error is below ``threshold_px``. The threshold is deliberately low because
   the high-innovation inliers are rescued afterwards. Civera's code uses the measurement
   noise standard deviation (1 px); the default here is 2 px (2 sigma): a threshold of one
   sigma rejects a third of the true matches of a correct hypothesis, so fewer
   hypotheses reach the support eq. 1 stops at and more matches enter the first update,
   with the same precision (``tests/test_ransac.py``).
3. The number of hypotheses adapts to the best support so far (paper eq. 1 with m = 1):
   ``n_hyp = log(1 - p) / log(1 - inlier_ratio)``. With one match per hypothesis there are
   only as many distinct hypotheses as matches, so each match is tried at most once, in a
   random order drawn from the caller's generator.
4. EKF update with the low-innovation inliers of the best hypothesis (``ekf_update``).
5. Rescue: re-predict the remaining matches at the updated state with new Jacobians and
   innovation covariances; those inside the chi2(2) gate (``rescue_probability``) are
   high-innovation inliers and enter a second update.

Departure, hypothesis 0 from the image (``probe_hypothesis``, on): when the KLT search
prior ran this frame (``recovery.klt_search_prior``: wide gates, a low frame rate, a
dropped frame, a jolt), the probe's state, a throw-away copy of the filter updated by
KLT tracks of every feature seen in the previous frame (with its own 1-point RANSAC), is
tried first. With a wide prior (tens of pixels of std at a low frame rate) one match
fixes only two of the camera's six degrees of freedom, so every single-match hypothesis
is poor and a coherent wrong subset can collect the most support: the rest of the
matches, converged features among them, are then rejected and the estimated camera stops
while the true one moves on. The probe summarises the motion of the whole image (in the
spirit of PTAM's motion prior, Klein and Murray 2008) and its support is counted like any
hypothesis (``monoslam bench robustness`` shows its effect over frame rates, dropped
frames and jolts).

Before the hypotheses, matches outside the chi2(2) gate of their *prior* innovation
covariance ``S`` (``prior_gate_probability``) are rejected outright: they are not
individually compatible (the paper's z_IC). Active search already matches inside its gate,
so this only matters for matches from elsewhere (e.g. KLT tracks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import CameraModel
from .configuration import ConfigError, setting
from .gain_terms import SharedGain
from .gating import chi2_quantile
from .gating import nis as gated_nis
from .iterated import IteratedConfig, iterated_ekf_update
from .measurement import (
    MeasurementPrediction,
    feature_columns,
    innovation_covariances,
    predict_measurements,
    project_hypotheses,
)
from .state import CAMERA_DIM, FilterState
from .update import ekf_update, single_match_corrections


@dataclass(frozen=True)
class RansacConfig:
    """1-point RANSAC parameters (Civera et al. 2010; defaults from their MATLAB code except
    ``threshold_px``, see the module docstring).

    Attributes:
        threshold_px: reprojection error below which a match supports a hypothesis, px.
        probability: wanted probability that at least one hypothesis is outlier-free.
        max_hypotheses: hard cap on hypotheses per frame.
        rescue_probability: chi2(2) gate of the high-innovation inlier rescue.
        prior_gate_probability: chi2(2) gate on the prior innovation (1.0 disables it).
        probe_hypothesis: try the KLT probe's state as hypothesis 0 (module docstring).
    """

    threshold_px: float = setting(2.0, low=0.05, high=100.0, doc="support threshold, px")
    probability: float = setting(0.99, low=0.5, high=0.999999, doc="P(one clean hypothesis)")
    max_hypotheses: int = setting(1000, low=1, high=100_000, doc="hypotheses per frame")
    rescue_probability: float = setting(0.99, low=0.5, high=0.999999, doc="rescue chi2 gate")
    prior_gate_probability: float = setting(0.9999, low=0.5, high=1.0, doc="prior chi2 gate")
    probe_hypothesis: bool = setting(
        True, doc="try the KLT probe's state first when the KLT search prior ran")

    def validate(self) -> None:
        if self.threshold_px <= 0:
            raise ConfigError(f"ransac.threshold_px must be > 0, got {self.threshold_px}")


@dataclass(frozen=True)
class RansacResult:
    """Outcome of one frame's 1-point RANSAC update. Indices are rows of the input ``pred``.

    Attributes:
        low_innovation_inliers: (L,) int, supporters of the best hypothesis (first update).
        rescued: (R,) int, high-innovation inliers accepted by the rescue (second update).
        outliers: (O,) int, matched rows rejected.
        hypotheses: number of hypotheses evaluated.
        inlier_ratio: best support / number of individually compatible matches.
    """

    low_innovation_inliers: np.ndarray
    rescued: np.ndarray
    outliers: np.ndarray
    hypotheses: int
    inlier_ratio: float

    @property
    def inliers(self) -> np.ndarray:
        """(L + R,) int, all accepted rows, sorted."""
        return np.sort(np.concatenate([self.low_innovation_inliers, self.rescued]))


def hypotheses_needed(inlier_ratio: float, probability: float) -> float:
    """Civera et al. 2010, eq. 1 with a 1-point model: log(1 - p) / log(1 - inlier_ratio)."""
    if inlier_ratio >= 1.0:
        return 1.0
    if inlier_ratio <= 0.0:
        return math.inf
    return math.log1p(-probability) / math.log1p(-inlier_ratio)


class _Support:
    """The support of hypotheses among C candidate matches: each candidate re-predicted
    at the hypothesis' state (no Jacobians), within ``threshold_px`` of its measurement
    and in view (Civera et al. 2010, Algorithm 1). Only the state entries the candidates'
    predictions read (``rows``: the camera and their feature windows) are formed."""

    def __init__(self, state: FilterState, camera: CameraModel, pred: MeasurementPrediction,
                 cand: np.ndarray, z_cand: np.ndarray, threshold_px: float) -> None:
        self.state, self.camera, self.pred = state, camera, pred
        self.cand, self.z, self.threshold_px = cand, z_cand, threshold_px
        cols = feature_columns(pred.starts[cand], state.n)  # (C, 6)
        needed = np.zeros(state.n, dtype=bool)
        needed[:CAMERA_DIM] = True
        needed[cols] = True
        self.rows = np.flatnonzero(needed)
        self.at = (np.cumsum(needed) - 1)[cols]  # (C, 6) positions in rows
        self.is_id = pred.sizes[cand] == 6
        self.x_rows = state.x[self.rows]

    def of_states(self, x_rows: np.ndarray) -> np.ndarray:
        """(H, C) bool support of H states given at ``rows``, (H, R)."""
        uv, visible = project_hypotheses(x_rows[:, :CAMERA_DIM], x_rows[:, self.at],
                                         self.is_id, self.camera)
        err_px = np.linalg.norm(self.z[None] - uv, axis=2)
        return np.asarray((err_px < self.threshold_px) & visible)

    def of_matches(self, rows: np.ndarray, z_px: np.ndarray, sigma_px: float) -> np.ndarray:
        """(H, C) bool support of the H single-match hypotheses x + K_i (z_i - h_i) by
        the rows (H,) of the prediction (``update.single_match_corrections``)."""
        dx = single_match_corrections(self.state, self.pred, rows, z_px, sigma_px,
                                      self.rows)
        return self.of_states(self.x_rows[None] + dx)


def one_point_ransac(
    state: FilterState,
    camera: CameraModel,
    pred: MeasurementPrediction,
    S: np.ndarray,
    z_px: np.ndarray,
    matched: np.ndarray,
    sigma_px: float,
    rng: np.random.Generator,
    config: RansacConfig,
    iterated: IteratedConfig | None = None,
    hypothesis_x: np.ndarray | None = None,
    shared_gain: SharedGain | None = None,
) -> RansacResult:
    """1-point RANSAC, low-innovation update, rescue and second update (modifies ``state``).

    Args:
        state: ``FilterState`` at the predicted mean.
        camera: camera model for the re-predictions.
        pred: ``MeasurementPrediction`` of N features at the predicted mean, with Jacobians.
        S: (N, 2, 2) prior innovation covariances of ``pred``, pixels^2.
        z_px: (N, 2) measured pixels (rows where ``matched`` is False are ignored).
        matched: (N,) bool, features with a measurement this frame.
        sigma_px: measurement noise standard deviation, pixels (frame-wide; scaled per
            feature by the prediction's ``noise_ratio``).
        rng: seeded generator that orders the hypotheses.
        config: thresholds and hypothesis budget.
        iterated: with ``iterations`` > 1 both updates are iterated EKF updates
            (``iterated``); None or 1: plain EKF updates, as in Civera et al. 2010.
        hypothesis_x: (n,) a whole-state mean tried before the single-match hypotheses
            (the KLT probe's, module docstring); a single-match hypothesis replaces it
            only with strictly more support. Not counted in ``hypotheses``.
        shared_gain: the gain terms of the matches at the predicted state
            (``gain_terms.shared_gain``): the first update takes its inliers' from it.
    """
    z_px = np.asarray(z_px, dtype=np.float64).reshape(-1, 2)
    N = z_px.shape[0]

    def update(p: MeasurementPrediction, rows: np.ndarray, z: np.ndarray) -> None:
        if iterated is not None and iterated.iterations > 1:
            iterated_ekf_update(state, camera, p, rows, z, sigma_px,
                                iterations=iterated.iterations,
                                step_tolerance=iterated.step_tolerance)
        else:  # the shared terms hold for the first update only (state unchanged)
            ekf_update(state, p, rows, z, sigma_px, shared_gain)

    matched = np.asarray(matched, bool) & np.asarray(pred.visible, bool)
    nu = np.where(matched[:, None], z_px - pred.uv_px, 0.0)
    nis = np.full(N, np.inf)
    nis[matched] = gated_nis(nu[matched], np.asarray(S)[matched])
    cand = np.flatnonzero(matched & (nis < chi2_quantile(config.prior_gate_probability, 2)))
    empty = np.zeros(0, dtype=np.int64)
    if cand.size == 0:
        return RansacResult(empty, empty, np.flatnonzero(matched), 0, 0.0)

    # --- hypotheses (Algorithm 1, lines 1-12)
    z_cand = z_px[cand]
    best = np.zeros(cand.size, bool)
    n_needed = math.inf
    order = rng.permutation(cand.size)
    n_hyp = 0
    support = _Support(state, camera, pred, cand, z_cand, config.threshold_px)
    if hypothesis_x is not None:  # hypothesis 0, from the image (module docstring)
        if hypothesis_x.shape != (state.n,):
            raise ValueError(f"hypothesis_x must have the state's shape {(state.n,)}, "
                             f"got {hypothesis_x.shape}")
        best = support.of_states(np.asarray(hypothesis_x)[support.rows][None])[0]
        if best.any():
            n_needed = hypotheses_needed(best.sum() / cand.size, config.probability)
    n_max = min(order.size, config.max_hypotheses)
    size = 1
    while n_hyp < n_max and n_hyp < n_needed:
        # a batch of hypotheses evaluated at once: as many as eq. 1 still asks for (one
        # at first; doubling while no support says how many), then the stopping rule
        # runs over them in order, as if they had been made one by one
        if math.isfinite(n_needed):
            size = math.ceil(n_needed) - n_hyp
        batch = order[n_hyp:min(n_max, n_hyp + size)]
        size *= 2
        supports = support.of_matches(cand[batch], z_px[cand[batch]], sigma_px)
        for s in supports:
            if not (n_hyp < n_needed):
                break
            n_hyp += 1
            if s.sum() > best.sum():
                best = s
                n_needed = hypotheses_needed(best.sum() / cand.size, config.probability)
    low = cand[best]

    # --- update with the low-innovation inliers (Algorithm 1, line 13)
    if low.size:
        update(pred, low, z_px[low])

    # --- rescue of high-innovation inliers (sec. 3.3): new h, H and S at the updated state
    rest = cand[~best]
    rescued = empty
    if rest.size:
        if low.size:
            pred_r = predict_measurements(
                state, camera, feature_ids=np.asarray(pred.feature_ids)[rest]
            )
            S_r = innovation_covariances(state, pred_r, sigma_px)
            rows_r = np.arange(rest.size)
        else:  # nothing changed the state: the prior prediction is still valid
            pred_r, S_r, rows_r = pred, np.asarray(S), rest
        uv_r = np.asarray(pred_r.uv_px)[rows_r]
        nis_r = gated_nis(z_px[rest] - uv_r, np.asarray(S_r)[rows_r])
        ok = np.asarray(pred_r.visible, bool)[rows_r] & (
            nis_r < chi2_quantile(config.rescue_probability, 2)
        )
        if ok.any():
            update(pred_r, rows_r[ok], z_px[rest[ok]])
        rescued = rest[ok]

    accepted = np.zeros(N, bool)
    accepted[low] = True
    accepted[rescued] = True
    return RansacResult(
        low_innovation_inliers=low,
        rescued=rescued,
        outliers=np.flatnonzero(matched & ~accepted),
        hypotheses=n_hyp,
        inlier_ratio=float(best.sum() / cand.size),
    )
