"""Outlier rejection strategies behind one interface, and the iterated-update combination."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from monoslam.filters.config import FrontendConfig
from monoslam.filters.frame import FrameFeatures, empty_search
from monoslam.filters.iterated import IteratedConfig
from monoslam.filters.measurement import innovation_covariances, predict_measurements
from monoslam.filters.rejection import make_rejection, reject_and_update
from threadpoolctl import threadpool_limits

from tests.test_ransac import CAMERA, SIGMA_PX, make_scene


def _frame(scene) -> FrameFeatures:  # type: ignore[no-untyped-def]
    pred = predict_measurements(scene.state, CAMERA)
    S = innovation_covariances(scene.state, pred, SIGMA_PX)
    n = len(pred)
    search = empty_search(n)
    search.found[:] = True
    search.searched[:] = True
    search.uv_px[:] = scene.z_px
    return FrameFeatures(0, 0, pred, S, np.ones(n, bool), search, np.zeros(n, bool))


def _run(kind: str, seed: int, iterations: int = 1) -> tuple[np.ndarray, np.ndarray, float]:
    scene = make_scene(np.random.default_rng(seed), n_features=30, outlier_fraction=0.3)
    config = dataclasses.replace(FrontendConfig(), outlier_rejection=kind,
                                 iterated=IteratedConfig(iterations=iterations))
    frame = _frame(scene)
    with threadpool_limits(1):
        reject_and_update(frame, scene.state, CAMERA, make_rejection(config),
                          np.random.default_rng(0))
    error_m = float(np.linalg.norm(scene.state.x_v[0:3] - scene.x_true[0:3]))
    return frame.accepted, scene.outlier, error_m


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_ransac_and_jcbb_reject_outliers_the_gate_does_not(seed: int) -> None:
    errors = {}
    for kind in ("ransac", "jcbb", "gate"):
        accepted, outlier, errors[kind] = _run(kind, seed)
        if kind == "gate":
            assert accepted.all()
        else:
            assert not (accepted & outlier).any()
            assert accepted[~outlier].mean() >= 0.8  # measured 0.86-1.0
    assert max(errors["ransac"], errors["jcbb"]) < 0.5 * errors["gate"]


def test_the_iterated_update_applies_to_every_strategy() -> None:
    """jcbb and gate iterate their one update, 1-point RANSAC both partial updates (the
    hypotheses, hence the inliers, are the same)."""
    for kind in ("jcbb", "gate", "ransac"):
        acc1, _, e1 = _run(kind, 4, iterations=1)
        acc2, _, e2 = _run(kind, 4, iterations=3)
        np.testing.assert_array_equal(acc1, acc2)
        assert e1 != e2  # a different (re-linearised) update was made


