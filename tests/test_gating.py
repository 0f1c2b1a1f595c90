"""The gating module: chi2 quantiles against printed tables, NIS, gate boxes."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.gating import (
    chi2_probability,
    chi2_quantile,
    chi2_quantiles_even_dof,
    gate_box_sides,
    gate_fits,
    gate_half_extents,
    nis,
)


@pytest.mark.parametrize(("probability", "dof", "table"), [
    # Abramowitz & Stegun table 26.8 / NIST handbook 1.3.6.7.4 upper critical values
    (0.95, 2, 5.991), (0.99, 2, 9.210), (0.999, 2, 13.816),
    (0.95, 4, 9.488), (0.99, 4, 13.277), (0.95, 6, 12.592), (0.99, 6, 16.812),
    (0.95, 10, 18.307), (0.99, 20, 37.566), (0.95, 20, 31.410),
])
def test_chi2_quantile_matches_tables(probability: float, dof: int, table: float) -> None:
    assert chi2_quantile(probability, dof) == pytest.approx(table, abs=6e-4)


def test_chi2_quantiles_of_many_dof() -> None:
    q99 = chi2_quantiles_even_dof(60, 0.99)
    assert q99[0] == pytest.approx(-2 * np.log(0.01), rel=1e-9)  # closed form for 2 dof
    assert q99[59] == pytest.approx(158.950, abs=1e-3)
    assert np.all(np.diff(q99) > 0)
    with pytest.raises(ValueError, match="even"):
        chi2_quantile(0.95, 3)


def test_gate_probability_is_the_inverse_of_the_quantile() -> None:
    assert chi2_probability(5.991) == pytest.approx(0.95, abs=1e-4)
    assert chi2_probability(9.0) == pytest.approx(0.98889, abs=1e-5)  # Davison's 3 sigma
    for p in (0.5, 0.9, 0.99, 0.9999):
        assert chi2_probability(chi2_quantile(p)) == pytest.approx(p, rel=1e-12)
    assert chi2_quantile(1.0) == np.inf


def test_nis_matches_the_dense_inverse(rng: np.random.Generator) -> None:
    A = rng.normal(size=(50, 2, 2))
    S = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(2)
    nu = rng.normal(size=(50, 2)) * 3
    dense = np.einsum("ni,nij,nj->n", nu, np.linalg.inv(S), nu)
    np.testing.assert_allclose(nis(nu, S), dense, rtol=1e-10)
    assert nis(np.ones((1, 2)), np.zeros((1, 2, 2)))[0] == np.inf  # not positive definite


def test_gate_box_bounds_the_ellipse_tightly(rng: np.random.Generator) -> None:
    """Points on the ellipse boundary d^T S^-1 d = g reach the box's sides and never
    leave it."""
    S = np.array([[[30.0, 12.0], [12.0, 10.0]]])
    g = 5.991
    L = np.linalg.cholesky(S[0])
    angles = np.linspace(0, 2 * np.pi, 20001)
    boundary = (L @ np.stack([np.cos(angles), np.sin(angles)]) * np.sqrt(g)).T
    np.testing.assert_allclose(nis(boundary, np.repeat(S, len(boundary), 0)), g, rtol=1e-9)
    half = gate_half_extents(S, g)[0]
    np.testing.assert_allclose(np.abs(boundary).max(axis=0), half, rtol=1e-6)
    np.testing.assert_allclose(gate_box_sides(S, g)[0], 2 * half + 1)


def test_gate_fits_is_one_test_per_axis() -> None:
    g = 4.0  # half side = 2 sqrt(S_ii)
    S = np.array([np.diag([100.0, 1.0]), np.diag([1.0, 100.0]), np.diag([1.0, 1.0]),
                  np.diag([(59.5 / 2) ** 2, 1.0])])
    # sides: (41, 5), (5, 41), (5, 5), (60.5, 5)
    np.testing.assert_array_equal(gate_fits(S, g, 41.0), [True, True, True, False])
    np.testing.assert_array_equal(gate_fits(S, g, 40.9), [False, False, True, False])
