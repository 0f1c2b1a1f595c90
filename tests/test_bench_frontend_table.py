"""The front-end bench's cost-versus-state-size table and its markdown (no timing: the
runs are made up, so that every figure is known)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from monoslam.tools.bench.frontend import cost_by_state_size, format_bench
from monoslam.tools.offline import OfflineRun


def _run(in_state: list[int], measured: list[int], ms: list[float]) -> OfflineRun:
    est = [SimpleNamespace(n_features_in_state=f, n_measured=m, timing_ms={"total": t})
           for f, m, t in zip(in_state, measured, ms)]
    return OfflineRun(estimates=est, ms_per_frame=np.asarray(ms, float))  # type: ignore[arg-type]


def test_frames_are_binned_by_features_in_state() -> None:
    # 5 frames each: the first (len // 5 = 1) is warm-up and dropped
    a = _run([0, 0, 5, 25, 27], [0, 0, 3, 10, 12], [99.0, 1.0, 2.0, 4.0, 6.0])
    b = _run([40, 21, 22, 45, 59], [9, 11, 11, 20, 30], [99.0, 5.0, 3.0, 8.0, 10.0])
    rows = cost_by_state_size([a, b], bin_features=20)
    assert [(r["features_low"], r["features_high"]) for r in rows] == [
        (0, 19), (20, 39), (40, 59)]
    assert [r["frames"] for r in rows] == [1, 4, 2]  # frames without a map left out
    assert rows[0]["total_median_ms"] == 2.0 and rows[0]["features_measured"] == 3.0
    assert rows[1]["total_median_ms"] == pytest.approx(4.5)
    assert rows[1]["features_in_state"] == pytest.approx((25 + 27 + 21 + 22) / 4)
    assert rows[1]["fps"] == pytest.approx(1e3 / np.mean([4.0, 6.0, 5.0, 3.0]))
    assert rows[2]["total_p99_ms"] == pytest.approx(np.percentile([8.0, 10.0], 99))
    with pytest.raises(ValueError):
        cost_by_state_size([a], bin_features=0)


def _stats(ms: float) -> dict[str, float]:
    out = {f"{s}_{q}_ms": ms for s in ("predict", "search", "update", "map", "output",
                                        "total") for q in ("median", "p99")}
    return {**out, "features_in_state": 10.0, "features_measured": 5.0, "fps": 100.0}


def test_markdown_has_the_bound_row_and_the_table_and_reads_older_results() -> None:
    old = {"frames": 3, "size": "8x8", "default": _stats(1.0), "budgets": {"25": _stats(2.0)}}
    text = format_bench(old)
    assert "| 25 | 10.0 | 5.0 | 2.00 | 2.00 | 100.0 |" in text
    assert "bound" not in text and "state size" not in text
    new = {**old, "bound": {"features": 120, **_stats(3.0)},
           "state_size": cost_by_state_size([_run([0, 30, 30], [0, 4, 6], [9.0, 1.5, 2.5])])}
    text = format_bench(new)
    assert "| 120 (bound) | 10.0 | 5.0 | 3.00 | 3.00 | 100.0 |" in text
    assert "| 20-39 | 2 | 30.0 | 5.0 | 2.00 |" in text


def test_cpu_times_print_when_every_row_has_them() -> None:
    def with_cpu(ms: float) -> dict[str, float]:
        return {**_stats(ms), "cpu_median_ms": ms / 2, "cpu_p99_ms": ms}

    result = {"frames": 3, "size": "8x8", "default": with_cpu(1.0),
              "budgets": {"25": with_cpu(2.0)}, "bound": {"features": 120, **with_cpu(4.0)}}
    text = format_bench(result)
    assert "| cpu | 0.50 | 1.00 |" in text
    assert "| 25 | 1.00 | 2.00 |" in text and "| 120 (bound) | 2.00 | 4.00 |" in text
    old = {**result, "budgets": {"25": _stats(2.0)}}  # a row saved before cpu existed
    assert "cpu median ms" not in format_bench(old)


def test_the_readme_form_keeps_the_stages_and_budgets_and_leaves_the_detail() -> None:
    from monoslam.tools.bench.report import ENTRIES

    def with_cpu(ms: float) -> dict[str, float]:
        return {**_stats(ms), "cpu_median_ms": ms, "cpu_p99_ms": ms}

    result = {"frames": 3, "size": "8x8", "default": with_cpu(1.0),
              "budgets": {"25": with_cpu(2.0)}, "bound": {"features": 120, **with_cpu(4.0)},
              "state_size": cost_by_state_size([_run([0, 30, 30], [0, 4, 6], [9.0, 1.5, 2.5])])}
    entry = next(e for e in ENTRIES if e.name == "frontend")
    assert entry.headline and entry.headline_render is not None
    brief, full = entry.headline_render(result), entry.render(result)
    assert full.startswith(brief)
    assert "| predict | 1.00 | 1.00 |" in brief and "| 120 (bound) |" in brief
    for detail in ("cpu median ms", "per stage by feature budget", "state size"):
        assert detail in full and detail not in brief
