"""Outlier rejection must matter: on scenes with moving objects, whose corners are outliers
for a static-world filter, 1-point RANSAC beats a plain gated update by a wide margin in ATE.

Scene: ``monoslam synth --movers 2`` (two floating boxes sliding sideways in the first
view), 640x480, 120 frames. Sim(3) ATE, % of the path, seed 2 / seed 5:

    ransac   1.38 / 0.77       gate    13.51 / 11.79       jcbb    13.51 / 11.96

The margin below (RANSAC at most half of the gate) is below the smaller ratio (9.8x, seed
2); the test fails when rejection is switched off (``ransac`` replaced by ``gate``).

JCBB rejects too little here with the default noise models (its ATE is the gate's): they
are pessimistic by a factor of 3-100 in NEES (README, consistency), so most
sets of matches are jointly compatible. That test is an expected failure until the noise
models are consistent (issue 11); when it starts passing, strict xfail makes it fail, so
that the marker is removed.

Only the public API is used: the configuration loader, ``run_frontend`` and
``summarise``.
"""

from __future__ import annotations

from typing import Any

import pytest
from monoslam.tools.config import config_from_mapping
from monoslam.tools.io.synth import SynthOptions
from monoslam.tools.offline import run_frontend, summarise

from tests.renders import rendered

SEEDS = (2, 5)
MARGIN = 0.5  # RANSAC's ATE at most this fraction of the others'
CONFIGS: dict[str, dict[str, Any]] = {
    "ransac": {"outlier_rejection": "ransac"},
    "jcbb": {"outlier_rejection": "jcbb"},
    "gate": {"outlier_rejection": "gate"},
}


@pytest.fixture(scope="module")
def ate_percent() -> Any:
    """ate_percent(seed, config name) -> ATE % of path, each scene rendered once."""
    scenes: dict[int, Any] = {}
    results: dict[tuple[int, str], float] = {}

    def ate(seed: int, name: str) -> float:
        if (seed, name) not in results:
            if seed not in scenes:
                scenes[seed] = rendered(SynthOptions(
                    width=640, height=480, frames=120, seed=seed, movers=2)).data
            data = scenes[seed]
            config = config_from_mapping({"frontend": CONFIGS[name]}).frontend
            summary = summarise(run_frontend(data, config, progress=False), data.groundtruth)
            assert summary["tracked_fraction"] > 0.9, (seed, name, summary)
            results[seed, name] = float(summary["ate_percent_of_path"])
        return results[seed, name]

    return ate


@pytest.mark.parametrize("seed", SEEDS)
def test_ransac_beats_no_rejection_on_moving_objects(ate_percent: Any, seed: int) -> None:
    ransac, gate = ate_percent(seed, "ransac"), ate_percent(seed, "gate")
    assert ransac <= MARGIN * gate, (ransac, gate)


@pytest.mark.xfail(strict=True, reason="JCBB rejects too little with the default "
                                       "(pessimistic) noise models")
def test_jcbb_beats_the_plain_gate_on_moving_objects(ate_percent: Any) -> None:
    seed = SEEDS[0]
    jcbb, gate = ate_percent(seed, "jcbb"), ate_percent(seed, "gate")
    assert jcbb <= MARGIN * gate, (jcbb, gate)
