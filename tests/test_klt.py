"""KLT tracking with forward-backward check (monoslam.filters.klt)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from monoslam.filters.configuration import ConfigError, section_from_mapping
from monoslam.filters.detection import DetectionConfig, detect_corners
from monoslam.filters.klt import KltConfig, klt_track
from monoslam.filters.patches import extract_patch
from monoslam.filters.search import SearchConfig, active_search
from skimage import data

ORIGIN = 100  # crop origin in the source photograph
H, W = 240, 320


@pytest.fixture(scope="module")
def source() -> np.ndarray:
    """A 512x512 grey photograph (scikit-image's astronaut)."""
    return np.asarray(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY))


def view(src: np.ndarray, shift: tuple[int, int]) -> np.ndarray:
    """The 320x240 crop whose content is moved by ``shift`` (du, dv) px relative to
    ``view(src, (0, 0))``: view(s)(u, v) = view(0)(u - du, v - dv)."""
    du, dv = shift
    return np.ascontiguousarray(src[ORIGIN - dv:ORIGIN - dv + H, ORIGIN - du:ORIGIN - du + W])


def corners(img: np.ndarray, n: int = 40) -> np.ndarray:
    cfg = DetectionConfig(region_mode="grid", border_px=45, min_distance_px=0.0)
    uv = detect_corners(img, n, np.zeros((0, 2)), cfg, np.random.default_rng(0))
    assert uv.shape[0] >= 20
    return uv


@pytest.mark.parametrize("shift", [(18, -11), (-25, 14), (10, 30)])
def test_klt_recovers_a_large_shift_that_the_gate_misses(source, shift) -> None:
    prev, cur = view(source, (0, 0)), view(source, shift)
    uv0 = corners(prev)
    truth = uv0 + np.array(shift, dtype=float)
    uv, ok = klt_track(prev, cur, uv0)
    assert ok.mean() >= 0.9
    assert np.linalg.norm(uv[ok] - truth[ok], axis=1).max() < 0.1
    # active search around the constant-position prediction (sigma 2 px) cannot see it
    tmpl = [extract_patch(prev, p, 13) for p in uv0]
    S = np.tile(np.eye(2) * 4.0, (len(uv0), 1, 1))
    res = active_search(cur, uv0, S, tmpl, SearchConfig())
    correct = res.found & (np.linalg.norm(res.uv_px - truth, axis=1) < 1.0)
    assert not correct.any()


def test_an_initial_guess_extends_the_capture_range(source) -> None:
    shift = (40, 28)
    prev, cur = view(source, (0, 0)), view(source, shift)
    uv0 = corners(prev)
    truth = uv0 + np.array(shift, dtype=float)
    cfg = KltConfig(max_level=1)  # capture range of a few window sizes only
    uv_a, ok_a = klt_track(prev, cur, uv0, None, cfg)
    right_a = ok_a & (np.linalg.norm(np.nan_to_num(uv_a) - truth, axis=1) < 0.5)
    guess = truth + np.random.default_rng(1).uniform(-3, 3, truth.shape)
    uv_b, ok_b = klt_track(prev, cur, uv0, guess, cfg)
    right_b = ok_b & (np.linalg.norm(np.nan_to_num(uv_b) - truth, axis=1) < 0.1)
    assert right_a.mean() < 0.5
    assert right_b.mean() >= 0.9


def test_forward_backward_check_rejects_occluded_tracks(source) -> None:
    shift = (12, 7)
    prev, cur = view(source, (0, 0)), view(source, shift).copy()
    uv0 = corners(prev, 60)
    truth = uv0 + np.array(shift, dtype=float)
    # occlude the left half of the current frame with another texture
    other = np.asarray(cv2.resize(data.camera(), (W, H)))
    cur[:, : W // 2] = other[:, : W // 2]
    uv, ok = klt_track(prev, cur, uv0)
    occluded = truth[:, 0] < W // 2 - 15
    visible = truth[:, 0] > W // 2 + 15
    assert occluded.sum() >= 5 and visible.sum() >= 5
    assert ok[visible].mean() >= 0.85
    assert ok[occluded].mean() <= 0.2
    # whatever survives the check is right
    assert np.linalg.norm(uv[ok] - truth[ok], axis=1).max() < 0.5
    # without the check (huge tolerance), wrong tracks are accepted
    loose = KltConfig(fb_max_error_px=1e6)
    uv_l, ok_l = klt_track(prev, cur, uv0, None, loose)
    wrong = ok_l & (np.linalg.norm(np.nan_to_num(uv_l) - truth, axis=1) > 2.0)
    assert wrong.sum() > 0


def test_tracks_leaving_the_image_and_nan_rows_are_not_ok(source) -> None:
    shift = (20, 0)
    prev, cur = view(source, (0, 0)), view(source, shift)
    uv0 = np.array([[W - 8.0, 120.0], [np.nan, 50.0], [160.0, 120.0]])
    guess = np.array([[W + 12.0, 120.0], [0.0, 0.0], [np.nan, np.nan]])
    uv, ok = klt_track(prev, cur, uv0, guess)
    assert not ok[0] and not ok[1]
    assert np.isnan(uv[0]).all() and np.isnan(uv[1]).all()
    assert ok[2] and np.linalg.norm(uv[2] - (180.0, 120.0)) < 0.2
    empty_uv, empty_ok = klt_track(prev, cur, np.zeros((0, 2)))
    assert empty_uv.shape == (0, 2) and empty_ok.shape == (0,)
    nan_uv, nan_ok = klt_track(prev, cur, np.full((3, 2), np.nan))
    assert not nan_ok.any() and np.isnan(nan_uv).all()


def test_klt_config_validation() -> None:
    with pytest.raises(ConfigError, match=r"klt\.window_px"):
        section_from_mapping(KltConfig, {"window_px": 20}, prefix="klt")
    assert section_from_mapping(KltConfig, {"max_level": 4}).max_level == 4
