"""The feature budget (``frontend.map.target_measured``) against rendered ground truth.

Issue 25 item 6: more features per frame must not make the EKF worse. On a rendered
sequence each match can be scored against the true image of its feature
(``bench.consistency.true_match_errors_by_feature``), so the two ways extra features could
hurt are told apart: worse matches (weaker corners, drifting patches), or a filter that
does not gain from good ones. Seeded and deterministic (render seed 2, front-end seed 0,
60 frames at 320x240).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from monoslam.filters.config import FrontendConfig
from monoslam.service.trajectory import Trajectory
from monoslam.tools.bench.consistency import true_match_errors_by_feature
from monoslam.tools.io.evaluation import evaluate
from monoslam.tools.io.synth import SynthOptions
from monoslam.tools.offline import run_frontend
from renders import rendered

OPTIONS = SynthOptions(width=320, height=240, frames=60, seed=2)


def _run(budget: int) -> tuple[float, float]:
    """(ATE m after Sim(3), median true match error px) of the EKF at ``budget``."""
    seq = rendered(OPTIONS)
    base = FrontendConfig()
    config = dataclasses.replace(base, map=dataclasses.replace(base.map,
                                                               target_measured=budget))
    run = run_frontend(seq.data, config, seed=0, progress=False)
    started = [e for e in run.estimates if e.n_features_in_state > 0]
    traj = Trajectory.from_poses(np.array([e.timestamp for e in started]),
                                 np.stack([e.T_w_c for e in started]))
    ate = evaluate(seq.sequence.groundtruth, traj, align="sim3").ate_rmse_m
    errors = true_match_errors_by_feature(seq.sequence, run.estimates)
    return ate, float(np.median(np.concatenate(list(errors.values()))))


@pytest.fixture(scope="module")
def budgets() -> dict[int, tuple[float, float]]:
    return {b: _run(b) for b in (25, 40)}


def test_the_extra_features_match_as_well_as_the_first(
        budgets: dict[int, tuple[float, float]]) -> None:
    """The weaker corners a 40-feature budget adds are matched as accurately as those of
    25: median true match error measured 0.039 px (25) and 0.040 px (40); the band is
    1.5x."""
    assert budgets[40][1] <= 1.5 * budgets[25][1]
    assert budgets[40][1] < 0.2  # far below the 1 px the filter assumes


def test_forty_features_are_no_worse_than_twenty_five(
        budgets: dict[int, tuple[float, float]]) -> None:
    """ATE measured 3.78 mm (25) and 3.55 mm (40). A single render and seed, so the band
    is 10 %; the real sequences need seeds 0-9 (seed-to-seed spread about 2x)."""
    assert budgets[40][0] <= 1.1 * budgets[25][0]
    assert budgets[40][0] < 0.01
