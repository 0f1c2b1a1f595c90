"""The front-end bench's per-stage table by feature budget (made-up runs: every figure
is known, no timing)."""

from __future__ import annotations

from monoslam.tools.bench.frontend import STAGES, format_bench, stage_table


def _stats(base: float) -> dict[str, float]:
    out = {f"{s}_{q}_ms": base + i for i, s in enumerate(STAGES) for q in ("median", "p99")}
    return {**out, "features_in_state": 10.0, "features_measured": 5.0, "fps": 100.0}


def test_every_budget_row_gets_its_stage_medians() -> None:
    result = {"frames": 3, "size": "8x8", "default": _stats(0.0),
              "budgets": {"25": _stats(1.0), "100": _stats(10.0)},
              "bound": {"features": 120, **_stats(20.0)}}
    text = format_bench(result)
    assert "| feature budget | predict | search | update | map | output | total | cpu |" in text
    assert "| 25 | 1.00 | 2.00 | 3.00 | 4.00 | 5.00 | 6.00 | 7.00 |" in text
    assert "| 120 (bound) | 20.00 | 21.00 | 22.00 | 23.00 | 24.00 | 25.00 | 26.00 |" in text


def test_stages_missing_from_a_row_are_left_out() -> None:
    old = {k: v for k, v in _stats(1.0).items() if not k.startswith("cpu")}
    lines = stage_table([("25", old), ("100", _stats(2.0))])
    assert lines[3] == "| feature budget | predict | search | update | map | output | total |"
    assert lines[-1] == "| 100 | 2.00 | 3.00 | 4.00 | 5.00 | 6.00 | 7.00 |"
    assert stage_table([]) == []
