"""Iterated EKF update: Gauss-Newton re-linearisation of the measurement model.

Liu et al. 2014 ("Robust monocular SLAM towards motion disturbance") switch between one and
two iterations depending on how ambiguous the state is. The iterated EKF (Bell & Cathey
1993, eq. 6; Bar-Shalom, Li, Kirubarajan 2001, sec. 10.5) is Gauss-Newton on the MAP cost
of prior plus measurements. From the prior mean x0 (covariance P0, never changed between
iterations) and the i-th iterate x_i with h_i = h(x_i), H_i = dh/dx(x_i)::

    K_i     = P0 H_i^T (H_i P0 H_i^T + R)^-1
    x_{i+1} = x0 + K_i (z - h_i - H_i (x0 - x_i))
    P       = (I - K_N H_N) P0                      (with the last linearisation)

The bracket is the residual of the linearisation of h about x_i, evaluated at x0: it is an
ordinary EKF correction of the *prior* state whose "predicted measurement" is
``h_i + H_i (x0 - x_i)`` and whose Jacobian is H_i. So every iteration reuses the sparse
``update.kalman_correction`` (mean only, P untouched) and the last one is the sparse
``update.ekf_update``; with ``iterations=1`` this is exactly ``ekf_update``.

The state is treated additively (quaternion included), as the EKF itself does; the
quaternion of an iterate is not renormalised, the measurement model normalises it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .camera import CameraModel
from .configuration import setting
from .measurement import MeasurementPrediction, feature_columns, predict_measurements
from .state import FilterState
from .update import ekf_update, kalman_correction


@dataclass(frozen=True)
class IteratedConfig:
    """Iterated-update parameters (``frontend.iterated``; the update of jcbb and gate, and
    both partial updates of 1-point RANSAC).

    Attributes:
        iterations: linearisations per update; 1 is the plain EKF, Liu et al. 2014 use 2
            when the state is ambiguous.
        step_tolerance: stop early when |x_{i+1} - x_i| falls below this (state units).
    """

    iterations: int = setting(1, low=1, high=20, doc="linearisations per update")
    step_tolerance: float = setting(1e-9, low=0.0, high=1.0, doc="early stop on the step")


@dataclass(frozen=True)
class IteratedResult:
    """What the iterated update did.

    Attributes:
        iterations: linearisations used (1 = plain EKF; 0 when there was no measurement).
        step_norms: (iterations - 1,) |x_{i+1} - x_i| of the Gauss-Newton steps taken.
        stopped_early: True when the step tolerance or a point going behind the camera
            ended the iteration before ``iterations`` linearisations.
    """

    iterations: int
    step_norms: np.ndarray
    stopped_early: bool


def _apply_sparse_h(pred: MeasurementPrediction, n: int, dx: np.ndarray) -> np.ndarray:
    """H dx for every row of ``pred``: (M, 2), using only the camera and own-feature columns
    (``measurement.feature_columns``; zero Jacobian columns meet the clipped indices)."""
    cols = feature_columns(pred.starts, n)  # (M, 6)
    return np.einsum("mak,k->ma", pred.dh_dxv, dx[:13]) + np.einsum(
        "mak,mk->ma", pred.dh_dy, dx[cols]
    )


def iterated_ekf_update(
    state: FilterState,
    camera: CameraModel,
    pred: MeasurementPrediction,
    idx: np.ndarray,
    z_px: np.ndarray,
    sigma_px: float,
    iterations: int = 2,
    step_tolerance: float = 0.0,
) -> IteratedResult:
    """Iterated EKF update of ``state`` by the rows ``idx`` of ``pred`` (modifies ``state``).

    Args:
        state: a ``FilterState`` at the prior (predicted) mean.
        camera: camera model used to re-predict at each iterate.
        pred: ``MeasurementPrediction`` at the prior mean, with Jacobians.
        idx: (M,) rows of ``pred`` to use.
        z_px: (M, 2) measured pixels for those rows.
        sigma_px: measurement noise standard deviation, pixels (frame-wide; scaled per
            feature by the prediction's ``noise_ratio``).
        iterations: number of linearisations, >= 1 (1 = ``ekf_update``).
        step_tolerance: stop early when |x_{i+1} - x_i| falls below this.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    idx = np.asarray(idx, dtype=np.int64)
    z_px = np.asarray(z_px, dtype=np.float64).reshape(-1, 2)
    if idx.size == 0:
        return IteratedResult(0, np.zeros(0), False)
    feature_ids = np.asarray(pred.feature_ids)[idx]
    x0 = np.array(state.x, copy=True)
    x_i = x0
    lin, rows = pred, idx
    steps: list[float] = []
    stopped_early = False
    for _ in range(iterations - 1):
        x_next = x0 + kalman_correction(state, lin, rows, z_px, sigma_px)
        p_next = predict_measurements(state, camera, feature_ids=feature_ids, x=x_next)
        if not np.all(p_next.p_c[:, 2] > 0.0):
            # a point went behind the camera at the iterate: the projection and its
            # linearisation are meaningless there, keep the previous one. (Leaving the image
            # is not checked: the projection stays smooth just outside it.)
            stopped_early = True
            break
        steps.append(float(np.linalg.norm(x_next - x_i)))
        x_i = x_next
        # linearisation about x_i expressed as a prediction at the prior mean x0
        uv_at_x0 = p_next.uv_px + _apply_sparse_h(p_next, state.n, x0 - x_i)
        lin = dataclasses.replace(p_next, uv_px=uv_at_x0)
        rows = np.arange(idx.size)
        if steps[-1] < step_tolerance:
            stopped_early = len(steps) + 1 < iterations
            break
    ekf_update(state, lin, rows, z_px, sigma_px)
    return IteratedResult(len(steps) + 1, np.asarray(steps), stopped_early)
