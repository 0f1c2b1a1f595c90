"""Corner detection for new features (monoslam.filters.detection)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from monoslam.filters.configuration import ConfigError, section_from_mapping
from monoslam.filters.detection import DetectionConfig, corner_response, detect_corners
from skimage import data

PERIOD_PX = 32
SIDE_PX = 16
ORIGIN_PX = 24  # squares cover pixels [ORIGIN_PX + k * PERIOD_PX, ... + SIDE_PX)


def squares(shape: tuple[int, int] = (480, 640)) -> np.ndarray:
    """(H, W) uint8 grid of separate bright squares (L-shaped corners at known places),
    lightly blurred."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    inside = (((u - ORIGIN_PX) % PERIOD_PX < SIDE_PX) & ((v - ORIGIN_PX) % PERIOD_PX < SIDE_PX)
              & (u >= ORIGIN_PX) & (v >= ORIGIN_PX))
    img = np.where(inside, 190, 60).astype(np.uint8)
    return np.asarray(cv2.GaussianBlur(img, (5, 5), 1.0))


def square_corners(shape: tuple[int, int] = (480, 640)) -> np.ndarray:
    """(M, 2) the squares' corners in pixel coordinates (between pixels: x.5)."""
    h, w = shape
    starts = np.arange(ORIGIN_PX, max(h, w), PERIOD_PX) - 0.5
    edges = np.concatenate([starts, starts + SIDE_PX])
    uu, vv = np.meshgrid(edges[edges < w], edges[edges < h])
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def textured(shape: tuple[int, int] = (480, 640)) -> np.ndarray:
    """A real photograph (scikit-image's astronaut, green channel) at 640x480."""
    img = data.astronaut()[:, :, 1]
    return np.asarray(cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA))


def no_avoid() -> np.ndarray:
    return np.zeros((0, 2))


def pairwise_min_distance(uv: np.ndarray) -> float:
    d = np.linalg.norm(uv[:, None, :] - uv[None, :, :], axis=2)
    d[np.diag_indices(len(uv))] = np.inf
    return float(d.min())


@pytest.mark.parametrize("method", ["shi_tomasi", "harris_noble"])
@pytest.mark.parametrize("mode", ["random_boxes", "grid"])
def test_square_corners_are_found_where_they_are(method: str, mode: str) -> None:
    img = squares()
    cfg = DetectionConfig(method=method, region_mode=mode, min_distance_px=0.0)
    uv = detect_corners(img, 30, no_avoid(), cfg, np.random.default_rng(0))
    assert uv.shape[1] == 2 and 20 <= uv.shape[0] <= 30
    # every detection is at a square's corner: the structure-tensor response of a blurred
    # convex corner peaks (1.5, 1.5) px diagonally inside it (measured on this image)
    truth = square_corners()
    d = np.linalg.norm(uv[:, None, :] - truth[None, :, :], axis=2).min(axis=1)
    assert np.all(d <= 2.2)
    # and no two detections share a corner
    nearest = np.linalg.norm(uv[:, None, :] - truth[None, :, :], axis=2).argmin(axis=1)
    assert len(set(nearest.tolist())) == len(uv)


def test_detections_respect_spacing_avoid_points_and_border() -> None:
    img = textured()
    rng = np.random.default_rng(2)
    avoid = rng.uniform([0, 0], [640, 480], (40, 2))
    cfg = DetectionConfig(min_spacing_px=15.0, min_distance_px=25.0, border_px=21)
    uv = detect_corners(img, 40, avoid, cfg, rng)
    assert uv.shape[0] >= 10
    assert pairwise_min_distance(uv) >= 15.0
    d_avoid = np.linalg.norm(uv[:, None, :] - avoid[None, :, :], axis=2)
    assert d_avoid.min() >= 25.0
    assert np.all(uv >= 21) and np.all(uv[:, 0] <= 639 - 21) and np.all(uv[:, 1] <= 479 - 21)
    # strongest first
    resp = corner_response(img, "shi_tomasi")
    r = resp[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    assert np.all(np.diff(r) <= 1e-7)
    assert np.all(r > cfg.min_response)


def test_grid_mode_fills_free_cells_only() -> None:
    img = textured()
    cfg = DetectionConfig(region_mode="grid", grid_cols=4, grid_rows=3, border_px=16,
                          min_distance_px=0.0, corners_per_region=1)
    # one current feature in every cell of the left half
    cell_w, cell_h = (640 - 32) / 4, (480 - 32) / 3
    avoid = np.array([[16 + (i + 0.5) * cell_w, 16 + (j + 0.5) * cell_h]
                      for i in range(2) for j in range(3)])
    uv = detect_corners(img, 12, avoid, cfg, np.random.default_rng(0))
    assert 1 <= uv.shape[0] <= 6
    assert np.all(uv[:, 0] >= 16 + 2 * cell_w - 1)


def test_never_within_min_distance_of_a_feature_even_across_a_box_edge() -> None:
    """A feature just outside a free region still repels corners inside it."""
    img = squares()
    corner = np.array([[ORIGIN_PX + 10 * PERIOD_PX - 0.5, ORIGIN_PX + 8 * PERIOD_PX - 0.5]])
    cfg = DetectionConfig(region_mode="grid", grid_cols=20, grid_rows=15,
                          min_distance_px=30.0, min_spacing_px=5.0, corners_per_region=3)
    uv = detect_corners(img, 500, corner, cfg, np.random.default_rng(0))
    assert uv.shape[0] > 50
    assert np.linalg.norm(uv - corner, axis=1).min() >= 30.0


@pytest.mark.parametrize("method", ["shi_tomasi", "harris_noble"])
def test_flat_and_weakly_noisy_images_give_nothing(method: str) -> None:
    cfg = DetectionConfig(method=method, max_box_tries=200)
    flat = np.full((480, 640), 128, np.uint8)
    assert detect_corners(flat, 50, no_avoid(), cfg, np.random.default_rng(0)).shape == (0, 2)
    noise = np.random.default_rng(1).normal(128, 2.0, (480, 640)).round()
    noisy = noise.clip(0, 255).astype(np.uint8)
    assert detect_corners(noisy, 50, no_avoid(), cfg, np.random.default_rng(0)).shape == (0, 2)
    # a smooth ramp (an edge-free gradient) has no corners either
    ramp = np.tile(np.linspace(0, 255, 640), (480, 1)).astype(np.uint8)
    assert detect_corners(ramp, 50, no_avoid(), cfg, np.random.default_rng(0)).shape == (0, 2)


def test_straight_edges_are_not_corners() -> None:
    img = np.full((240, 320), 50, np.uint8)
    img[:, 160:] = 200
    img[120:, :] = np.where(np.arange(320) < 160, 50, 200)[None, :]  # edge only vertical
    cfg = DetectionConfig(region_mode="grid", min_distance_px=0.0)
    assert detect_corners(img, 50, no_avoid(), cfg, np.random.default_rng(0)).shape == (0, 2)


def test_shi_tomasi_and_noble_responses_share_one_scale() -> None:
    img = squares()
    st = corner_response(img, "shi_tomasi")
    nb = corner_response(img, "harris_noble")
    peak = (ORIGIN_PX + 5 * PERIOD_PX, ORIGIN_PX + 5 * PERIOD_PX)
    win = (slice(peak[1] - 3, peak[1] + 3), slice(peak[0] - 3, peak[0] + 3))
    s_max, n_max = st[win].max(), nb[win].max()
    # lambda_min / 2 <= det / trace <= lambda_min at every pixel
    assert np.all(nb <= st + 1e-6)
    assert 0.5 * s_max - 1e-6 <= n_max <= s_max + 1e-6
    # float images in grey levels give the same response as uint8
    assert np.allclose(corner_response(img.astype(np.float32), "shi_tomasi"), st, atol=1e-6)


def test_seeded_detection_is_reproducible_and_n_wanted_is_respected() -> None:
    img = textured()
    cfg = DetectionConfig()
    a = detect_corners(img, 7, no_avoid(), cfg, np.random.default_rng(11))
    b = detect_corners(img, 7, no_avoid(), cfg, np.random.default_rng(11))
    assert a.shape == (7, 2) and np.array_equal(a, b)
    assert detect_corners(img, 0, no_avoid(), cfg, np.random.default_rng(0)).shape == (0, 2)
    # NaN avoid rows are ignored
    avoid = np.array([[np.nan, np.nan]])
    assert detect_corners(img, 3, avoid, cfg, np.random.default_rng(0)).shape == (3, 2)


def test_tiny_image_gives_nothing() -> None:
    img = textured()[:20, :20]
    cfg = DetectionConfig(border_px=16)
    assert detect_corners(img, 5, no_avoid(), cfg, np.random.default_rng(0)).shape == (0, 2)


def test_detection_config_validation() -> None:
    with pytest.raises(ConfigError, match=r"detection\.block_px"):
        section_from_mapping(DetectionConfig, {"block_px": 4}, prefix="detection")
    with pytest.raises(ConfigError, match=r"detection\.method"):
        section_from_mapping(DetectionConfig, {"method": "fast"}, prefix="detection")
    cfg = section_from_mapping(DetectionConfig, {"region_mode": "grid", "grid_cols": 10})
    assert cfg.grid_cols == 10
