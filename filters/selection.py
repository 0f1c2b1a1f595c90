"""Which features to search this frame (Davison et al. 2007 sec. 3.7).

At most ``max_searched`` of the features predicted in view are searched. When there are
more, the most informative ones go first: the largest trace of the gate covariance (S, or
the KLT search prior's gates), whose measurement reduces the uncertainty most (Davison
2007; Chli and Davison 2008 choose by mutual information, of which the trace of S is the
cheap single-feature proxy). A feature whose gate does not fit the largest search box
(``gating.gate_fits``, the same test the search applies) is chosen only as a last resort,
when fewer than ``max_searched`` gates fit; the search then looks only in the central
``max_box_px`` square of its gate (``search.oversize: clip``) or skips it (``skip``).
"""

from __future__ import annotations

import numpy as np

from .gating import gate_fits


def select_for_search(visible: np.ndarray, S: np.ndarray, max_searched: int,
                      gate_chi2: float, max_box_px: float,
                      noise_excess_px2: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: the features to search, at most ``max_searched``.

    Args:
        visible: (N,) bool, predicted in view.
        S: (N, 2, 2) innovation covariances, pixels^2.
        max_searched: the budget.
        gate_chi2: chi2(2) gate (``search.gate_chi2``).
        max_box_px: largest search box side (``search.max_box_px``).
        noise_excess_px2: (N,) measurement variance above the frame-wide one (per-feature
            noise), px^2, taken off the trace (twice, one per axis) so that a noisier
            feature does not rank as a more informative one; None for none.
    """
    chosen = np.asarray(visible, dtype=bool).copy()
    if chosen.sum() <= max_searched:
        return chosen
    trace = np.trace(S, axis1=1, axis2=2)
    if noise_excess_px2 is not None:
        trace = trace - 2.0 * noise_excess_px2
    fits = gate_fits(S, gate_chi2, max_box_px)
    score = np.where(chosen & fits, trace, -np.inf)
    score = np.where(chosen & ~fits, -1e300, score)  # too large: last resort only
    order = np.argsort(-score, kind="stable")
    chosen[:] = False
    chosen[order[:max_searched]] = np.isfinite(score[order[:max_searched]])
    return chosen
