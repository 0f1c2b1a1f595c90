"""``monoslam bench report``: the results document is rendered from saved JSON only.

- a record measured by running a real ``monoslam`` command keeps the command, commit and
  the command's own JSON, and renders into a table that shows its figures;
- rendering is a pure function of the records: regenerating without ``--run`` changes
  nothing, and the README outside its results block is left as it was;
- bad input (an unknown entry, a README without the markers) is an error naming it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
from monoslam.tools.bench import report
from monoslam.tools.io.synth import SynthOptions, generate, write_sequence


def _summary(ate: float) -> dict:
    return {"frames": 40, "ate_percent_of_path": ate, "ate_rmse_m": 0.01,
            "tracked_fraction": 0.975, "reinitialisations": 0, "features_in_state_mean": 31.5,
            "ms_per_frame_median": 6.25, "ms_per_frame_p99": 11.0}


def _record(result: object) -> dict:
    return {"commands": ["monoslam run DATA/seq --seed 0 --json"], "commit": "abc1234",
            "date": "2026-12-25 01:00 UTC", "load_average": [1.0, 1.0, 1.0], "cores": 2,
            "result": result}


def test_rendering_shows_the_saved_figures_and_is_repeatable(tmp_path: Path) -> None:
    records = {"sequences": _record([{"dataset": "seq_a", "summary": _summary(0.4321)},
                                     {"dataset": "seq_b", "summary": _summary(1.2345)}])}
    doc = report.render_document(records)
    assert "| seq_a | 40 | 0.43 |" in doc and "| seq_b | 40 | 1.23 |" in doc
    assert "abc1234" in doc and "monoslam run DATA/seq --seed 0 --json" in doc
    assert "## Not measured yet" in doc  # the other entries have no record
    assert report.render_document(records) == doc

    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{report.BEGIN}\nold figures\n{report.END}\noutro\n")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "sequences.json").write_text(json.dumps(records["sequences"]))
    args = argparse.Namespace(run=False, only=None, data=str(tmp_path / "nodata"),
                              results=str(tmp_path / "results"),
                              out=str(tmp_path / "RESULTS.md"), readme=str(readme))
    assert report.run(args) == 0
    first = (readme.read_text(), (tmp_path / "RESULTS.md").read_text())
    assert first[0].startswith("intro\n") and first[0].endswith("outro\n")
    assert "old figures" not in first[0] and "| seq_a | 40 | 0.43 |" in first[0]
    assert report.run(args) == 0
    assert (readme.read_text(), (tmp_path / "RESULTS.md").read_text()) == first


def test_measure_records_a_real_command(tmp_path: Path) -> None:
    """``info --json`` on a rendered folder: cheap, and a real subprocess round trip."""
    data = tmp_path / "data"
    write_sequence(generate(SynthOptions(width=160, height=120, frames=12, seed=3)),
                   data / "tiny", progress=False)
    entry = report.Entry("tiny", "tiny", (("info", report.DATA_PLACEHOLDER, "--json"),),
                         render=lambda r: str(r), per_dataset=True)
    record = report.measure(entry, data)
    assert record["commands"] == ["monoslam info DATA/tiny --json"]
    assert record["result"][0]["dataset"] == "tiny"
    assert record["result"][0]["summary"]["frames_decoded"] == 12
    assert str(tmp_path) not in json.dumps(record)  # no machine paths in saved results


def test_bad_input_is_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--only"):
        report.run(argparse.Namespace(run=True, only="nonsense", data=str(tmp_path),
                                      results=str(tmp_path), out=str(tmp_path / "R.md"),
                                      readme=""))
    with pytest.raises(ValueError, match="results:begin"):
        report.replace_block("no markers here", "x")
    with pytest.raises(RuntimeError, match="failed"):
        report.run_command(["info", str(tmp_path / "missing"), "--json"])


def test_a_plot_is_kept_beside_the_json_and_linked(tmp_path: Path) -> None:
    data = tmp_path / "data"
    write_sequence(generate(SynthOptions(width=160, height=120, frames=20, seed=3)),
                   data / "tiny", progress=False)
    entry = report.Entry("tinyplot", "tiny", (("compare", report.DATA_PLACEHOLDER, "--json",
                                               "--methods", "ekf", "--plot",
                                               report.PLOT_PLACEHOLDER),),
                         render=lambda r: "table", per_dataset=True)
    results = tmp_path / "results"
    results.mkdir()
    record = report.measure(entry, data, results)
    assert record["plots"] == ["tinyplot_tiny.png"]
    assert (results / "tinyplot_tiny.png").stat().st_size > 1000
    assert record["commands"] == [
        "monoslam compare DATA/tiny --json --methods ekf --plot tinyplot_tiny.png"]
    assert "![tinyplot_tiny.png](results/tinyplot_tiny.png)" in report.render_entry(entry,
                                                                                    record)
