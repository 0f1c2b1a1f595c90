"""``monoslam compare`` end to end on a 300-frame ``synth --motion smooth`` sequence
(rendered at 320x240 without supersampling so that the test stays fast)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from monoslam.tools.cli import main
from monoslam.tools.io.synth import SynthOptions, generate, write_sequence


@pytest.fixture(scope="module")
def smooth_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("smooth")
    seq = generate(SynthOptions(width=320, height=240, frames=300, motion="smooth",
                                supersample=1, seed=0))
    write_sequence(seq, out, progress=False)
    return out


def test_batch_ba_beats_the_ekf_alone(smooth_sequence: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "compare.png"
    assert main(["compare", str(smooth_sequence), "--json", "--plot", str(png)]) == 0
    result = json.loads(capsys.readouterr().out)
    for method in ("ekf", "isam2", "batch"):
        assert result[method]["ate_rmse_m"] is not None
        assert result[method]["ms_per_frame"] > 0
    assert result["batch"]["keyframes"] >= 20 and result["batch"]["error"] is None
    assert result["batch"]["ate_rmse_m"] < result["ekf"]["ate_rmse_m"]
    assert result["batch"]["ate_kf_rmse_m"] < result["ekf"]["ate_kf_rmse_m"]
    # the incremental smoother is close to the batch one
    assert result["isam2"]["ate_rmse_m"] < 1.5 * result["batch"]["ate_rmse_m"]
    assert png.is_file() and png.stat().st_size > 10_000


def test_compare_reports_a_missing_dataset(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", str(tmp_path / "nothing")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("monoslam compare: error:")
