"""Innovation statistics of a run (tools/innovations): NIS and the lag-1 whiteness test on
innovation sequences of known colour."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.estimate import Estimate, FeatureReport, TrackingState
from monoslam.tools.innovations import (
    inlier_nis,
    innovation_summary,
    lag1_correlation,
    whitened_innovations,
)


def _report(fid: int, nu: np.ndarray, S: np.ndarray, matched: bool = True) -> FeatureReport:
    uv_pred = np.array([100.0, 80.0])
    return FeatureReport(feature_id=fid, p_w=np.zeros(3), cov_p_w=np.eye(3),
                         parametrisation="xyz", uv_predicted=uv_pred, S=S,
                         uv_measured=uv_pred + nu, matched=matched)


def _estimates(innovations: np.ndarray, S: np.ndarray) -> list[Estimate]:
    """One estimate per frame t of ``innovations`` (T, F, 2): feature f's innovation."""
    return [Estimate(timestamp=0.1 * t, frame_index=3 * t, T_w_c=np.eye(4),
                     pose_cov_w=np.eye(6), v_w=np.zeros(3), omega_c=np.zeros(3),
                     state=TrackingState.TRACKING,
                     features=tuple(_report(f, nu, S) for f, nu in enumerate(frame)))
            for t, frame in enumerate(innovations)]


def _ar1(phi: float, shape: tuple[int, int], L: np.ndarray, seed: int) -> np.ndarray:
    """(T, F, 2) AR(1) innovations nu_t = L (phi w_{t-1} + sqrt(1 - phi^2) e_t): unit
    whitened variance, lag-1 correlation phi."""
    rng = np.random.default_rng(seed)
    T, F = shape
    w = np.empty((T, F, 2))
    w[0] = rng.standard_normal((F, 2))
    for t in range(1, T):
        w[t] = phi * w[t - 1] + np.sqrt(1 - phi**2) * rng.standard_normal((F, 2))
    return w @ L.T


S = np.array([[4.0, 1.2], [1.2, 2.0]])
L = np.linalg.cholesky(S)


@pytest.mark.parametrize("phi", [0.0, 0.8, -0.5])
def test_lag1_correlation_recovers_the_colour_of_the_sequence(phi: float) -> None:
    """200 frames x 10 features (1990 pairs): rho_1 within 4 sigma (sqrt(1 / 2n)) of phi
    for white, positively and negatively correlated whitened innovations."""
    ests = _estimates(_ar1(phi, (200, 10), L, seed=1), S)
    rho, pairs = lag1_correlation(ests)
    assert pairs == 199 * 10
    assert rho is not None and abs(rho - phi) < 4 / np.sqrt(2 * pairs), rho


def test_whitening_uses_s_and_nis_is_chi2_2() -> None:
    """w = L^-1 nu has unit covariance whatever S is; the NIS of white innovations with
    covariance S averages 2."""
    ests = _estimates(_ar1(0.0, (300, 10), L, seed=2), S)
    w = np.stack([v for e in ests for v in whitened_innovations(e).values()])
    assert np.cov(w.T) == pytest.approx(np.eye(2), abs=0.08)
    assert inlier_nis(ests).mean() == pytest.approx(2.0, abs=0.1)


def test_only_inliers_seen_in_consecutive_processed_frames_are_paired() -> None:
    """Frame indices are labels (here every 3rd): consecutive estimates pair. A feature
    missing from the frame between does not pair across it, outliers and reports without
    S count in neither statistic, and no pair gives None."""
    nu = np.array([0.5, -0.3])
    frames = [
        [_report(1, nu, S), _report(2, nu, S)],
        [_report(1, nu, S), _report(2, nu, S, matched=False)],
        [_report(1, nu, S), _report(2, nu, S)],
        [FeatureReport(feature_id=1, p_w=np.zeros(3), cov_p_w=np.eye(3),
                       parametrisation="xyz", uv_predicted=np.zeros(2),
                       uv_measured=np.ones(2), matched=True)],
    ]
    ests = [Estimate(timestamp=float(t), frame_index=3 * t, T_w_c=np.eye(4),
                     pose_cov_w=np.eye(6), v_w=np.zeros(3), omega_c=np.zeros(3),
                     state=TrackingState.TRACKING, features=tuple(fs))
            for t, fs in enumerate(frames)]
    rho, pairs = lag1_correlation(ests)
    assert pairs == 2 and rho == pytest.approx(1.0)  # feature 1 twice, the same nu
    assert inlier_nis(ests).size == 5  # 2 + 1 + 2 + 0
    assert lag1_correlation(ests[:1]) == (None, 0)
    summary = innovation_summary(ests[3:])
    assert summary == {"inlier_nis_mean": None, "innovation_lag1_correlation": None,
                       "innovation_lag1_pairs": 0}
