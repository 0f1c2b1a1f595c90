"""EKF update exploiting the sparsity of H, and the pose covariance for the Estimate record.

Each measurement row pair H_j is non-zero only in the 13 camera columns and its own
feature's 3 or 6 columns (Davison 2007 sec. 3.5), so

    P H^T   = P[:, cam] Hv^T + P[:, feat_j] Hy_j^T         (n, 2M), two thin products
    S       = H P H^T + R          from the rows of P H^T   (2M, 2M)
    W       = P H^T S^-1,   dx = W nu,   P <- P - W S W^T

with R = diag((sigma_px * noise_ratio_j)^2 I): ``sigma_px`` frame-wide, scaled per
feature by the prediction's ``noise_ratio`` (1 unless ``noise.per_feature``).

P H^T and S are ``gain_terms.gain_terms``; a frame computes them once for all its
matches (``gain_terms.SharedGain``) and an update of a subset takes its columns.

No dense n x n H product is ever formed. The covariance update is computed as
P - B B^T with B = P H^T L^-T, S = L L^T (Cholesky): B B^T equals W S W^T exactly, is
exactly symmetric (numpy maps B @ B.T to BLAS syrk), and subtracting it costs one
n x n x 2M product. P stays exactly symmetric (every writer in FilterState keeps it so, and
the difference of two exactly symmetric matrices is exactly symmetric, which saves a
symmetrisation pass as expensive as the product). In exact arithmetic P - W S W^T is the
Schur complement of S in the joint covariance of (x, z), hence positive semi-definite;
rounding can only leave O(eps |P|) negative eigenvalues in directions of (near) zero
variance (the gauge), which the sigma^2 I in every later S absorbs. S itself is
factorised by Cholesky, which raises numpy.linalg.LinAlgError if it is not PD rather than
silently corrupting P.
The Joseph form (I - WH) P (I - WH)^T + W R W^T would guarantee PD under a sub-optimal gain
but costs O(n^3) per update; with the optimal gain it is algebraically the same as the
form used here, so it is not used.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .gain_terms import SharedGain, gain_terms
from .geometry import quat_right_matrix
from .measurement import MeasurementPrediction, feature_columns
from .state import CAMERA_DIM, FilterState


def _stacked_jacobians(
    pred: MeasurementPrediction, idx: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hv (2M, 13), Hy (M, 2, 6) and the (M, 6) feature column windows of rows idx."""
    Hv = pred.dh_dxv[idx].reshape(-1, CAMERA_DIM)
    Hy = pred.dh_dy[idx]
    cols = feature_columns(pred.starts[idx], n)
    return Hv, Hy, cols


def _gain_terms(
    state: FilterState, pred: MeasurementPrediction, idx: np.ndarray, sigma_px: float,
    shared: SharedGain | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """P H^T (n, 2M) and the lower Cholesky factor L of S (2M, 2M) of the rows ``idx``:
    taken from ``shared`` when it holds them (``gain_terms.SharedGain.restricted``),
    else computed (``gain_terms.gain_terms``)."""
    terms = shared.restricted(state, pred, idx, sigma_px) if shared is not None else None
    PHt, S = terms if terms is not None else gain_terms(state, pred, idx, sigma_px)
    return PHt, np.linalg.cholesky(S)


def lower_triangular_inverse(L: np.ndarray) -> np.ndarray:
    """L^-1 (m, m) of a lower-triangular (m, m) L with a non-zero diagonal (the Cholesky
    factor of S): row by row forward substitution, X[i, :i] = -(L[i, :i] X[:i, :i]) /
    L[i, i], one compiled loop (:func:`_lower_triangular_inverse_kernel`). A sixth of
    the arithmetic of the general inverse (LU and m right-hand sides) numpy.linalg.inv
    makes, and equal to it to rounding (the sums run in another order;
    ``tests/test_update_vectorised.py``)."""
    L = np.ascontiguousarray(L, dtype=np.float64)
    X = np.zeros_like(L)
    _lower_triangular_inverse_kernel(L, X)
    return X


@njit(cache=True, nogil=True)
def _lower_triangular_inverse_kernel(L: np.ndarray, X: np.ndarray) -> None:
    """X (m, m), zero on entry, becomes L^-1: row i from the rows above it, the inner loop
    along a row (contiguous)."""
    for i in range(L.shape[0]):
        inv = 1.0 / L[i, i]
        for k in range(i):
            lik = L[i, k]
            for j in range(k + 1):
                X[i, j] -= lik * X[k, j]
        for j in range(i):
            X[i, j] *= inv
        X[i, i] = inv


def compile_kernels() -> None:
    """Load (or compile) the update's numba kernel now (the first call in a process costs
    numba's start-up and the cache load)."""
    lower_triangular_inverse(np.eye(2))


def joint_innovation_covariance(
    state: FilterState, pred: MeasurementPrediction, idx: np.ndarray, sigma_px: float
) -> np.ndarray:
    """S = H P H^T + R (2M, 2M) of the rows ``idx`` jointly, at the current P
    (nothing changed). Only the rows of P that H touches (the camera's and the M
    features' windows, R = 13 + 6M of them) are read, so the cost does not grow with the
    map, and H is used block by block as in :func:`_gain_terms`: (P H^T) on those rows
    from the camera columns and each feature's own window, then S from the camera rows
    of that and each feature's own rows. The dense product with H restricted to those
    columns gives the same S to rounding (the order of the sums differs;
    ``tests/test_update_vectorised.py`` keeps it as the reference)."""
    idx = np.asarray(idx, dtype=np.intp).reshape(-1)
    n = state.n
    Hv, Hy, cols = _stacked_jacobians(pred, idx, n)
    M = Hy.shape[0]
    if M == 0:
        return np.zeros((0, 0))
    rows = np.concatenate([np.arange(CAMERA_DIM), cols.reshape(-1)])  # (R,) = 13 + 6M
    P_rows = np.take(state.P, rows, axis=0)  # (R, n)
    # (P H^T)[rows] = P[rows, cam] Hv^T + P[rows, feat_j] Hy_j^T for each measurement j
    PHt = P_rows[:, :CAMERA_DIM] @ Hv.T  # (R, 2M)
    # (R, M, 6) with R the fastest axis (numpy's layout of this gather), which einsum's
    # loop runs along; a C-ordered gather makes the same einsum twenty times slower
    P_feat = P_rows[:, cols]
    PHt += np.einsum("rmk,mik->rmi", P_feat, Hy).reshape(rows.size, 2 * M)
    # S = H (P H^T): the camera rows, plus each feature's own 6 rows (XYZ windows meet
    # zero columns of Hy)
    S = Hv @ PHt[:CAMERA_DIM]
    S += np.einsum("mik,mkc->mic", Hy, PHt[CAMERA_DIM:].reshape(M, 6, 2 * M)).reshape(
        2 * M, 2 * M)
    S = 0.5 * (S + S.T)
    S[np.diag_indices(2 * M)] += np.repeat(pred.pixel_variances(sigma_px, idx), 2)
    return np.asarray(S)


def _innovation(pred: MeasurementPrediction, idx: np.ndarray, z_px: np.ndarray) -> np.ndarray:
    z = np.asarray(z_px, dtype=np.float64).reshape(-1, 2)
    if z.shape[0] != idx.shape[0]:
        raise ValueError(f"{idx.shape[0]} rows selected but {z.shape[0]} measurements")
    return (z - pred.uv_px[idx]).reshape(-1)


def kalman_correction(
    state: FilterState,
    pred: MeasurementPrediction,
    idx: np.ndarray,
    z_px: np.ndarray,
    sigma_px: float,
) -> np.ndarray:
    """The mean correction dx = P H^T S^-1 (z - h) (n,) for rows ``idx``; P untouched.
    Used by 1-point RANSAC to build hypotheses (Civera et al. 2010, Alg. 1)."""
    idx = np.asarray(idx, dtype=np.intp).reshape(-1)
    if idx.size == 0:
        return np.zeros(state.n)
    nu = _innovation(pred, idx, z_px)
    PHt, L = _gain_terms(state, pred, idx, sigma_px)
    Linv = lower_triangular_inverse(L)
    return np.asarray(PHt @ (Linv.T @ (Linv @ nu)))


def single_match_corrections(
    state: FilterState,
    pred: MeasurementPrediction,
    idx: np.ndarray,
    z_px: np.ndarray,
    sigma_px: float,
    rows: np.ndarray,
) -> np.ndarray:
    """The mean corrections of H single-match updates, each by one row of ``pred``:
    dx_h = P H_h^T S_h^-1 (z_h - h_h) with S_h = H_h P H_h^T + R_h (2x2), evaluated only
    at the state indices ``rows`` (R,) (1-point RANSAC's hypotheses, Civera et al. 2010,
    Alg. 1, need the camera and the matched features); P untouched.

    Args:
        state: the filter (n,).
        pred: prediction with Jacobians of the current layout.
        idx: (H,) rows of ``pred``, one hypothesis each.
        z_px: (H, 2) their measurements.
        sigma_px: frame-wide pixel noise std (scaled by ``pred.noise_ratio``).
        rows: (R,) sorted state indices holding the camera block (0:13) and every
            feature window of ``idx`` (``feature_columns``).
    Returns:
        (H, R) dx_h[rows]. The same correction as :func:`kalman_correction` up to the
        order of floating-point sums.
    """
    idx = np.asarray(idx, dtype=np.intp).reshape(-1)
    Hv = pred.dh_dxv[idx]  # (H, 2, 13)
    Hy = pred.dh_dy[idx]  # (H, 2, 6)
    cols = feature_columns(pred.starts[idx], state.n)  # (H, 6)
    at = np.searchsorted(rows, cols)  # each window's positions in rows
    P = state.P
    # P H^T on the rows: the camera columns, plus each match's own feature columns
    PHt = P[rows, :CAMERA_DIM] @ Hv.transpose(0, 2, 1)  # (H, R, 2)
    P_feat = np.take(np.take(P, rows, axis=0), cols.ravel(), axis=1).reshape(
        rows.size, idx.size, 6)
    PHt += P_feat.transpose(1, 0, 2) @ Hy.transpose(0, 2, 1)
    ar = np.arange(idx.size)
    S = Hv @ PHt[:, :CAMERA_DIM] + Hy @ PHt[ar[:, None], at]  # (H, 2, 2)
    S = 0.5 * (S + S.transpose(0, 2, 1))
    r2 = pred.pixel_variances(sigma_px, idx)
    S[:, 0, 0] += r2
    S[:, 1, 1] += r2
    nu = np.asarray(z_px, dtype=np.float64).reshape(-1, 2) - pred.uv_px[idx]
    w = np.linalg.solve(S, nu[:, :, None])  # (H, 2, 1): S^-1 nu
    return np.asarray((PHt @ w)[:, :, 0])


def ekf_update(
    state: FilterState,
    pred: MeasurementPrediction,
    idx: np.ndarray,
    z_px: np.ndarray,
    sigma_px: float,
    shared: SharedGain | None = None,
) -> None:
    """Batch EKF update with the measurements ``z_px`` (M, 2) of the rows ``idx`` (M,) of
    ``pred`` (which must carry Jacobians, predicted from the current state layout).
    ``shared``: the frame's gain terms of a superset of ``idx`` at this state
    (``gain_terms.shared_gain``), used when they still hold."""
    idx = np.asarray(idx, dtype=np.intp).reshape(-1)
    if idx.size == 0:
        return
    nu = _innovation(pred, idx, z_px)
    PHt, L = _gain_terms(state, pred, idx, sigma_px, shared)
    Linv = lower_triangular_inverse(L)
    B = PHt @ Linv.T  # (n, 2M): W S W^T = B B^T
    dx = B @ (Linv @ nu)
    state.apply_update(dx, downdate=B)


def normalised_innovation_squared(
    state: FilterState, pred: MeasurementPrediction, idx: np.ndarray, z_px: np.ndarray,
    sigma_px: float,
) -> float:
    """nu^T S^-1 nu of the joint measurement of rows ``idx`` (chi2 with 2M dof)."""
    idx = np.asarray(idx, dtype=np.intp).reshape(-1)
    nu = _innovation(pred, idx, z_px)
    _, L = _gain_terms(state, pred, idx, sigma_px)
    e = np.linalg.solve(L, nu)
    return float(e @ e)


def pose_error_jacobian(q_wc: np.ndarray) -> np.ndarray:
    """(3, 4) Jacobian of the world-frame rotation error delta_theta_w wrt q at q_hat.

    With R = exp([dtheta]x) R_hat, q = dq x q_hat and dq ~ (1, dtheta/2), so
    dtheta = 2 vec(q x q_hat^*): d dtheta / dq = 2 [0 I] R(q_hat^*), where R(p) is the
    right-multiplication matrix. Its null space contains q_hat (a change of norm is not a
    rotation), so the normalisation of q needs no extra factor.
    """
    qn = np.asarray(q_wc, dtype=np.float64) / np.linalg.norm(q_wc)
    conj = qn * np.array([1.0, -1.0, -1.0, -1.0])
    return np.asarray(2.0 * quat_right_matrix(conj)[1:, :] / np.linalg.norm(q_wc))


def pose_covariance_w(x_v: np.ndarray, P_vv: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of (delta_r_w, delta_theta_w) from the (r, q) block of P_vv
    (see monoslam.filters.estimate for the convention)."""
    J = np.zeros((6, 7))
    J[:3, :3] = np.eye(3)
    J[3:, 3:7] = pose_error_jacobian(np.asarray(x_v)[3:7])
    C = J @ np.asarray(P_vv)[:7, :7] @ J.T
    return np.asarray(0.5 * (C + C.T))
