"""Regression pins on the three real sequences of ``../shared/data`` (``make test-real``).

Each figure is pinned to what the front end measured at the commit that set it (the
figures of the README's real-sequence table, re-pinned after the depth prior from
determined inverse-depth features; defaults, keyframe map on), within 5 % of its value either
way (the runs are deterministic: a change means the tracker changed). When the tracker
is changed on purpose, re-measure with::

    monoslam run ../shared/data/tum_fr3_teddy --json
    monoslam run ../shared/data/kitti06_clip --json
    monoslam run ../shared/data/handheld_desk --json

and re-pin here (and in the README's real-sequence table).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from monoslam.tools.config import load_config
from monoslam.tools.io.datasets import open_dataset
from monoslam.tools.offline import run_frontend, summarise

from tests.real.conftest import ROOT

TOLERANCE = 0.05  # relative, either way

# sequence folder, config file (repository-relative) or None, pinned summary figures
PINS: dict[str, tuple[str | None, dict[str, float]]] = {
    "tum_fr3_teddy": (None, {"tracked_fraction": 0.985, "ate_percent_of_path": 0.6161,
                             "reinitialisations": 0}),
    # KITTI with the defaults (README: seed-dependent)
    "kitti06_clip": (None, {"tracked_fraction": 0.9804, "ate_percent_of_path": 0.2304,
                            "reinitialisations": 0}),
    "handheld_desk": (None, {"tracked_fraction": 0.9916, "reinitialisations": 0}),
}


def _summary(data_root: Path, name: str, config_file: str | None) -> dict[str, Any]:
    folder = data_root / name
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    config = load_config(ROOT / config_file if config_file else None)
    dataset = open_dataset(folder)
    run = run_frontend(dataset, config.frontend, progress=False)
    return summarise(run, dataset.groundtruth)


@pytest.mark.parametrize("name", sorted(PINS))
def test_real_sequence_matches_its_pinned_figures(data_root: Path, name: str) -> None:
    config_file, pins = PINS[name]
    summary = _summary(data_root, name, config_file)
    for key, pinned in pins.items():
        measured = summary[key]
        assert measured is not None, (name, key)
        if key == "reinitialisations":
            assert measured == pinned, (name, key, measured)
        else:
            assert measured == pytest.approx(pinned, rel=TOLERANCE), (name, key, measured)
