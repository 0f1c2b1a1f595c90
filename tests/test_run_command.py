"""``monoslam run``: output paths are checked before the run, and a missing loop
correction does not lose the run's results."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from monoslam.tools.cli import main
from monoslam.tools.io.synth import write_sequence

from tests.mapworld import smooth_sequence


@pytest.fixture(scope="module")
def short_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("short")
    write_sequence(smooth_sequence(30, width=160, height=120), out, progress=False)
    return out


@pytest.mark.parametrize("flag", ["--save-map", "--out", "--out-corrected", "--video",
                                  "--timings", "--out-bag"])
def test_a_missing_output_directory_fails_before_the_run(
        short_sequence: Path, tmp_path: Path, flag: str,
        capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nonexistent" / "x.out"
    args = ["run", str(short_sequence), "--max-frames", "5", flag, str(missing)]
    if flag == "--save-map":
        args.append("--keyframe-map")
    assert main(args) == 1
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert err[-1] == (f"monoslam run: error: {flag} {missing}: directory "
                       f"{missing.parent} does not exist")
    assert "frames" not in captured.out  # nothing was run


def test_out_corrected_without_a_loop_warns_and_keeps_the_results(
        short_sequence: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, corrected = tmp_path / "traj.txt", tmp_path / "corrected.txt"
    assert main(["run", str(short_sequence), "--keyframe-map", "--json", "--out", str(out),
                 "--out-corrected", str(corrected)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 30 and summary["loops_closed"] == 0
    assert out.is_file() and not corrected.exists()


def test_timings_has_a_row_per_frame_and_agrees_with_the_summary(
        short_sequence: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    timings = tmp_path / "timings.csv"
    assert main(["run", str(short_sequence), "--max-frames", "12", "--json",
                 "--timings", str(timings)]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert f"wrote {timings}" in captured.err
    lines = timings.read_text().splitlines()
    assert lines[0] == "frame,ms,features_in_state,features_measured,cpu_ms"
    rows = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    assert rows.shape == (12, 5)
    assert rows[:, 0].tolist() == list(range(12))
    assert np.all(rows[:, 1] > 0)
    assert np.median(rows[:, 1]) == pytest.approx(summary["ms_per_frame_median"], abs=1e-3)
    assert rows[:, 2].mean() == pytest.approx(summary["features_in_state_mean"])
    assert rows[:, 3].mean() == pytest.approx(summary["features_measured_mean"])
    assert np.all(rows[:, 3] <= rows[:, 2])
    # the thread's CPU time: positive, and never much above the wall time it was spent in
    assert np.all(rows[:, 4] > 0) and np.all(rows[:, 4] <= rows[:, 1] + 1.0)
