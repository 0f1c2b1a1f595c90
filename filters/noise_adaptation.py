"""Measurement noise adapted from the update's own residuals (covariance matching).

The default pixel noise (``frontend.sigma_pixel`` 1 px) is a hand-held camera's guess. On
rendered frames the matches are ~0.08 px RMS from the truth, on real ones it depends on
the camera, the blur and the texture, and a fixed R that is 10x too large makes every
covariance the filter reports ~100x too large (camera NEES 0.06 instead of 6). This module
estimates R from the innovation sequence instead (Mehra 1972; the residual-based form of
Mohamed and Schwarz 1999, eq. 23): after the update, the residual of an inlier is
r = z - h(x+) and, for a filter whose R is right,

    E[r r^T] = R - H P+ H^T,   so   R_hat = r r^T + H P+ H^T                    (1)

Used as a fixed-point iteration, (1) converges slowly when R is far too large: H P+ H^T is
then itself computed with the wrong R and dominates. Taking the trace of (1) divided by
sigma^2 instead, E[r^T r] = sigma^2 (2M - tr(H P+ H^T) / sigma^2), gives the residual
variance per residual degree of freedom, as in least squares (RSS / (n - p); the hat
matrix's trace is tr(H P+ H^T) / sigma^2):

    sigma_hat^2 = sum_i |r_i|^2 / (2M - sum_i tr(H_i P+ H_i^T) / sigma^2)      (2)

over the frame's M inliers (R isotropic, sigma^2 I). With a flat prior (the state fixed by
the measurements alone) (2) is unbiased whatever sigma the update used, so it moves in one
step where (1) creeps (``tests/test_noise_adaptation.py``). It is smoothed over time with a
time constant (``time_constant_s``; an exponential window, the same at any frame rate) and
clipped to [``min_sigma_pixel``, ``max_sigma_pixel``].

Measured (``filters/README.md``): 0.02-0.05 px on rendered frames, 0.5-1.25 px on TUM
teddy. The NEES rises towards its bounds, but the rendered sequences lose accuracy: their
match errors are per-feature biases (correlated across 20 frames), which a white-noise R at
their size over-trusts, so the option is off by default.

Pure numpy, no state but the running estimate; ``Frontend`` calls :meth:`update` after
each frame's update and predicts the next frame with :attr:`sigma_pixel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .configuration import setting


@dataclass(frozen=True)
class NoiseAdaptationConfig:
    """The ``frontend.noise`` section: adaptive measurement noise (off by default)."""

    adaptive_pixel: bool = setting(
        False, doc="estimate the pixel noise from the update residuals (noise_adaptation)")
    time_constant_s: float = setting(
        0.3, low=1e-3, high=1e4, doc="time constant of the running estimate, s")
    min_sigma_pixel: float = setting(
        0.05, low=0.01, high=20.0, doc="floor of the adapted pixel noise std, px")
    max_sigma_pixel: float = setting(
        2.0, low=0.01, high=50.0, doc="ceiling of the adapted pixel noise std, px")

    def validate(self) -> None:
        if self.min_sigma_pixel > self.max_sigma_pixel:
            raise ValueError(
                f"min_sigma_pixel ({self.min_sigma_pixel}) must not exceed "
                f"max_sigma_pixel ({self.max_sigma_pixel})")


def residual_variance(residuals_px: np.ndarray, HPHt_post: np.ndarray,
                      sigma_px: float) -> float | None:
    """One frame's isotropic measurement variance, px^2, from the residuals after the
    update with pixel noise ``sigma_px``: eq. (2), sum |r_i|^2 / (2M - sum tr(H P+ H^T)_i /
    sigma^2), or None when the residual degrees of freedom are below one.

    Args:
        residuals_px: (M, 2) z - h(x+) of the inliers, after the update.
        HPHt_post: (M, 2, 2) H P+ H^T of the same features (the posterior's pixel
            covariance, without R), the diagonal blocks of the joint one.
        sigma_px: the pixel noise std the update used.
    """
    r = np.asarray(residuals_px, dtype=np.float64).reshape(-1, 2)
    C = np.asarray(HPHt_post, dtype=np.float64).reshape(-1, 2, 2)
    if r.shape[0] == 0 or r.shape[0] != C.shape[0]:
        raise ValueError(f"need matching non-empty residuals and covariances, got "
                         f"{r.shape[0]} and {C.shape[0]}")
    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    dof = 2.0 * r.shape[0] - float(np.trace(C, axis1=1, axis2=2).sum()) / sigma_px**2
    if dof < 1.0:
        return None
    return float(np.sum(r * r)) / dof


class PixelNoiseEstimator:
    """Running estimate of the pixel noise std from the update residuals.

    ``sigma_pixel`` starts at the configured ``frontend.sigma_pixel`` (clipped) and moves
    towards each frame's :func:`residual_variance` with weight 1 - exp(-dt / tau).
    """

    def __init__(self, config: NoiseAdaptationConfig, sigma_pixel: float) -> None:
        self.config = config
        self.initial_sigma_pixel = float(sigma_pixel)
        self.reset()

    def reset(self) -> None:
        """Back to the configured pixel noise."""
        self._variance = self._clip(self.initial_sigma_pixel) ** 2
        self.n_updates = 0

    def _clip(self, sigma: float) -> float:
        return float(np.clip(sigma, self.config.min_sigma_pixel, self.config.max_sigma_pixel))

    @property
    def sigma_pixel(self) -> float:
        """The pixel noise std to predict, search and update the next frame with, px."""
        return self._clip(math.sqrt(self._variance))

    def update(self, residuals_px: np.ndarray, HPHt_post: np.ndarray, dt_s: float) -> None:
        """Fold one frame's inliers in (nothing with fewer than two: too little evidence,
        and a frame that barely matched says more about the matcher than the noise).

        Args:
            residuals_px: (M, 2) z - h(x+) of the frame's M inliers after the update, px.
            HPHt_post: (M, 2, 2) H P+ H^T of the same features, px^2 (the posterior's
                pixel covariance without R, see :func:`residual_variance`).
            dt_s: time since the previous frame, s (> 0): the smoothing weight is
                1 - exp(-dt_s / time_constant_s).
        """
        r = np.asarray(residuals_px, dtype=np.float64).reshape(-1, 2)
        if r.shape[0] < 2 or not np.all(np.isfinite(r)):
            return
        if dt_s <= 0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        frame_var = residual_variance(r, HPHt_post, self.sigma_pixel)
        if frame_var is None:
            return
        w = 1.0 - math.exp(-dt_s / self.config.time_constant_s)
        self._variance += w * (frame_var - self._variance)
        # the clip bounds the state too, so a long spell at a bound leaves it promptly
        self._variance = self._clip(math.sqrt(max(self._variance, 0.0))) ** 2
        self.n_updates += 1
