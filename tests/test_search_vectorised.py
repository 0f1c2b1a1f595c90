"""The batched active search equals the per-feature search it replaced.

The reference below is the straightforward form (one Python iteration per feature around
cv2.matchTemplate, the parabola, cv2.getRectSubPix / cv2.invert in Lucas-Kanade, and
cv2.warpPerspective + normalise_patch per template); the batched code must give the same
matches and scores bit for bit, and the same sub-pixel positions: bit for bit without
Lucas-Kanade, to 1e-9 px with it (its compiled loop sums the products in another order),
on random seeded images, gates and templates (``filters/search.py``,
``filters/subpixel.py``, ``filters/patches.py``)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import pytest
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import pose_matrix, rotvec_to_quat
from monoslam.filters.patches import (
    PatchConfig,
    extract_patch,
    make_appearance,
    normalise_patch,
    predict_templates,
)
from monoslam.filters.search import SearchConfig, SearchResult, active_search
from monoslam.filters.subpixel import (
    bilinear_windows,
    cholesky_inverses,
    refine_translations_lk,
)

# ------------------------------------------------------------------ the reference


def _ref_parabola(left: float, centre: float, right: float) -> float:
    den = left - 2.0 * centre + right
    if not den < 0.0:
        return 0.0
    off = 0.5 * (left - right) / den
    return float(min(max(off, -0.5), 0.5))


def _ref_lk(gray: np.ndarray, template: np.ndarray, uv0_px: np.ndarray, iterations: int = 5,
            max_shift_px: float = 1.0) -> np.ndarray | None:
    t = np.asarray(template, dtype=np.float64)
    s_in = t.shape[0] - 2
    M = np.empty((s_in, s_in, 4))
    M[:, :, 0] = t[1:-1, 1:-1]
    M[:, :, 1] = 0.5 * (t[1:-1, 2:] - t[1:-1, :-2])
    M[:, :, 2] = 0.5 * (t[2:, 1:-1] - t[:-2, 1:-1])
    M[:, :, 3] = 1.0
    M = M.reshape(-1, 4)
    ok, MtM_inv = cv2.invert(M.T @ M, flags=cv2.DECOMP_CHOLESKY)
    if not ok:
        return None
    pinv = MtM_inv @ M.T
    half = s_in // 2 + 1
    h_img, w_img = gray.shape[:2]
    u0, v0 = float(uv0_px[0]), float(uv0_px[1])
    u, v = u0, v0
    for _ in range(iterations):
        if not (half <= u <= w_img - 1 - half and half <= v <= h_img - 1 - half):
            return None
        win = cv2.getRectSubPix(gray, (s_in, s_in), (u, v), patchType=cv2.CV_32F)
        a, c_x, c_y, _b = (pinv @ win.reshape(-1)).tolist()
        if not a > 1e-6:
            return None
        du, dv = c_x / a, c_y / a
        u, v = u - du, v - dv
        if math.hypot(u - u0, v - v0) > max_shift_px:
            return None
        if abs(du) + abs(dv) < 5e-3:
            break
    return np.array([u, v])


def _ref_ambiguous(masked: np.ndarray, jy: int, jx: int, best: float,
                   config: SearchConfig) -> bool:
    finite = np.where(np.isfinite(masked), masked, -2.0).astype(np.float32)
    local_max = finite >= cv2.dilate(finite, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero(local_max & (finite >= best - config.ambiguity_margin))
    far = (xs - jx) ** 2 + (ys - jy) ** 2 > config.ambiguity_radius_px**2
    return bool(np.any(far))


def _ref_search(gray: np.ndarray, uv_pred: np.ndarray, S: np.ndarray,
                templates: Sequence[np.ndarray | None], config: SearchConfig) -> SearchResult:
    from monoslam.filters.gating import gate_fits, gate_half_extents

    n = uv_pred.shape[0]
    found = np.zeros(n, bool)
    searched = np.zeros(n, bool)
    ambiguous = np.zeros(n, bool)
    uv_out = np.full((n, 2), np.nan)
    score = np.full(n, np.nan)
    a, b, c = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    det = a * c - b * b
    pd = (a > 0) & (det > 0) & np.isfinite(det) & np.all(np.isfinite(uv_pred), axis=1)
    safe_det = np.where(pd, det, 1.0)
    ia, ib, ic = c / safe_det, -b / safe_det, a / safe_det
    half = gate_half_extents(S, config.gate_chi2)
    if config.oversize == "clip":
        half = np.minimum(half, 0.5 * (config.max_box_px - 1.0))
        small = pd
    else:
        small = pd & gate_fits(S, config.gate_chi2, config.max_box_px)
    h_img, w_img = gray.shape[:2]
    gate = config.gate_chi2
    for i in np.flatnonzero(small).tolist():
        tmpl = templates[i]
        if tmpl is None:
            continue
        r = tmpl.shape[0] // 2
        u, v = uv_pred[i]
        hx, hy = half[i]
        x0 = max(int(np.ceil(u - hx)), r)
        x1 = min(int(np.floor(u + hx)), w_img - 1 - r)
        y0 = max(int(np.ceil(v - hy)), r)
        y1 = min(int(np.floor(v + hy)), h_img - 1 - r)
        if x1 < x0 or y1 < y0:
            continue
        ex0, ex1 = max(x0 - 1, r), min(x1 + 1, w_img - 1 - r)
        ey0, ey1 = max(y0 - 1, r), min(y1 + 1, h_img - 1 - r)
        region = gray[ey0 - r:ey1 + r + 1, ex0 - r:ex1 + r + 1].astype(np.float32)
        ncc = cv2.matchTemplate(region, np.asarray(tmpl, dtype=np.float32),
                                cv2.TM_CCOEFF_NORMED)
        dx = (np.arange(ex0, ex1 + 1) - u)[None, :]
        dy = (np.arange(ey0, ey1 + 1) - v)[:, None]
        maha2 = ia[i] * dx * dx + 2.0 * ib[i] * dx * dy + ic[i] * dy * dy
        masked = np.where(maha2 <= gate, ncc, -np.inf)
        k = int(np.argmax(masked))
        jy, jx = divmod(k, masked.shape[1])
        best = float(masked[jy, jx])
        searched[i] = True
        if not np.isfinite(best):
            continue
        score[i] = best
        if best < config.min_ncc:
            continue
        if config.reject_ambiguous and _ref_ambiguous(masked, jy, jx, best, config):
            ambiguous[i] = True
            continue
        ox = oy = 0.0
        if config.subpixel != "none":
            if 0 < jx < ncc.shape[1] - 1:
                ox = _ref_parabola(float(ncc[jy, jx - 1]), best, float(ncc[jy, jx + 1]))
            if 0 < jy < ncc.shape[0] - 1:
                oy = _ref_parabola(float(ncc[jy - 1, jx]), best, float(ncc[jy + 1, jx]))
        uv_peak = np.array([ex0 + jx + ox, ey0 + jy + oy])
        if config.subpixel == "lk":
            refined = _ref_lk(gray, tmpl, uv_peak, config.lk_iterations)
            if refined is not None:
                uv_peak = refined
        found[i] = True
        uv_out[i] = uv_peak
    return SearchResult(found, uv_out, score, searched, ambiguous)


def _ref_normalise(patch: np.ndarray) -> np.ndarray:
    p = np.asarray(patch, dtype=np.float32)
    mean, std = cv2.meanStdDev(p)
    if float(std[0, 0]) < 1e-3:
        return np.zeros_like(p)
    return np.asarray((p - np.float32(mean[0, 0])) * np.float32(1.0 / std[0, 0]))


# ------------------------------------------------------------------ random scenes


def _texture(rng: np.random.Generator, shape=(240, 320)) -> np.ndarray:
    noise = rng.integers(0, 256, shape, dtype=np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 2.0)


def _moved(img: np.ndarray, shift: tuple[float, float]) -> np.ndarray:
    A = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]])
    return cv2.warpAffine(img, A, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


def _scene(seed: int, n: int = 40):
    """An image, a shifted copy, N features with predictions, gates and templates, with
    the awkward cases mixed in: features near and beyond the border, non-PD and NaN
    gates, gates larger than the search box, missing templates, a 9 px template."""
    rng = np.random.default_rng(seed)
    img = _texture(rng)
    shift = tuple(rng.uniform(-3, 3, 2))
    cur = _moved(img, shift)
    h, w = img.shape
    uv = np.c_[rng.uniform(-10, w + 10, n), rng.uniform(-10, h + 10, n)]
    templates: list[np.ndarray | None] = []
    for k, p in enumerate(uv):
        size = 9 if k % 11 == 5 else 13
        t = extract_patch(img, p, size)
        templates.append(None if k % 13 == 7 else t)
    uv_pred = uv + np.asarray(shift) + rng.normal(0, 1.5, (n, 2))
    L = rng.normal(0, 1, (n, 2, 2)) * rng.uniform(0.5, 6, (n, 1, 1))
    S = L @ L.transpose(0, 2, 1) + np.eye(2) * 0.5
    S[3] = np.diag([-1.0, 4.0])  # not PD
    S[4] = np.nan
    S[6] = np.eye(2) * 3000.0  # larger than the box
    S[8] = np.eye(2) * 1e-3  # no integer centre inside
    uv_pred[9] = np.nan
    uv_pred[10] = (5e12, 1.0)
    return cur, uv_pred, S, templates


def _assert_same(a: SearchResult, b: SearchResult) -> None:
    """The same matches, scores bit for bit, pixels to 1e-9 px (the Lucas-Kanade sums run
    in another order than the per-feature BLAS calls; without LK they are bit-identical,
    which :func:`test_batched_search_without_lk_is_bit_identical` checks)."""
    for name in ("found", "searched", "ambiguous"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.score, b.score, equal_nan=True)
    assert np.array_equal(np.isnan(a.uv_px), np.isnan(b.uv_px))
    assert np.allclose(a.uv_px, b.uv_px, rtol=0.0, atol=1e-9, equal_nan=True)


CONFIGS = [SearchConfig(), SearchConfig(subpixel="parabola"), SearchConfig(subpixel="none"),
           SearchConfig(reject_ambiguous=True, ambiguity_margin=0.2),
           SearchConfig(oversize="skip", max_box_px=40.0), SearchConfig(min_ncc=-1.0)]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.subpixel}-{c.oversize}")
def test_batched_search_equals_the_per_feature_search(seed: int, config: SearchConfig) -> None:
    cur, uv_pred, S, templates = _scene(seed)
    expected = _ref_search(cur, uv_pred, S, templates, config)
    assert expected.found.sum() >= 5  # the scene exercises the matching path
    _assert_same(active_search(cur, uv_pred, S, templates, config), expected)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("subpixel", ["parabola", "none"])
def test_batched_search_without_lk_is_bit_identical(seed: int, subpixel: str) -> None:
    cur, uv_pred, S, templates = _scene(seed)
    config = SearchConfig(subpixel=subpixel)
    got = active_search(cur, uv_pred, S, templates, config)
    expected = _ref_search(cur, uv_pred, S, templates, config)
    assert np.array_equal(got.uv_px, expected.uv_px, equal_nan=True)


@pytest.mark.parametrize("seed", range(3))
def test_batched_search_equals_the_reference_on_float_images(seed: int) -> None:
    cur, uv_pred, S, templates = _scene(seed)
    img = cur.astype(np.float32) * np.float32(0.9) + np.float32(7.3)
    _assert_same(active_search(img, uv_pred, S, templates, SearchConfig()),
                 _ref_search(img, uv_pred, S, templates, SearchConfig()))


def test_empty_and_all_skipped_searches() -> None:
    cur, uv_pred, S, templates = _scene(0, n=12)
    none = [None] * len(templates)
    _assert_same(active_search(cur, uv_pred, S, none, SearchConfig()),
                 _ref_search(cur, uv_pred, S, none, SearchConfig()))
    empty = active_search(cur, np.zeros((0, 2)), np.zeros((0, 2, 2)), [], SearchConfig())
    assert empty.found.shape == (0,)


def test_lk_refinement_equals_the_per_feature_loop() -> None:
    rng = np.random.default_rng(11)
    img = _texture(rng, (480, 640))
    K = 600
    uv = np.c_[rng.uniform(3, 637, K), rng.uniform(3, 477, K)]
    templates = []
    for k, p in enumerate(uv):
        t = extract_patch(img, np.clip(p, 7, (632, 472)), 13)
        assert t is not None
        templates.append(np.zeros_like(t) if k % 17 == 0 else t)  # some flat ones
    start = uv + rng.normal(0, 0.6, (K, 2))
    tm = np.stack(templates)
    refined, ok = refine_translations_lk(img, tm, start, 5)
    n_ok = 0
    for k in range(K):
        ref = _ref_lk(img, tm[k], start[k], 5)
        assert (ref is not None) == ok[k]
        if ref is not None:
            n_ok += 1
            assert np.allclose(ref, refined[k], rtol=0.0, atol=1e-9)
    assert 0.3 * K < n_ok < K


def test_bilinear_windows_are_those_of_getrectsubpix() -> None:
    rng = np.random.default_rng(12)
    img = _texture(rng, (120, 160))
    centres = np.c_[rng.uniform(8, 151, 400), rng.uniform(8, 111, 400)]
    centres[::7] = np.round(centres[::7])
    for side in (5, 11, 13):
        got = bilinear_windows(img, centres, side)
        ref = np.stack([cv2.getRectSubPix(img, (side, side), (float(u), float(v)),
                                          patchType=cv2.CV_32F) for u, v in centres])
        if cv2.ipp.useIPP():  # the batched arithmetic is that of the IPP kernel
            assert np.array_equal(got, ref)
        else:
            assert np.allclose(got, ref, atol=1e-3)


def test_cholesky_inverses_are_those_of_cv2_invert() -> None:
    rng = np.random.default_rng(13)
    X = rng.normal(size=(300, 121, 4)) * rng.uniform(0.1, 50, (300, 1, 4))
    X[:, :, 3] = 1.0
    A = X.transpose(0, 2, 1) @ X
    A[0] = np.zeros((4, 4))  # singular: cv2 refuses it
    ok, inv = cholesky_inverses(A)
    for k in range(A.shape[0]):
        ok_ref, inv_ref = cv2.invert(A[k], flags=cv2.DECOMP_CHOLESKY)
        assert bool(ok_ref) == ok[k]
        if ok[k]:
            assert np.array_equal(inv[k], inv_ref)
    assert not ok[0] and ok[1:].all()


@pytest.mark.parametrize("seed", range(3))
def test_batched_templates_equal_the_per_feature_normalisation(seed: int, monkeypatch) -> None:
    """predict_templates' geometry is batched already; the reference normalises each
    warped patch on its own (the warps are recorded as the function makes them)."""
    rng = np.random.default_rng(seed)
    cam = CameraModel(width=320, height=240, fx=250.0, fy=250.0, cx=159.5, cy=119.5)
    img = _texture(rng)
    T_ref = pose_matrix(np.zeros(3), rotvec_to_quat(np.array([0.0, 0.05, 0.0])))
    T_cur = pose_matrix(np.array([0.05, -0.02, 0.1]),
                        rotvec_to_quat(rng.normal(0, 0.05, 3)))
    uv = np.c_[rng.uniform(20, 300, 30), rng.uniform(20, 220, 30)]
    apps = [make_appearance(img, p, cam, T_ref, PatchConfig()) for p in uv]
    apps_ok = [a for a in apps if a is not None]
    rays = cam.unproject(np.stack([a.uv_ref_px for a in apps_ok]))[0]
    p_w = rays * rng.uniform(1.0, 4.0, (len(apps_ok), 1))
    p_w[2] = np.nan  # at infinity
    warps: list[np.ndarray] = []
    real_warp = cv2.warpPerspective

    def recording_warp(*args, **kwargs):
        warps.append(real_warp(*args, **kwargs))
        return warps[-1]

    monkeypatch.setattr(cv2, "warpPerspective", recording_warp)
    templates, warped = predict_templates(apps_ok, cam, T_cur, p_w, PatchConfig())
    assert warped.sum() == len(warps) >= 20
    for i, out in zip(np.flatnonzero(warped).tolist(), warps, strict=True):
        assert np.array_equal(templates[i], _ref_normalise(out))
    for i in np.flatnonzero(~warped).tolist():
        assert templates[i] is apps_ok[i].descriptor
    flat = np.full((13, 13), 50.0, np.float32)
    assert np.array_equal(normalise_patch(flat), _ref_normalise(flat))
    some = np.asarray(img[:13, :13], np.float32)
    assert np.array_equal(normalise_patch(some), _ref_normalise(some))
