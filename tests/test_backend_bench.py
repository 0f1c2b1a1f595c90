"""``monoslam bench backend`` on a small synthetic problem."""

from __future__ import annotations

import json

import pytest
from monoslam.tools.cli import main


def test_bench_backend_reports_update_times(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "backend", "--keyframes", "12", "--points", "60", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)["graph"]
    assert result["keyframes"] == 12 and result["landmarks"] > 20
    u = result["isam2_update_ms"]
    assert 0 < u["median"] <= u["p99"] <= u["max"]
    assert sum(1 for _ in result["isam2_update_ms_by_size"]) >= 3
    assert result["batch_lm_ms"] > 0 and result["batch_iterations"] >= 1


def test_bench_backend_rejects_tiny_problems(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "backend", "--keyframes", "2"]) == 1
    assert "--keyframes" in capsys.readouterr().err
