"""The take-over bench's measures (tools/bench/service_takeover.py) against known
geometry: the distance to the owner's trajectory after the similarity to the truth, the
frame a stamp shows, the events read from a serve log."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from monoslam.filters.sim3 import Sim3
from monoslam.tools.bench.service_takeover import distance_to_owner, frame_index, log_events


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_distance_is_measured_in_the_truth_frame() -> None:
    rng = np.random.default_rng(4)
    truth = np.cumsum(rng.normal(0, 0.05, (40, 3)), axis=0)  # (N, 3) metres
    # the owner's frame: a similarity away from the truth's (scale 2, rotated, moved)
    to_owner = Sim3(2.0, _rotation(rng), np.array([1.0, -2.0, 0.5]))
    owner_p = (to_owner.s * (to_owner.R @ truth.T)).T + to_owner.t
    owner = [{"stamp_s": k / 30.0, "position_w": list(p)} for k, p in enumerate(owner_p)]
    offset_m = np.array([0.03, 0.0, 0.04])  # 5 cm off the truth at frame 39
    taker_p = to_owner.s * (to_owner.R @ (truth[39] + offset_m)) + to_owner.t
    first = {"stamp_s": 39 / 30.0 + 0.002, "position_w": list(taker_p)}
    dist_m, rms_m = distance_to_owner(owner, first, truth, 30.0)
    assert dist_m == pytest.approx(0.05, abs=1e-9)
    assert rms_m == pytest.approx(0.0, abs=1e-9)


def test_a_stamp_after_the_sequence_shows_its_last_frame() -> None:
    assert frame_index(0.0, 30.0, 90) == 0
    assert frame_index(1.0, 30.0, 90) == 30
    assert frame_index(50.0, 30.0, 90) == 89


def test_log_events_after_the_kill(tmp_path: Path) -> None:
    kill = datetime(2026, 1, 2, 3, 4, 5).timestamp()
    log = tmp_path / "serve.log"
    log.write_text(
        "2026-01-02 03:04:04,000 INFO x: instance bbbb: serving camera cam0\n"  # before
        "  a continuation line\n"
        "2026-01-02 03:04:05,250 INFO x: instance bbbb: serving camera cam0\n"
        "2026-01-02 03:04:05,300 INFO x: camera cam0: worker process 12\n")
    assert log_events(log, kill) == {"serving": 0.25, "worker": 0.3}
