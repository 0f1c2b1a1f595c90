"""Gating: chi-square quantiles, normalised innovation squared, gate ellipses and boxes.

One definition of each, used by feature selection, active search, 1-point RANSAC, JCBB,
the outlier-rejection strategies and the health monitor.

A 2-d innovation nu with covariance S (pixels^2) is *inside the gate* g when

    NIS = nu^T S^-1 nu <= g,                              (Bar-Shalom et al. 2001, sec. 5.4)

an ellipse centred on the prediction. ``g`` is a quantile of chi2 with 2 degrees of
freedom: ``g = chi2_quantile(p, 2) = -2 ln(1 - p)`` (5.991 for p = 95 %, Civera et al.
2010's code; 9.21 for 99 %; Davison 2007's "3 sigma" 9.0 is p = 98.9 %). The search gate
``search.gate_chi2`` is given as that quantile (``chi2_probability`` gives its p); RANSAC
and JCBB take probabilities.

The axis-aligned bounding box of the ellipse {d : d^T S^-1 d <= g} has half sides
sqrt(g S_xx), sqrt(g S_yy) (the extreme of d_x over the ellipse). Its side in whole pixels
of candidate centres is ``2 * half + 1`` (the centre pixel plus both half sides): that is
the size compared with ``search.max_box_px`` everywhere (``gate_fits``).
"""

from __future__ import annotations

import math

import numpy as np


def chi2_quantile(probability: float, dof: int = 2) -> float:
    """Quantile x with P(chi2_dof <= x) = probability, for an even ``dof`` >= 2.

    dof 2 has the closed form -2 ln(1 - p); larger even dof use
    :func:`chi2_quantiles_even_dof`. A probability of 1 or more gives inf (no gate).
    """
    if dof < 2 or dof % 2:
        raise ValueError(f"chi2_quantile: dof must be even and >= 2, got {dof}")
    if probability >= 1.0:
        return math.inf
    if dof == 2:
        return -2.0 * math.log1p(-probability)
    return float(chi2_quantiles_even_dof(dof // 2, probability)[-1])


def chi2_probability(quantile: float, dof: int = 2) -> float:
    """P(chi2_2 <= quantile) = 1 - exp(-quantile / 2): the probability of a 2-dof gate."""
    if dof != 2:
        raise ValueError("chi2_probability: only 2 degrees of freedom are needed")
    return -math.expm1(-0.5 * quantile)


def _normal_quantile(probability: float) -> float:
    """Phi^{-1}(p) by Newton's method on Phi(z) = (1 + erf(z / sqrt 2)) / 2."""
    z = 0.0
    for _ in range(60):
        step = (0.5 * (1.0 + math.erf(z / math.sqrt(2.0))) - probability) / (
            math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
        )
        z -= max(min(step, 2.0), -2.0)
        if abs(step) < 1e-13:
            break
    return z


def chi2_quantiles_even_dof(k_max: int, probability: float) -> np.ndarray:
    """chi2 quantiles for 2, 4, ..., 2 k_max degrees of freedom: (k_max,).

    For 2k degrees of freedom the upper tail has a closed form (a Poisson sum)
    Q(x) = exp(-x/2) sum_{i<k} (x/2)^i / i!, evaluated in the log domain. Newton's method on
    Q(x) = 1 - p, vectorised over k, starts from the Wilson-Hilferty approximation
    (within ~1 %) and converges to ~1e-12 relative in a few steps; no scipy needed.
    """
    if k_max <= 0:
        return np.zeros(0)
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    k = np.arange(1, k_max + 1, dtype=np.float64)
    i = np.arange(k_max, dtype=np.float64)
    log_fact = np.array([math.lgamma(v + 1.0) for v in i])  # log i!
    mask = i[None, :] < k[:, None]  # (k_max, k_max): terms i < k of each row
    dof = 2.0 * k
    z = _normal_quantile(probability)
    h = 2.0 / (9.0 * dof)
    x = np.maximum(dof * (1.0 - h + z * np.sqrt(h)) ** 3, 1e-3)  # Wilson-Hilferty
    tail = 1.0 - probability
    for _ in range(50):
        half = x / 2.0
        log_terms = np.where(mask, i[None, :] * np.log(half)[:, None] - log_fact[None, :], -np.inf)
        top = log_terms.max(axis=1)
        log_q = top + np.log(np.exp(log_terms - top[:, None]).sum(axis=1)) - half
        # chi2 density with 2k dof: x^(k-1) exp(-x/2) / (2^k (k-1)!)
        log_pdf = (k - 1.0) * np.log(x) - half - k * math.log(2.0) - log_fact[k.astype(int) - 1]
        step = (np.exp(log_q) - tail) / np.exp(log_pdf)
        x = np.maximum(x + step, 0.5 * x)
        if np.all(np.abs(step) < 1e-12 * x):
            break
    return x


def nis(nu: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Normalised innovation squared nu^T S^-1 nu of (N, 2) innovations and (N, 2, 2)
    covariances: (N,). Closed-form 2x2 inverse; inf where S is not positive definite."""
    nu = np.asarray(nu, dtype=np.float64).reshape(-1, 2)
    S = np.asarray(S, dtype=np.float64).reshape(-1, 2, 2)
    a, b, d = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    det = a * d - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (d * nu[:, 0] ** 2 - 2.0 * b * nu[:, 0] * nu[:, 1] + a * nu[:, 1] ** 2) / det
    return np.where(det > 0, q, np.inf)


def gate_half_extents(S: np.ndarray, gate_chi2: float) -> np.ndarray:
    """(N, 2) half sides (px) of the bounding boxes of the gate ellipses of (N, 2, 2) S:
    the extreme of x over {d: d^T S^-1 d <= g} is sqrt(g S_xx)."""
    S = np.asarray(S, dtype=np.float64).reshape(-1, 2, 2)
    diag = np.stack([S[:, 0, 0], S[:, 1, 1]], axis=1)
    return np.asarray(np.sqrt(gate_chi2 * np.clip(diag, 0.0, None)))


def gate_box_sides(S: np.ndarray, gate_chi2: float) -> np.ndarray:
    """(N, 2) sides in pixels of the candidate-centre boxes, ``2 * half + 1``."""
    return 2.0 * gate_half_extents(S, gate_chi2) + 1.0


def gate_fits(S: np.ndarray, gate_chi2: float, max_box_px: float) -> np.ndarray:
    """(N,) bool: both sides of the gate's box are at most ``max_box_px`` (the one test of
    "is this gate small enough to search", used by selection and search)."""
    sides = gate_box_sides(S, gate_chi2)
    return np.asarray((sides[:, 0] <= max_box_px) & (sides[:, 1] <= max_box_px))
