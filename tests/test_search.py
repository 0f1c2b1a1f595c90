"""Active search: sub-pixel accuracy, gating, skipping, ambiguity (monoslam.filters.search).

The images are an analytic texture (a sum of Gaussian blobs) evaluated at shifted
coordinates, so a sub-pixel shift is exact (no interpolation in the test data)."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.configuration import ConfigError, section_from_mapping
from monoslam.filters.detection import DetectionConfig, detect_corners
from monoslam.filters.gating import gate_half_extents
from monoslam.filters.patches import extract_patch
from monoslam.filters.search import (
    SearchConfig,
    active_search,
    refine_translation_lk,
)

SHAPE = (240, 320)


def blob_texture(shift_uv: tuple[float, float], seed: int = 7, n_blobs: int = 1500,
                 shape: tuple[int, int] = SHAPE) -> np.ndarray:
    """(H, W) float32 grey image of random Gaussian blobs, content moved by shift_uv px:
    I_shifted(u, v) = I(u - du, v - dv), evaluated analytically."""
    rng = np.random.default_rng(seed)
    h, w = shape
    cu = rng.uniform(-10, w + 10, n_blobs) + shift_uv[0]
    cv = rng.uniform(-10, h + 10, n_blobs) + shift_uv[1]
    sig = rng.uniform(1.5, 4.0, n_blobs)
    amp = rng.uniform(-50.0, 50.0, n_blobs)
    img = np.full(shape, 128.0)
    for k in range(n_blobs):
        r = 4.0 * sig[k]
        u0, u1 = max(int(cu[k] - r), 0), min(int(cu[k] + r) + 2, w)
        v0, v1 = max(int(cv[k] - r), 0), min(int(cv[k] + r) + 2, h)
        if u1 <= u0 or v1 <= v0:
            continue
        du = np.arange(u0, u1) - cu[k]
        dv = np.arange(v0, v1) - cv[k]
        img[v0:v1, u0:u1] += amp[k] * np.exp(-(dv[:, None] ** 2 + du[None, :] ** 2)
                                              / (2.0 * sig[k] ** 2))
    return np.clip(img, 0, 255).astype(np.float32)


@pytest.fixture(scope="module")
def reference() -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The unshifted texture, 40 detected corners in it and their 13x13 descriptors."""
    img = blob_texture((0.0, 0.0))
    cfg = DetectionConfig(region_mode="grid", grid_cols=8, grid_rows=6, border_px=30,
                          min_spacing_px=12, min_distance_px=0)
    uv = detect_corners(img.round().astype(np.uint8), 40, np.zeros((0, 2)), cfg,
                        np.random.default_rng(1))
    assert uv.shape[0] >= 30
    templates = [extract_patch(img, p, 13) for p in uv]
    assert all(t is not None for t in templates)
    return img, uv, [t for t in templates if t is not None]


@pytest.mark.parametrize("shift", [(0.3, -0.45), (2.5, 1.2), (-3.7, 0.25)])
def test_subpixel_shift_is_recovered(reference, shift) -> None:
    _, uv, templates = reference
    moved = blob_texture(shift)
    rng = np.random.default_rng(3)
    truth = uv + np.array(shift)
    # predictions off the truth by up to 2 px, gate sigma 3 px
    pred = truth + rng.uniform(-2, 2, truth.shape)
    S = np.tile(np.eye(2) * 9.0, (len(uv), 1, 1))
    lk = active_search(moved, pred, S, templates, SearchConfig(subpixel="lk"))
    assert lk.searched.all()
    assert lk.found.mean() >= 0.95
    err_lk = np.linalg.norm(lk.uv_px[lk.found] - truth[lk.found], axis=1)
    assert err_lk.max() < 0.1
    assert np.all(lk.score[lk.found] > 0.9)
    # the 3-point parabola (Davison/Civera) is less accurate: still well within a pixel
    par = active_search(moved, pred, S, templates, SearchConfig(subpixel="parabola"))
    err_par = np.linalg.norm(par.uv_px[par.found] - truth[par.found], axis=1)
    assert np.sqrt(np.mean(err_par**2)) < 0.25
    assert err_par.max() < 0.6
    assert np.sqrt(np.mean(err_lk**2)) < np.sqrt(np.mean(err_par**2))
    # integer peak only: errors up to half a pixel per axis
    none = active_search(moved, pred, S, templates, SearchConfig(subpixel="none"))
    err_none = np.abs(none.uv_px[none.found] - truth[none.found])
    assert err_none.max() <= 0.5 + 0.15
    assert np.allclose(none.uv_px[none.found], np.round(none.uv_px[none.found]))


def test_uint8_image_and_float_image_agree(reference) -> None:
    _, uv, templates = reference
    moved = blob_texture((1.3, -0.6))
    S = np.tile(np.eye(2) * 9.0, (len(uv), 1, 1))
    pred = uv + np.array([1.3, -0.6])
    r_f = active_search(moved, pred, S, templates, SearchConfig())
    r_u = active_search(moved.round().astype(np.uint8), pred, S, templates, SearchConfig())
    both = r_f.found & r_u.found
    assert both.mean() > 0.9
    assert np.abs(r_f.uv_px[both] - r_u.uv_px[both]).max() < 0.1


def test_match_outside_the_gate_is_not_found(reference) -> None:
    _, uv, templates = reference
    moved = blob_texture((0.0, 0.0))
    # truth 8 px to the right of the prediction
    pred = uv - np.array([8.0, 0.0])
    cfg = SearchConfig()
    # a round gate of sigma 2 px (half side 4.9 px): the truth is outside
    S_round = np.tile(np.eye(2) * 4.0, (len(uv), 1, 1))
    r = active_search(moved, pred, S_round, templates, cfg)
    assert r.searched.all()
    assert np.all(~r.found | (np.linalg.norm(r.uv_px - uv, axis=1) > 2.0))
    assert np.count_nonzero(r.found & (np.linalg.norm(r.uv_px - uv, axis=1) < 0.5)) == 0
    # an ellipse elongated along u (sigma 5 px in u, 1.5 px in v) contains it ...
    S_u = np.tile(np.diag([25.0, 2.25]), (len(uv), 1, 1))
    r_u = active_search(moved, pred, S_u, templates, cfg)
    ok = r_u.found & (np.linalg.norm(r_u.uv_px - uv, axis=1) < 0.1)
    assert ok.mean() > 0.9
    # ... the same ellipse along v does not, although its bounding box is as large
    S_v = np.tile(np.diag([2.25, 25.0]), (len(uv), 1, 1))
    r_v = active_search(moved, pred, S_v, templates, cfg)
    assert np.count_nonzero(r_v.found & (np.linalg.norm(r_v.uv_px - uv, axis=1) < 0.5)) == 0


def test_a_rotated_ellipse_masks_its_bounding_box_corners(reference) -> None:
    """The truth lies inside the bounding box of a thin diagonal ellipse but off the
    ellipse: masking must reject it; the opposite diagonal accepts it."""
    _, uv, templates = reference
    moved = blob_texture((0.0, 0.0))
    pred = uv - np.array([5.0, 5.0])  # truth at (+5, +5) from the prediction
    R = np.array([[1.0, -1.0], [1.0, 1.0]]) / np.sqrt(2.0)
    along_truth = R @ np.diag([36.0, 0.5]) @ R.T  # long axis along (1, 1)
    across = R @ np.diag([0.5, 36.0]) @ R.T  # long axis along (1, -1)
    r_in = active_search(moved, pred, np.tile(along_truth, (len(uv), 1, 1)), templates,
                         SearchConfig())
    r_out = active_search(moved, pred, np.tile(across, (len(uv), 1, 1)), templates,
                          SearchConfig())
    near_in = r_in.found & (np.linalg.norm(r_in.uv_px - uv, axis=1) < 0.1)
    near_out = r_out.found & (np.linalg.norm(r_out.uv_px - uv, axis=1) < 0.5)
    assert near_in.mean() > 0.9
    assert not near_out.any()


def test_large_ellipse_off_image_and_bad_inputs_are_not_searched(reference) -> None:
    img, uv, templates = reference
    n = 5
    pred = uv[:n].copy()
    S = np.tile(np.eye(2) * 4.0, (n, 1, 1))
    S[0] = np.eye(2) * 60.0**2  # bounding box ~ 290 px: too large
    pred[1] = (-80.0, -80.0)  # whole gate off the image
    S[2] = np.array([[4.0, 5.0], [5.0, 4.0]])  # not positive definite
    pred[3] = (np.nan, 10.0)
    tmpl: list[np.ndarray | None] = list(templates[:n])
    tmpl[4] = None
    r = active_search(img, pred, S, tmpl, SearchConfig(max_box_px=100.0, oversize="skip"))
    assert not r.searched.any()
    assert not r.found.any()
    assert np.isnan(r.uv_px).all() and np.isnan(r.score).all()
    # by default (oversize: clip) the large gate is searched in its central box, the
    # other bad inputs still are not
    r_clip = active_search(img, pred, S, tmpl, SearchConfig(max_box_px=100.0))
    np.testing.assert_array_equal(r_clip.searched, [True, False, False, False, False])
    assert r_clip.found[0] and np.linalg.norm(r_clip.uv_px[0] - uv[0]) < 0.1


def test_gates_larger_than_the_box_still_produce_matches(reference) -> None:
    """Gates of sigma 80 px (box ~390 px, the whole 320x240 image) with the truth 20 px
    off the prediction: clipped to the 120 px box around the prediction, the matches are
    found at the truth; with oversize skip nothing is searched."""
    _, uv, templates = reference
    moved = blob_texture((20.0, -12.0))
    truth = uv + np.array([20.0, -12.0])
    S = np.tile(np.eye(2) * 80.0**2, (len(uv), 1, 1))
    r = active_search(moved, uv, S, templates, SearchConfig())
    assert r.searched.all()
    inside = np.all(np.abs(truth - uv) <= 59.5, axis=1) & np.all(
        (truth >= 10) & (truth <= np.array([SHAPE[1], SHAPE[0]]) - 11), axis=1)
    good = r.found & (np.linalg.norm(r.uv_px - truth, axis=1) < 0.2)
    assert inside.sum() >= 20 and good[inside].mean() >= 0.8
    skipped = active_search(moved, uv, S, templates, SearchConfig(oversize="skip"))
    assert not skipped.searched.any()


def test_gate_half_extents_are_the_ellipse_bounding_box() -> None:
    S = np.array([[[9.0, 2.0], [2.0, 4.0]]])
    g = 5.991
    half = gate_half_extents(S, g)[0]
    # sample the ellipse boundary d = sqrt(g) L [cos, sin], S = L L^T
    L = np.linalg.cholesky(S[0])
    t = np.linspace(0, 2 * np.pi, 20001)
    d = np.sqrt(g) * (L @ np.stack([np.cos(t), np.sin(t)]))
    assert np.allclose(np.abs(d).max(axis=1), half, rtol=1e-6)


def test_ambiguous_match_on_a_periodic_texture_is_rejected() -> None:
    """Vertical stripes of period 12 px, with a blob texture along v: two peaks 12 px
    apart in u score the same; the ambiguity check rejects the match."""
    h, w = 120, 160
    u = np.arange(w)
    stripes = 128 + 80 * np.sin(2 * np.pi * u / 12.0)
    rng = np.random.default_rng(5)
    rows = np.convolve(rng.normal(0, 1, h + 10), np.ones(5) / 5, mode="same")[:h]
    img = (stripes[None, :] + 30 * rows[:, None] / rows.std()).clip(0, 255).astype(np.float32)
    uv = np.array([[80.0, 60.0]])
    tmpl = [extract_patch(img, uv[0], 13)]
    assert tmpl[0] is not None
    pred = uv + np.array([[6.0, 0.0]])  # half-way between two stripe periods
    S = np.array([np.diag([100.0, 4.0])])
    plain = active_search(img, pred, S, tmpl, SearchConfig())
    assert plain.found[0] and not plain.ambiguous[0]
    strict = active_search(img, pred, S, tmpl, SearchConfig(reject_ambiguous=True))
    assert strict.searched[0] and not strict.found[0] and strict.ambiguous[0]
    # a unique texture in a small gate is not ambiguous
    tex = blob_texture((0.0, 0.0))
    t2 = [extract_patch(tex, np.array([150.0, 120.0]), 13)]
    ok = active_search(tex, np.array([[151.0, 119.0]]), np.array([np.eye(2) * 9.0]), t2,
                       SearchConfig(reject_ambiguous=True))
    assert ok.found[0] and not ok.ambiguous[0]


def test_wrong_template_scores_below_threshold(reference) -> None:
    img, uv, _ = reference
    other = blob_texture((0.0, 0.0), seed=99)
    tmpl = [extract_patch(other, p, 13) for p in uv[:10]]
    S = np.tile(np.eye(2) * 4.0, (10, 1, 1))
    r = active_search(img, uv[:10], S, tmpl, SearchConfig())
    assert r.searched.all()
    assert r.found.sum() <= 1
    assert np.all(r.score[~r.found] < 0.8)


def test_lk_refinement_rejects_a_template_that_is_not_there(reference) -> None:
    img, uv, templates = reference
    flat = np.full_like(img, 100.0)
    assert refine_translation_lk(flat, templates[0], uv[0]) is None


def test_search_config_validates_its_keys() -> None:
    cfg = section_from_mapping(SearchConfig, {"gate_chi2": 9.0, "subpixel": "parabola"})
    assert cfg.gate_chi2 == 9.0
    with pytest.raises(ConfigError, match=r"search\.subpixel"):
        section_from_mapping(SearchConfig, {"subpixel": "cubic"}, prefix="search")
    with pytest.raises(ConfigError, match=r"search\.min_ncc"):
        section_from_mapping(SearchConfig, {"min_ncc": 1.5}, prefix="search")
