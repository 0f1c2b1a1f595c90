"""The corners of one detection region (``detection._region_corners``, a compiled loop over
the region's response) against the numpy form it replaces, kept here as the reference:
the same corners, the same responses, in the same order, bit for bit, on random textured
images, boxes, feature sets and already taken corners, with the response threshold near
values that round differently in float32 and float64."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from monoslam.filters import detection
from monoslam.filters.detection import DetectionConfig


def _ref_region_corners(gray, box, avoid_uv_px, taken_uv_px, n_max, config):
    x0, y0, x1, y1 = box
    h_img, w_img = gray.shape
    r = max(int(np.floor(config.min_spacing_px)), 1)
    pad = config.block_px // 2 + 2 + r
    px0, py0 = max(x0 - pad, 0), max(y0 - pad, 0)
    px1, py1 = min(x1 + pad, w_img), min(y1 + pad, h_img)
    resp_full = detection.corner_response(gray[py0:py1, px0:px1], config.method,
                                          config.block_px, config.noble_eps)
    resp = resp_full[y0 - py0:y1 - py0, x0 - px0:x1 - px0]
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    dil = cv2.dilate(resp_full, kernel)[y0 - py0:y1 - py0, x0 - px0:x1 - px0]
    ys, xs = np.nonzero((resp >= dil) & (resp > config.min_response))
    if ys.size == 0:
        return []
    cand = np.stack([xs + x0, ys + y0], axis=1).astype(np.float64)
    scores = resp[ys, xs]
    if avoid_uv_px.shape[0] and config.min_distance_px > 0:
        d2 = ((cand[:, None, :] - avoid_uv_px[None, :, :]) ** 2).sum(axis=2)
        near = np.any(d2 < config.min_distance_px**2, axis=1)
        cand, scores = cand[~near], scores[~near]
    order = np.argsort(-scores, kind="stable")
    out = []
    taken = np.array(taken_uv_px, dtype=np.float64).reshape(-1, 2)
    for k in order:
        uv = cand[k]
        if taken.shape[0]:
            d = taken - uv
            if float(np.min(np.einsum("ij,ij->i", d, d))) < config.min_spacing_px**2:
                continue
        out.append((float(scores[k]), uv))
        taken = np.vstack([taken, uv])
        if len(out) >= n_max:
            break
    return out


def _texture(rng: np.random.Generator, shape=(200, 260)) -> np.ndarray:
    noise = rng.integers(0, 256, shape, dtype=np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), float(rng.uniform(0.8, 2.5)))


@pytest.mark.parametrize("method", ["shi_tomasi", "harris_noble"])
@pytest.mark.parametrize("seed", range(4))
def test_region_corners_equal_the_numpy_form(method: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    gray = _texture(rng)
    h, w = gray.shape
    n_corners = n_threshold = 0
    for trial in range(40):
        config = DetectionConfig(method=method, min_spacing_px=float(rng.choice([3.0, 6.5, 10.0])),
                                 min_distance_px=float(rng.choice([0.0, 8.0, 20.0])),
                                 block_px=int(rng.choice([3, 5])),
                                 min_response=float(rng.choice([0.0, 1e-5, 2e-4, 2e-3])))
        size = int(rng.integers(8, 70))
        x0, y0 = int(rng.integers(0, w - size)), int(rng.integers(0, h - size))
        box = (x0, y0, x0 + size, y0 + size)
        avoid = np.c_[rng.uniform(x0 - 20, x0 + size + 20, 6),
                      rng.uniform(y0 - 20, y0 + size + 20, 6)][:int(rng.integers(0, 7))]
        taken = [np.array([x0 + rng.uniform(0, size), y0 + rng.uniform(0, size)])
                 for _ in range(int(rng.integers(0, 3)))]
        n_max = int(rng.integers(1, 6))
        if trial % 3 == 2:
            # a threshold just below the strongest corner's response, by less than float32
            # resolves: compared in float64 the corner passes, in float32 (numpy's
            # comparison of a float32 array with a Python float) it does not
            free = dataclasses.replace(config, min_response=0.0)
            strongest = _ref_region_corners(gray, box, avoid, taken, 1, free)
            if strongest:
                config = dataclasses.replace(config,
                                             min_response=strongest[0][0] * (1 - 1e-9))
                n_threshold += 1
        got = detection._region_corners(gray, box, avoid, taken, n_max, config)
        want = _ref_region_corners(gray, box, avoid, taken, n_max, config)
        assert len(got) == len(want)
        for (s_got, uv_got), (s_want, uv_want) in zip(got, want, strict=True):
            assert s_got == s_want and type(s_got) is float
            assert np.array_equal(uv_got, uv_want) and uv_got.dtype == np.float64
        n_corners += len(got)
    assert n_corners > 20 and n_threshold > 5  # the scenes exercise the picking
