"""``monoslam bench accuracy`` on a short rendered set: the sequences it finds, the runs it
makes, the figures per sequence and overall, and the keep / reject verdict."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
from monoslam.tools.bench.accuracy import (
    QUICK,
    aggregate,
    bench_accuracy,
    find_datasets,
    format_table,
    load_compare,
    parse_int_ranges,
    render,
    rendered_suite,
    resolve_suite,
    run_summary,
    verdict,
)
from monoslam.tools.config import Config


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> list:
    cache = tmp_path_factory.mktemp("cache")
    return rendered_suite(("smooth",), ("clean", "realistic"), (1,), 40, (320, 240), cache)


def test_rendered_suite_runs_every_sequence_and_seed(suite: list) -> None:
    result = bench_accuracy(Config(), suite, (0, 1), keyframe_map=False)
    assert [p["sequence"] for p in result["sequences"]] == [
        "synth smooth clean s1", "synth smooth realistic s1"]
    assert len(result["runs"]) == 4
    assert {(r["sequence"], r["seed"]) for r in result["runs"]} == {
        (s.name, k) for s in suite for k in (0, 1)}
    for p in result["sequences"]:
        runs = [r for r in result["runs"] if r["sequence"] == p["sequence"]]
        ates = sorted(r["ate_percent_of_path"] for r in runs)
        assert p["failures"] == 0 and p["runs"] == 2
        assert p["worst_ate"] == ates[-1] and p["median_ate"] == pytest.approx(sum(ates) / 2)
        # 40 frames of a slow hand-held start from the multi-view start (the default):
        # worst 0.30 % (clean) and 1.03 % (realistic) measured, 2x that (the single-frame
        # start gives 12.3 % and 5.0 %)
        bound = 0.6 if "clean" in p["sequence"] else 2.1
        assert p["worst_ate"] < bound, p
        assert p["min_tracked"] >= 0.9 and p["reinitialisations"] == 0
    # the overall line: median over the sequences' medians, worst over all runs
    medians = sorted(p["median_ate"] for p in result["sequences"])
    assert result["overall"]["median_ate"] == pytest.approx(sum(medians) / 2)
    assert result["overall"]["worst_ate"] == max(p["worst_ate"] for p in result["sequences"])
    assert set(result["groups"]) == {"rendered"}
    json.loads(json.dumps(result))  # JSON-ready
    table = format_table(result)
    assert "synth smooth realistic s1" in table and "**overall**" in table
    # a bench run is exactly ``monoslam run FOLDER --seed K``
    again = run_summary(suite[0].path, Config(), 1, keyframe_map=False)
    first = next(r for r in result["runs"] if r["sequence"] == suite[0].name and r["seed"] == 1)
    assert again["ate_percent_of_path"] == first["ate_percent_of_path"]


def test_datasets_found_under_a_folder(suite: list, tmp_path: Path) -> None:
    for s in suite:
        render(s)
    (tmp_path / "empty").mkdir()
    found, notes = find_datasets([suite[0].path.parent, tmp_path])
    assert sorted(s.path for s in found) == sorted(s.path for s in suite)
    assert all(s.group == "data" for s in found)
    assert len(notes) == 1 and notes[0].startswith("empty: skipped")
    with pytest.raises(ValueError, match="no such folder"):
        find_datasets([tmp_path / "missing"])


def _result(cells: dict[str, list[float | None]]) -> dict:
    runs = [{"sequence": name, "group": "data", "seed": k, "tracked_fraction": 1.0,
             "reinitialisations": 0, "ms_per_frame_median": 1.0,
             "ate_percent_of_path": ate}
            for name, ates in cells.items() for k, ate in enumerate(ates)]
    per = [aggregate(name, "data", [r for r in runs if r["sequence"] == name])
           for name in cells]
    medians = sorted(p["median_ate"] if p["median_ate"] is not None else float("inf")
                     for p in per)
    return {"seeds": [0, 1, 2], "sequences": per,
            "overall": {"median_ate": medians[len(medians) // 2]}}


def test_verdict_keeps_only_a_better_median_without_a_worse_worst() -> None:
    old = _result({"a": [1.0, 2.0, 3.0], "b": [0.2, 0.3, 0.4], "c": [5.0, 6.0, 7.0]})
    better = _result({"a": [0.5, 1.0, 2.9], "b": [0.2, 0.25, 0.4], "c": [5.0, 6.0, 7.0]})
    assert verdict(better, old)[0]
    worse_worst = _result({"a": [0.5, 1.0, 2.9], "b": [0.1, 0.2, 0.41], "c": [4, 5, 6]})
    keep, lines = verdict(worse_worst, old)
    assert not keep and "worst got worse on b" in lines[-1]
    assert not verdict(old, old)[0]  # the median must fall
    failed = _result({"a": [0.5, 1.0, None], "b": [0.1, 0.2, 0.3], "c": [4, 5, 6]})
    assert failed["sequences"][0]["failures"] == 1
    assert not verdict(failed, old)[0]  # a failed run is infinitely bad


def test_ranges_and_the_quick_suite() -> None:
    assert parse_int_ranges("0-3,7,9-10") == (0, 1, 2, 3, 7, 9, 10)
    with pytest.raises(argparse.ArgumentTypeError):
        parse_int_ranges("a-b")
    given = argparse.Namespace(quick=True, seeds=(4,), motions=None, cameras=None,
                               render_seeds=None, frames=None, size=None)
    quick = resolve_suite(given)
    assert quick.seeds == (4,) and quick.motions == QUICK["motions"]
    full = resolve_suite(argparse.Namespace(**{**vars(given), "quick": False}))
    assert full.seeds == (4,) and full.render_seeds == (1, 2, 3, 4, 5)
    assert "car" in full.motions and full.frames == 150


def test_the_render_cache_key_follows_the_written_format(monkeypatch: pytest.MonkeyPatch) -> None:
    """A change to what the writer puts beside the images (camera.yaml's keys) must not
    hand back folders written before it."""
    from monoslam.tools.bench import accuracy
    from monoslam.tools.io import synth
    from monoslam.tools.io.synth import SynthOptions

    options = SynthOptions(frames=5, seed=1)
    key = accuracy.cache_key(options)
    assert key == accuracy.cache_key(options)
    monkeypatch.setattr(synth, "WRITTEN_FORMAT", synth.WRITTEN_FORMAT + 1)
    assert accuracy.cache_key(options) != key


def test_compare_reads_its_own_json_and_the_results_record(tmp_path: Path) -> None:
    """--compare takes this command's --json file or the results document's record of it
    (the same under ``result``); any other file is a one-line error before the run."""
    result = {"overall": {"median_ate": 0.5}, "sequences": []}
    plain, record, other = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    plain.write_text(json.dumps(result))
    record.write_text(json.dumps({"commands": ["monoslam bench accuracy"], "result": result}))
    other.write_text(json.dumps({"frames": 3}))
    assert load_compare(plain) == result and load_compare(record) == result
    for bad in (other, tmp_path / "missing.json"):
        with pytest.raises(ValueError, match="--compare"):
            load_compare(bad)
