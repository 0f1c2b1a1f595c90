"""Camera NEES of the whole front end on a rendered target run (tools/bench_consistency):
the default noise models are pessimistic; weighing a low measurement-noise level and the
vehicle model by the images (motion_models) brings the NEES near its chi2 bounds."""

from __future__ import annotations

import dataclasses

from monoslam.filters.config import FrontendConfig
from monoslam.filters.motion import MotionConfig
from monoslam.tools.bench_consistency import camera_nees


def test_adaptive_noise_brings_the_nees_near_its_bounds() -> None:
    """100 rendered 320x240 frames: defaults measured 0.07, adaptive 4.61 (bounds of the
    mean [5.28, 6.72]; 4.15 over 200 frames against [5.51, 6.49])."""
    default = camera_nees(FrontendConfig(), frames=100)
    assert default["nees_mean"] < 0.5
    adaptive = camera_nees(dataclasses.replace(
        FrontendConfig(), motion=MotionConfig(multiple_model=True, adaptive_pixel_noise=True)),
        frames=100)
    assert 2.5 <= adaptive["nees_mean"] <= 9.0
