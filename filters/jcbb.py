"""Joint Compatibility Branch and Bound (Neira & Tardos 2001, IEEE T-RA 17(6)).

Liu et al. 2014 ("Robust monocular SLAM towards motion disturbance") run JCBB on the
active-search matches to reject those that are not jointly compatible with the others.
In MonoSLAM each map feature has at most one candidate measurement (the best NCC peak inside
its gate), so the interpretation tree of Neira & Tardos reduces to a binary tree: each
candidate is either paired or left unpaired ("star" branch). JCBB finds the largest subset
of candidates whose *joint* innovation passes the chi-square test

    D^2_H = nu_H^T S_H^{-1} nu_H  <  chi2_{2|H|}(p)          (Neira & Tardos 2001, eq. 11)

with ``S_H = H_H P H_H^T + R_H`` the joint innovation covariance of the paired candidates.
Among subsets of equal size the first one reached wins (candidates are searched in order of
increasing individual NIS); a later leaf of the same size replaces it only if its joint NIS
is lower, so the NIS tie-break is not global (the bound prunes equal-size branches).

Incremental joint NIS: along a branch we keep ``L^{-1}`` for the Cholesky factor ``L`` of
``S_H`` and the whitened innovation ``w = L^{-1} nu_H``; adding candidate ``j`` with the
column block ``s = S[H, j]`` costs O(|H|^2):

    b = L^{-1} s,  C = S_jj - b^T b = L_c L_c^T,  w_j = L_c^{-1} (nu_j - b^T w),
    D^2_{H+j} = D^2_H + |w_j|^2,  L^{-1}_{new} = [[L^{-1}, 0], [-L_c^{-1} b^T L^{-1}, L_c^{-1}]]

(block Cholesky / Schur complement). Backtracking only truncates.

Complexity: the tree has up to 2^N leaves, so the exact search is exponential in the worst
case (many mutually incompatible candidates). Each visited node costs O(N^2). The bound
(prune a branch when ``|H| + remaining candidates <= |best|``) makes the common case -- most
candidates compatible -- visit about N nodes: the first descent accepts greedily and sets a
bound that prunes the star branches. ``max_nodes`` caps the work at O(max_nodes * N^2); when
it is hit the best set found so far is returned (it is always jointly compatible, and after
the first descent it is at least a greedy maximal set) and ``JcbbResult.complete`` is False.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .configuration import setting

ColumnBlock = Callable[[int], np.ndarray]
"""A lazy joint covariance: ``f(j) -> (2N, 2)``, the column block j of S_joint."""


@dataclass(frozen=True)
class JcbbConfig:
    """JCBB parameters (Neira & Tardos 2001; Liu et al. 2014 use it on active-search matches).

    Attributes:
        probability: chi-square confidence of the individual and joint gates.
        max_nodes: search budget (interpretation-tree nodes); bounds the worst case.
    """

    probability: float = setting(0.99, low=0.5, high=0.999999, doc="chi2 gate confidence")
    max_nodes: int = setting(5000, low=1, high=10_000_000, doc="search budget, nodes")


@dataclass(frozen=True)
class JcbbResult:
    """Outcome of a JCBB search over N candidates.

    Attributes:
        compatible: (N,) bool, the chosen jointly compatible subset.
        joint_nis: D^2 of the chosen subset (0 for the empty set).
        nodes: interpretation-tree nodes visited.
        complete: False when ``max_nodes`` stopped the search before it proved optimality.
    """

    compatible: np.ndarray
    joint_nis: float
    nodes: int
    complete: bool


def chi2_quantiles_even_dof(k_max: int, probability: float) -> np.ndarray:
    """chi2 quantiles for 2, 4, ..., 2 k_max degrees of freedom: (k_max,).

    For 2k degrees of freedom the CDF has the closed form (a Poisson tail)
    F(x) = 1 - exp(-x/2) sum_{i<k} (x/2)^i / i!, evaluated in the log domain; the quantile is
    found by bisection, vectorised over k. Exact to ~1e-10 relative; no scipy needed.
    """
    if k_max <= 0:
        return np.zeros(0)
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    k = np.arange(1, k_max + 1, dtype=np.float64)
    i = np.arange(k_max, dtype=np.float64)
    log_fact = np.array([math.lgamma(v + 1.0) for v in i])
    mask = i[None, :] < k[:, None]  # (k_max, k_max): terms i < k of each row

    def upper_tail(x: np.ndarray) -> np.ndarray:
        half = np.maximum(x / 2.0, 1e-300)
        log_terms = -half[:, None] + i[None, :] * np.log(half)[:, None] - log_fact[None, :]
        log_terms = np.where(mask, log_terms, -np.inf)
        top = log_terms.max(axis=1)
        return np.exp(top) * np.exp(log_terms - top[:, None]).sum(axis=1)  # 1 - F(x)

    dof = 2.0 * k
    lo = np.zeros(k_max)
    hi = dof + 20.0 * np.sqrt(2.0 * dof) + 60.0
    while np.any(upper_tail(hi) > 1.0 - probability):
        hi *= 2.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        above = upper_tail(mid) > 1.0 - probability  # F(mid) < p: quantile is higher
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    return 0.5 * (lo + hi)


def joint_innovation_covariance(
    state: Any, pred: Any, idx: np.ndarray, sigma_px: float
) -> np.ndarray:
    """S_joint = H P H^T + sigma^2 I for the rows ``idx`` of ``pred``: (2M, 2M), pixels^2.

    H is never built densely: row block i touches the 13 camera columns and the columns of
    its own feature (``pred.dh_dy`` has 6 columns; for an XYZ feature columns 3:6 are zero,
    so the indices they map to are irrelevant and are clipped into range). Cost O(M n 19)
    for ``H P`` plus O(M^2 19) for the product with H^T.

    Args:
        state: a ``FilterState`` (reads ``P``, ``n`` and ``slot(feature_id).start``).
        pred: a ``MeasurementPrediction`` with Jacobians.
        idx: (M,) rows of ``pred``.
        sigma_px: measurement noise standard deviation, pixels.
    """
    idx = np.asarray(idx, dtype=np.int64)
    m = idx.size
    if m == 0:
        return np.zeros((0, 0))
    n = int(state.n)
    P = state.P
    starts = np.array([state.slot(int(f)).start for f in pred.feature_ids[idx]], dtype=np.int64)
    cols = np.empty((m, 19), dtype=np.int64)
    cols[:, :13] = np.arange(13)
    cols[:, 13:] = np.minimum(starts[:, None] + np.arange(6)[None, :], n - 1)
    H_c = np.concatenate([pred.dh_dxv[idx], pred.dh_dy[idx]], axis=2)  # (M, 2, 19)
    HP = np.einsum("mak,mkn->man", H_c, P[cols, :])  # (M, 2, n) = H P, row blocks
    S = np.einsum("mask,nbk->manb", HP[:, :, cols], H_c)  # (M, 2, M, 2)
    S = S.reshape(2 * m, 2 * m)
    S = 0.5 * (S + S.T)  # exact symmetry; round-off of the two products differs
    S[np.diag_indices(2 * m)] += sigma_px**2
    return S


class _Search:
    """Depth-first branch and bound over candidates in a fixed order."""

    def __init__(
        self,
        nu: np.ndarray,
        column_block: ColumnBlock,
        order: np.ndarray,
        thresholds: np.ndarray,
        max_nodes: int,
    ) -> None:
        self.nu = nu  # (N, 2)
        self.column_block = column_block
        self.order = order  # candidates to consider, in search order
        self.thresholds = thresholds  # thresholds[k-1] = chi2_{2k}(p)
        self.max_nodes = max_nodes
        n_c = order.size
        self.L_inv = np.zeros((2 * n_c, 2 * n_c))  # inverse Cholesky factor of S_H
        self.w = np.zeros(2 * n_c)  # L^{-1} nu_H
        self.paired: list[int] = []
        self.best: list[int] = []
        self.best_nis = 0.0
        self.nodes = 0
        self.complete = True

    def run(self) -> None:
        self._visit(0, 0.0)

    def _try_add(self, j: int, nis: float) -> float | None:
        """Joint NIS after pairing candidate j, or None when not jointly compatible."""
        k = len(self.paired)
        col = self.column_block(j)  # (2N, 2)
        S_jj = col[2 * j : 2 * j + 2]
        if k:
            rows = np.array(self.paired)
            s = col.reshape(-1, 2, 2)[rows].reshape(2 * k, 2)  # S[H, j]
            b = self.L_inv[: 2 * k, : 2 * k] @ s  # (2k, 2)
            C = S_jj - b.T @ b
            e = self.nu[j] - b.T @ self.w[: 2 * k]
        else:
            b = np.zeros((0, 2))
            C = S_jj
            e = self.nu[j]
        try:
            L_c = np.linalg.cholesky(0.5 * (C + C.T))
        except np.linalg.LinAlgError:
            return None
        L_c_inv = np.linalg.inv(L_c)
        w_j = L_c_inv @ e
        nis_new = nis + float(w_j @ w_j)
        if nis_new >= self.thresholds[k]:
            return None
        # extend L^{-1} by one block row (entries above the diagonal stay zero)
        self.L_inv[2 * k : 2 * k + 2, : 2 * k] = -L_c_inv @ b.T @ self.L_inv[: 2 * k, : 2 * k]
        self.L_inv[2 * k : 2 * k + 2, 2 * k : 2 * k + 2] = L_c_inv
        self.w[2 * k : 2 * k + 2] = w_j
        return nis_new

    def _visit(self, level: int, nis: float) -> None:
        if not self.complete:
            return
        if self.nodes >= self.max_nodes:
            # budget spent: keep the current (jointly compatible) pairing if it is larger
            self.complete = False
            if len(self.paired) > len(self.best):
                self.best = list(self.paired)
                self.best_nis = nis
            return
        self.nodes += 1
        if level == self.order.size:
            better = len(self.paired) > len(self.best) or (
                len(self.paired) == len(self.best) and nis < self.best_nis
            )
            if better:
                self.best = list(self.paired)
                self.best_nis = nis
            return
        j = int(self.order[level])
        remaining = self.order.size - level - 1
        # Neira & Tardos bound: enter a branch only if it can still beat the best size
        if len(self.paired) + 1 + remaining > len(self.best):
            nis_new = self._try_add(j, nis)
            if nis_new is not None:
                self.paired.append(j)
                self._visit(level + 1, nis_new)
                self.paired.pop()
        # star branch (j unpaired)
        if len(self.paired) + remaining > len(self.best):
            self._visit(level + 1, nis)


def jcbb_search(
    innovations_px: np.ndarray,
    S_joint: np.ndarray | ColumnBlock,
    candidates: np.ndarray | None = None,
    config: JcbbConfig | None = None,
) -> JcbbResult:
    """Largest jointly compatible subset of the candidates (Neira & Tardos 2001).

    Args:
        innovations_px: (N, 2) innovations z - h, pixels.
        S_joint: (2N, 2N) joint innovation covariance in pixels^2 (see
            :func:`joint_innovation_covariance`), or a callable returning its column block
            j, (2N, 2), for lazy evaluation.
        candidates: (N,) bool, features that have a candidate match (default: all).
        config: gate probability and node budget.

    Only individually compatible candidates (nu_j^T S_jj^-1 nu_j < chi2_2(p)) enter the
    tree, as in the paper; they are searched in increasing individual NIS so that good
    pairings are tried first and the bound tightens early.
    """
    cfg = config or JcbbConfig()
    nu = np.asarray(innovations_px, dtype=np.float64).reshape(-1, 2)
    N = nu.shape[0]
    cand = np.ones(N, bool) if candidates is None else np.asarray(candidates, bool).copy()
    if isinstance(S_joint, np.ndarray):
        S_full = np.asarray(S_joint, dtype=np.float64)
        if S_full.shape != (2 * N, 2 * N):
            raise ValueError(f"S_joint must be ({2 * N}, {2 * N}), got {S_full.shape}")

        def column_block(j: int) -> np.ndarray:
            return S_full[:, 2 * j : 2 * j + 2]
    else:
        cache: dict[int, np.ndarray] = {}
        fn = S_joint

        def column_block(j: int) -> np.ndarray:
            if j not in cache:
                cache[j] = np.asarray(fn(j), dtype=np.float64)
            return cache[j]

    gate2 = chi2_quantiles_even_dof(1, cfg.probability)[0]
    individual_nis = np.full(N, np.inf)
    for j in np.flatnonzero(cand):
        S_jj = column_block(int(j))[2 * j : 2 * j + 2]
        individual_nis[j] = float(nu[j] @ np.linalg.solve(S_jj, nu[j]))
    cand &= individual_nis < gate2
    order = np.flatnonzero(cand)
    order = order[np.argsort(individual_nis[order], kind="stable")]
    thresholds = chi2_quantiles_even_dof(order.size, cfg.probability)
    search = _Search(nu, column_block, order, thresholds, cfg.max_nodes)
    search.run()
    compatible = np.zeros(N, bool)
    compatible[search.best] = True
    return JcbbResult(compatible, search.best_nis, search.nodes, search.complete)


def jcbb(
    innovations_px: np.ndarray,
    S_joint: np.ndarray | ColumnBlock,
    candidates: np.ndarray | None = None,
    config: JcbbConfig | None = None,
) -> np.ndarray:
    """(N,) bool: the best jointly compatible association (see :func:`jcbb_search`)."""
    return jcbb_search(innovations_px, S_joint, candidates, config).compatible
