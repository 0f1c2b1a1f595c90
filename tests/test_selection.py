"""Feature selection: most informative first, bounded, oversized gates last."""

from __future__ import annotations

import numpy as np
from monoslam.filters.selection import select_for_search

G, BOX = 5.991, 120.0


def _S(sigmas_px: list[float]) -> np.ndarray:
    return np.array([np.eye(2) * s**2 for s in sigmas_px])


def test_all_visible_are_searched_within_budget() -> None:
    visible = np.array([True, False, True, True])
    chosen = select_for_search(visible, _S([1, 2, 3, 4]), 3, G, BOX)
    np.testing.assert_array_equal(chosen, visible)


def test_most_informative_first_at_most_the_budget() -> None:
    sigmas = [1.0, 5.0, 2.0, 8.0, 3.0, 4.0]
    visible = np.array([True, True, True, False, True, True])
    chosen = select_for_search(visible, _S(sigmas), 3, G, BOX)
    assert chosen.sum() == 3
    # the largest S among the visible ones: 5, 4, 3 (8 is not visible)
    np.testing.assert_array_equal(np.flatnonzero(chosen), [1, 4, 5])


def test_a_gate_too_big_for_the_box_is_a_last_resort() -> None:
    # sigma 30 px: box side 2 sqrt(5.991 * 900) + 1 = 148 px > 120 px
    sigmas = [30.0, 1.0, 2.0, 3.0]
    visible = np.ones(4, bool)
    chosen = select_for_search(visible, _S(sigmas), 3, G, BOX)
    np.testing.assert_array_equal(np.flatnonzero(chosen), [1, 2, 3])
    # with room left it is chosen after every gate that fits
    chosen = select_for_search(np.r_[visible, True], _S(sigmas + [40.0]), 4, G, BOX)
    np.testing.assert_array_equal(np.flatnonzero(chosen), [0, 1, 2, 3])


def test_fits_is_the_search_box_test_per_axis() -> None:
    """A gate whose box sides fit (110 px each) is a normal candidate, chosen by its
    trace before smaller gates, although 2 sqrt(g trace S) = 154 px exceeds the box: the
    selection uses the search's own per-axis test (``gating.gate_fits``)."""
    round_ = np.eye(2) * 54.5**2 / G  # sides 2 * 54.5 + 1 = 110 px
    wide = np.diag([(60.0**2) / G, 1.0])  # x side 121 px: too large
    S = np.array([wide, round_, np.eye(2), np.eye(2) * 4])
    chosen = select_for_search(np.ones(4, bool), S, 2, G, BOX)
    np.testing.assert_array_equal(np.flatnonzero(chosen), [1, 3])


def test_a_noisy_feature_does_not_pass_for_an_informative_one() -> None:
    """Per-feature noise (noise_adaptation): feature 1's S is wide because its own R is
    (24 px^2 above the frame-wide one), not its prior; ranked by the trace less twice
    that excess it comes after features 2 and 4 (traces 8 and 18 against 50 - 48)."""
    sigmas = [1.0, 5.0, 2.0, 1.5, 3.0]
    excess = np.array([0.0, 24.0, 0.0, 0.0, 0.0])
    chosen = select_for_search(np.ones(5, bool), _S(sigmas), 2, G, BOX)
    np.testing.assert_array_equal(np.flatnonzero(chosen), [1, 4])
    chosen = select_for_search(np.ones(5, bool), _S(sigmas), 2, G, BOX, excess)
    np.testing.assert_array_equal(np.flatnonzero(chosen), [2, 4])
