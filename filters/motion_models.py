"""Two motion models in one filter: hand-held and vehicle, weighed by the images.

A hand-held camera turns quickly (angular accelerations of several rad/s^2); a camera
on a car turns slowly but may move fast. One constant-velocity prior cannot serve both:
the hand-held one makes a 10 Hz car's gates far too wide and lets rotation explain its
translation, the vehicle one cannot follow a hand. The two models here share the state and
the transition f (constant velocity, ``motion``) and differ only in the impulse covariance
Pn (``sigma_a_mps2``, ``sigma_alpha_radps2`` against ``vehicle_sigma_a_mps2``,
``vehicle_sigma_alpha_radps2``).

With a shared f, the interacting multiple model filter (IMM, Blom and Bar-Shalom 1988)
reduces to one filter whose process noise is the probability-weighted mixture of the
models' (moment matching of the mixed prediction: means equal, covariances
F P F^T + sum_k mu_k Q_k). Per processed frame:

1. Markov step: mu_pred = Pi(dt)^T mu, Pi(dt) the transition matrix over dt of a
   continuous-time chain that leaves each model at rate 1 / ``model_switch_time_s``: the
   same chain at any frame rate or with dropped frames, and neither model's probability
   ever reaches zero;
2. the prediction uses sigma^2 = sum_k mu_pred_k sigma_k^2 (Q is linear in Pn);
3. after outlier rejection, each model's likelihood of the accepted innovations, jointly:
   S_k = S_mix + (H_v G) (Pn_k - Pn_mix) (H_v G)^T (S_mix the joint innovation covariance
   of the accepted matches at the prior, H_v G the Jacobian of the pixels with respect to
   the impulses). When the frame was re-predicted with a mean impulse n from KLT tracks
   (``recovery``), the innovations are taken against the prediction without it,
   nu + H_v G n to first order: the impulse is part of the motion the models must explain;
4. mu = mu_pred * L_k / sum.

The joint (not per-feature) likelihood matters: the innovations of one frame share the
camera's error and are strongly correlated.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .frame import FrameFeatures
from .motion import MotionConfig, df_dn, quat_normalise_jacobian
from .state import CAMERA_DIM


def model_sigmas(config: MotionConfig) -> np.ndarray:
    """(K, 2) (sigma_a, sigma_alpha) of each model: hand-held first; the agile hand-held
    model (both stds times ``agile_noise_ratio``) when ``agile_model`` is on; the vehicle
    model when ``multiple_model`` is on."""
    rows = [(config.sigma_a_mps2, config.sigma_alpha_radps2)]
    if config.agile_model:
        rows.append((config.sigma_a_mps2 * config.agile_noise_ratio,
                     config.sigma_alpha_radps2 * config.agile_noise_ratio))
    if config.multiple_model:
        rows.append((config.vehicle_sigma_a_mps2, config.vehicle_sigma_alpha_radps2))
    return np.array(rows, dtype=np.float64)


def shake_sigmas(config: MotionConfig) -> np.ndarray:
    """(K, 2) the part of each model's (sigma_a, sigma_alpha) that is shake, rows as in
    :func:`model_sigmas`: sqrt(ratio^2 - 1) times the hand-held stds for the agile model
    (its variance is the hand-held one plus the shake's), zero for the others."""
    sig = model_sigmas(config)
    shake = np.zeros_like(sig)
    if config.agile_model:
        shake[1] = sig[0] * math.sqrt(config.agile_noise_ratio**2 - 1.0)
    return shake


def sigmas_at(sigmas: np.ndarray, shake: np.ndarray, dt_s: float,
              shake_time_s: float) -> np.ndarray:
    """(K, 2) the stds of ``sigmas`` (K, 2) to use over an interval of ``dt_s``.

    Davison's impulse n = a dt holds the acceleration constant over the interval
    (variance sigma^2 dt^2), right for the hand's own motion. A shake of correlation time
    tau averages out over longer intervals: once dt > 2 tau its impulse variance grows as
    sigma^2 (2 tau) dt, as white acceleration's does. The shake's part (``shake`` (K, 2),
    :func:`shake_sigmas`) of the variance is therefore scaled by min(1, 2 tau / dt): all
    of it at 30 Hz with tau = 1/60 s, a third at 10 Hz.
    """
    factor = min(1.0, 2.0 * shake_time_s / dt_s) if dt_s > 0 else 1.0
    return np.sqrt(sigmas**2 - (1.0 - factor) * shake**2)


def impulse_variances(sigmas: np.ndarray, dt_s: float) -> np.ndarray:
    """(K, 6) diagonal of Pn_k = diag(sigma_a^2 dt^2 I3, sigma_alpha^2 dt^2 I3)."""
    return np.repeat((sigmas * dt_s) ** 2, 3, axis=1)


def noise_jacobian(x_v: np.ndarray, dt_s: float) -> np.ndarray:
    """(13, 6) G of the prediction from ``x_v`` (zero mean impulse), with the quaternion
    normalisation folded in as in ``motion.transition``."""
    G = df_dn(x_v, dt_s)
    x_q = np.asarray(x_v, dtype=np.float64)[3:7]
    G[3:7] = quat_normalise_jacobian(x_q) @ G[3:7]
    return G


def low_rank_log_likelihoods(S_mix: np.ndarray, A: np.ndarray, deltas: np.ndarray,
                              nu: np.ndarray) -> np.ndarray:
    """(K,) log N(nu; 0, S_k) up to a common constant, S_k = S_mix + A diag(delta_k) A^T,
    with one Cholesky factor of S_mix (2M, 2M) instead of one per model: the models differ
    only in the 6 impulse variances, so the matrix determinant lemma and Woodbury's
    identity reduce each to 6 x 6 algebra,

        log det S_k = log det S_mix + log det(I + D_k C),
        nu^T S_k^-1 nu = nu^T S_mix^-1 nu - b^T (I + D_k C)^-1 D_k b,

    with C = A^T S_mix^-1 A and b = A^T S_mix^-1 nu (D_k may be singular or negative:
    the form never inverts it). A model whose S_k is not positive definite gets -inf.

    Args:
        S_mix: (2M, 2M) joint innovation covariance at the mixed prior.
        A: (2M, 6) Jacobian of the pixels with respect to the impulses (H_v G).
        deltas: (K, 6) impulse variances of each model minus the mixed ones.
        nu: (2M,) innovations.
    """
    try:
        L = np.linalg.cholesky(S_mix)
    except np.linalg.LinAlgError:
        return np.full(deltas.shape[0], -np.inf)
    a = np.linalg.solve(L, nu)
    B = np.linalg.solve(L, A)
    C = B.T @ B
    b = B.T @ a
    base = -0.5 * float(a @ a) - float(np.log(np.diag(L)).sum())
    out = np.empty(deltas.shape[0])
    eye = np.eye(A.shape[1])
    for k, d in enumerate(deltas):
        M = eye + d[:, None] * C
        sign, logdet = np.linalg.slogdet(M)
        if sign <= 0:
            out[k] = -np.inf
            continue
        out[k] = base + 0.5 * float(b @ np.linalg.solve(M, d * b)) - 0.5 * logdet
    return out


class MotionModelMixture:
    """Probabilities of the motion models of ``config`` and the mixed prior they give.

    ``probabilities`` (K,) sums to 1; ``reset`` returns to equal probabilities. With
    ``adaptive_pixel_noise`` every motion model comes twice, with the measurement noise
    ``sigma_pixel`` and ``sigma_pixel * pixel_noise_low_ratio`` (``pixel_sigmas``).
    """

    def __init__(self, config: MotionConfig, sigma_pixel: float = 1.0) -> None:
        self.config = config
        sig = model_sigmas(config)
        levels = [sigma_pixel]
        if config.adaptive_pixel_noise:
            levels.append(sigma_pixel * config.pixel_noise_low_ratio)
        self.sigmas = np.tile(sig, (len(levels), 1))
        self._shake = np.tile(shake_sigmas(config), (len(levels), 1))
        self._sigmas_dt = self.sigmas  # the stds of the last predicted interval
        self.pixel_sigmas = np.repeat(np.array(levels), len(sig))
        self.sigma_pixel = sigma_pixel
        self.reset()

    def reset(self) -> None:
        k = len(self.sigmas)
        self.probabilities = np.full(k, 1.0 / k)
        self._predicted = self.probabilities.copy()
        self._G: np.ndarray | None = None
        self._dt_s = 0.0

    @property
    def predicted(self) -> np.ndarray:
        """(K,) the probabilities after the last Markov step (before this frame's update)."""
        return self._predicted

    @property
    def n_models(self) -> int:
        return len(self.sigmas)

    def mixed_sigmas(self, probabilities: np.ndarray) -> np.ndarray:
        """(2,) sqrt(sum_k mu_k sigma_k^2) of (sigma_a, sigma_alpha), the stds of the last
        predicted interval (:func:`sigmas_at`)."""
        return np.sqrt(probabilities @ self._sigmas_dt**2)

    def predict(self, x_v: np.ndarray, dt_s: float) -> MotionConfig:
        """The Markov step over ``dt_s`` from the camera state ``x_v`` (13,) before the
        prediction; returns the mixed motion configuration to predict with."""
        mu = self.probabilities
        k = self.n_models
        if k == 1:
            self.sigma_pixel = float(self.pixel_sigmas[0])
            return self.config
        # continuous-time chain leaving each model at rate 1 / tau towards the others
        # equally: Pi(dt) = 1/K + (I - 1/K) exp(-K dt / ((K - 1) tau)), exactly
        # composable (two steps of dt/2 are one step of dt)
        decay = math.exp(-k * dt_s / ((k - 1) * self.config.model_switch_time_s))
        mu = 1.0 / k + (mu - 1.0 / k) * decay
        self._predicted = mu
        self._G = noise_jacobian(x_v, dt_s)
        self._dt_s = dt_s
        self._sigmas_dt = sigmas_at(self.sigmas, self._shake, dt_s,
                                    self.config.agile_shake_time_s)
        self.sigma_pixel = float(np.sqrt(mu @ self.pixel_sigmas**2))
        s_a, s_alpha = self.mixed_sigmas(mu)
        return dataclasses.replace(self.config, sigma_a_mps2=float(s_a),
                                   sigma_alpha_radps2=float(s_alpha))

    def log_likelihoods(self, frame: FrameFeatures, rows: np.ndarray, S_joint: np.ndarray,
                        mean_impulse: np.ndarray | None) -> np.ndarray:
        """(K,) log-likelihood of each model given the accepted ``rows`` of ``frame``
        (S_joint: their joint innovation covariance at the prior, 2M x 2M)."""
        assert self._G is not None
        var = impulse_variances(self._sigmas_dt, self._dt_s)  # (K, 6)
        var_mix = self._predicted @ var
        r2 = self.pixel_sigmas**2
        r2_mix = self._predicted @ r2
        nu = (frame.search.uv_px[rows] - frame.pred.uv_px[rows]).reshape(-1)
        HG = frame.pred.dh_dxv[rows].reshape(-1, CAMERA_DIM) @ self._G  # (2M, 6)
        if mean_impulse is not None:
            # the innovations against the prediction without the impulse, to first order
            nu = nu + HG @ mean_impulse
        if np.all(r2 == r2_mix):
            return low_rank_log_likelihoods(S_joint, HG, var - var_mix, nu)
        out = np.empty(self.n_models)
        for k in range(self.n_models):
            S_k = S_joint + (HG * (var[k] - var_mix)) @ HG.T
            S_k[np.diag_indices_from(S_k)] += r2[k] - r2_mix
            try:
                L = np.linalg.cholesky(S_k)
            except np.linalg.LinAlgError:
                out[k] = -np.inf
                continue
            e = np.linalg.solve(L, nu)
            out[k] = -0.5 * float(e @ e) - float(np.log(np.diag(L)).sum())
        return out

    def update(self, frame: FrameFeatures, rows: np.ndarray, S_joint: np.ndarray | None,
               mean_impulse: np.ndarray | None) -> None:
        """Bayes' rule on the models with this frame's evidence (nothing when fewer than
        two matches were accepted)."""
        mu = self._predicted
        if self.n_models > 1 and S_joint is not None and rows.size >= 2:
            ll = self.log_likelihoods(frame, rows, S_joint, mean_impulse)
            if np.any(np.isfinite(ll)):
                w = mu * np.exp(ll - np.max(ll))
                if w.sum() > 0:
                    mu = w / w.sum()
        self.probabilities = np.asarray(mu, dtype=np.float64)
