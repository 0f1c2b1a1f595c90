"""The in-place covariance downdate (``downdate``) against ``P - B @ B.T``, the numpy
form it replaces, on random symmetric P inside larger storage (as ``FilterState`` keeps
it) and random factors B."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters import downdate
from monoslam.filters.downdate import downdate_in_place
from threadpoolctl import threadpool_limits


@pytest.fixture(autouse=True)
def _one_blas_thread():
    with threadpool_limits(1):
        yield


def _storage(rng: np.random.Generator, n: int, capacity: int) -> np.ndarray:
    A = rng.normal(size=(n, n + 5))
    storage = np.zeros((capacity, capacity))
    storage[:n, :n] = A @ A.T  # exactly symmetric (syrk)
    storage[n:, :] = 7.0  # beyond the state: must stay untouched
    storage[:, n:] = 7.0
    return storage


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(("n", "k"), [(1, 1), (13, 2), (70, 24), (200, 120), (301, 300)])
def test_the_downdate_equals_the_numpy_form(seed: int, n: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    storage = _storage(rng, n, n + 17)
    B = rng.normal(size=(n, k)) * 0.1
    ref = storage[:n, :n] - B @ B.T
    outside = storage.copy()
    assert downdate_in_place(storage, n, B)
    P = storage[:n, :n]
    assert np.allclose(P, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    assert np.array_equal(P, P.T)
    outside[:n, :n] = P
    assert np.array_equal(storage, outside)  # nothing beyond n x n written


def test_an_empty_factor_changes_nothing_and_bad_shapes_are_refused() -> None:
    rng = np.random.default_rng(0)
    storage = _storage(rng, 10, 12)
    before = storage.copy()
    assert downdate_in_place(storage, 10, np.zeros((10, 0)))
    assert np.array_equal(storage, before)
    with pytest.raises(ValueError):
        downdate_in_place(storage, 10, np.zeros((9, 2)))


def test_without_blas_the_caller_runs_the_numpy_form(monkeypatch) -> None:
    monkeypatch.setattr(downdate, "_DSYRK", None)
    rng = np.random.default_rng(1)
    storage = _storage(rng, 10, 12)
    before = storage.copy()
    assert not downdate_in_place(storage, 10, rng.normal(size=(10, 3)))
    assert np.array_equal(storage, before)
    # and a non-contiguous storage is left to the caller too
    monkeypatch.undo()
    assert not downdate_in_place(np.asfortranarray(storage), 10, rng.normal(size=(10, 3)))


@pytest.mark.parametrize("blas", [True, False])
def test_the_state_update_downdates_either_way(monkeypatch, blas: bool) -> None:
    from monoslam.filters.state import CAMERA_DIM, FeatureKind, FilterState

    if not blas:
        monkeypatch.setattr(downdate, "_DSYRK", None)
    rng = np.random.default_rng(3)
    state = FilterState(np.r_[np.zeros(3), 1.0, np.zeros(9)], np.eye(CAMERA_DIM) * 1e-2,
                        capacity=40)
    for _ in range(4):
        state.add_feature(FeatureKind.INVERSE_DEPTH, rng.normal(size=6),
                          rng.normal(size=(6, CAMERA_DIM)) * 0.1, np.eye(6), np.eye(6) * 1e-2)
    B = rng.normal(size=(state.n, 5)) * 1e-3
    ref = np.asarray(state.P) - B @ B.T
    state.apply_update(np.zeros(state.n), downdate=B)
    assert np.allclose(state.P, ref, rtol=1e-9, atol=1e-15)
    assert np.array_equal(state.P, state.P.T)
