"""P H^T and S = H P H^T + R of a set of matches, once per frame.

Each measurement row pair H_j is non-zero only in the 13 camera columns and its own
feature's 3 or 6 columns (Davison 2007 sec. 3.5), so

    P H^T = P[:, cam] Hv^T + P[:, feat_j] Hy_j^T      (n, 2M), two thin products
    S     = H (P H^T) + R                              (2M, 2M), from the rows of P H^T

Column pair j of P H^T depends on measurement j alone, and S[j, k] on measurements j and
k alone, so the terms of a subset of the rows are the corresponding columns of P H^T and
the sub-block of S of the whole set: a frame computes them once for all its matches
(:func:`shared_gain`) and every consumer at that state takes its subset
(:meth:`SharedGain.restricted`): the motion models' likelihoods (the joint S of the
accepted matches), the outlier rejection's update (the inliers). Each element is the
same sum of the same products as when the subset is computed on its own, so the subset
equals the direct terms to rounding (``tests/test_shared_gain.py`` keeps the
direct form as the reference).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .measurement import MeasurementPrediction, feature_columns
from .state import CAMERA_DIM, FilterState


def gain_terms(
    state: FilterState, pred: MeasurementPrediction, idx: np.ndarray, sigma_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """P H^T (n, 2M) and S = H P H^T + R (2M, 2M, exactly symmetric) of the rows ``idx``
    (M,) of ``pred`` at the current state, R = diag((sigma_px * noise_ratio_j)^2 I)."""
    if pred.dh_dxv.ndim != 3:
        raise ValueError("the prediction was made without Jacobians")
    starts, _ = state.feature_starts(pred.feature_ids[idx])
    if not np.array_equal(starts, pred.starts[idx]):
        raise ValueError("the prediction is stale: features moved in the state since")
    P = state.P
    n = state.n
    Hv = pred.dh_dxv[idx].reshape(-1, CAMERA_DIM)  # (2M, 13)
    Hy = pred.dh_dy[idx]  # (M, 2, 6)
    cols = feature_columns(pred.starts[idx], n)  # (M, 6)
    M = Hy.shape[0]
    # P[:, cam] Hv^T  +  P[:, feat_j] Hy_j^T   for each measurement j
    PHt = P[:, :CAMERA_DIM] @ Hv.T  # (n, 2M)
    _add_feature_columns(P, np.ascontiguousarray(cols, dtype=np.intp),
                         np.ascontiguousarray(Hy, dtype=np.float64), PHt)
    # S = H (P H^T): the camera rows of PHt, plus each feature's own rows
    S = Hv @ PHt[:CAMERA_DIM]  # (2M, 2M)
    S += np.einsum("mik,mkc->mic", Hy, PHt[cols]).reshape(2 * M, 2 * M)
    S = 0.5 * (S + S.T)
    S[np.diag_indices(2 * M)] += np.repeat(pred.pixel_variances(sigma_px, idx), 2)
    return PHt, S


@njit(cache=True, nogil=True)
def _add_feature_columns(P: np.ndarray, cols: np.ndarray, Hy: np.ndarray,
                         PHt: np.ndarray) -> None:
    """PHt[:, 2j + i] += sum_k P[:, cols[j, k]] Hy[j, i, k]: each measurement's own
    feature columns, P (n, n), cols (M, 6), Hy (M, 2, 6), PHt (n, 2M). Row by row of P,
    so the six columns of each window are read from a row in cache, where the array form
    (``np.einsum("nmk,mik->nmi", P[:, cols], Hy)``) first gathers an (n, M, 6) copy. The
    same sums in the same order (k = 0..5 from 0.0, then one addition) as that einsum;
    ``tests/test_shared_gain.py`` keeps it as the reference."""
    for r in range(PHt.shape[0]):
        for j in range(cols.shape[0]):
            for i in range(2):
                acc = 0.0
                for k in range(6):
                    acc += P[r, cols[j, k]] * Hy[j, i, k]
                PHt[r, 2 * j + i] += acc


def compile_kernels() -> None:
    """Load (or compile) the numba kernel now."""
    P = np.eye(7)
    _add_feature_columns(P, np.arange(6, dtype=np.intp)[None], np.ones((1, 2, 6)),
                         np.zeros((7, 2)))


@dataclass(frozen=True)
class SharedGain:
    """The gain terms of the rows ``rows`` (F,) ascending of ``pred`` at one state
    (``state`` at its ``FilterState.version`` ``state_version``) with the pixel noise ``sigma_px``:
    ``PHt`` (n, 2F) and ``S`` (2F, 2F), measurement f in columns 2f, 2f + 1."""

    state: FilterState
    pred: MeasurementPrediction
    rows: np.ndarray
    sigma_px: float
    state_version: int
    PHt: np.ndarray
    S: np.ndarray

    def restricted(self, state: FilterState, pred: MeasurementPrediction, idx: np.ndarray,
                   sigma_px: float) -> tuple[np.ndarray, np.ndarray] | None:
        """P H^T (n, 2M) and S (2M, 2M) of the rows ``idx`` (M,) of ``pred``, as
        :func:`gain_terms` gives them, when this gain holds them: the same prediction,
        pixel noise and state (unchanged since), every row of ``idx`` among ``rows``.
        None otherwise (the caller computes them)."""
        if (state is not self.state or state.version != self.state_version
                or pred is not self.pred or sigma_px != self.sigma_px):
            return None
        idx = np.asarray(idx, dtype=np.intp).reshape(-1)
        at = np.searchsorted(self.rows, idx)
        if np.any(at >= self.rows.size) or not np.array_equal(
                self.rows[np.minimum(at, self.rows.size - 1)], idx):
            return None
        if idx.size == self.rows.size:  # every row: the terms themselves (read-only)
            return self.PHt, self.S
        c2 = (2 * at[:, None] + np.arange(2)).reshape(-1)  # (2M,) columns of the rows
        return self.PHt[:, c2], self.S[np.ix_(c2, c2)]


def shared_gain(state: FilterState, pred: MeasurementPrediction, rows: np.ndarray,
                sigma_px: float) -> SharedGain:
    """The gain terms of the rows ``rows`` (F,) of ``pred`` at the current state, for
    every consumer at this state (:meth:`SharedGain.restricted`)."""
    rows = np.sort(np.asarray(rows, dtype=np.intp).reshape(-1))
    PHt, S = gain_terms(state, pred, rows, sigma_px)
    PHt.flags.writeable = False  # handed out as they are (SharedGain.restricted)
    S.flags.writeable = False
    return SharedGain(state, pred, rows, float(sigma_px), state.version, PHt, S)
