"""The multi-view start on rendered image sequences (``monoslam synth``'s renderer).

A camera that starts at rest and accelerates (the smooth hand-held and the forward walk,
320x240 at 30 Hz) must get a start within 1 s of frames whose last pose, after the Sim(3)
that best aligns the reconstructed poses with the truth, is within 2 % of the length of
the true path (the 40 frames of the sequence); the scale convention holds and the poses of
the frames before the start are given. Corner tracks follow a known image shift.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from monoslam.filters.corner_tracks import CornerTrackConfig, CornerTracks
from monoslam.filters.geometry import invert_pose
from monoslam.filters.klt import KltConfig
from monoslam.filters.multiview_start import (
    MultiViewInitialiser,
    MultiViewStart,
    MultiViewStartConfig,
)
from monoslam.filters.sim3 import umeyama
from monoslam.filters.triangulation import points_in_cameras
from monoslam.tools.config import load_config
from monoslam.tools.io.synth import SyntheticSequence, SynthOptions, generate
from skimage import data

FRAMES = 40
REPO = Path(__file__).resolve().parents[1]


def rendered_start(motion: str, seed: int, config: MultiViewStartConfig | None = None
                   ) -> tuple[MultiViewStart | None, np.ndarray, SyntheticSequence]:
    """Run the initialiser on the rendered sequence until it starts; the start (or None),
    the true poses (FRAMES, 4, 4) and the sequence (its geometry is the truth)."""
    seq = generate(SynthOptions(width=320, height=240, frames=FRAMES, motion=motion,
                                seed=seed))
    init = MultiViewInitialiser(seq.camera, config or MultiViewStartConfig(), KltConfig(),
                                1.0)
    truth = np.array([seq.pose(i) for i in range(FRAMES)])
    for i in range(FRAMES):
        found = init.process(seq.render(i), float(seq.stamps_s[i]), i)
        if found is not None:
            return found, truth, seq
    return None, truth, seq


def start_on(motion: str, seed: int) -> tuple[MultiViewStart | None, np.ndarray]:
    """:func:`rendered_start` without the sequence."""
    start, truth, _ = rendered_start(motion, seed)
    return start, truth


@pytest.mark.parametrize(("motion", "seed"), [("smooth", 1), ("smooth", 3), ("forward", 1),
                                              ("forward", 3)])
def test_rendered_start_within_a_second_and_two_percent(motion: str, seed: int) -> None:
    start, truth = start_on(motion, seed)
    assert start is not None
    assert start.timestamps_s[-1] - start.timestamps_s[0] <= 1.0
    assert np.array_equal(start.frame_indices, np.arange(start.start_frame + 1))
    gt = truth[start.frame_indices, :3, 3]
    sim = umeyama(start.T_w_c[:, :3, 3], gt, with_scale=True)
    aligned = sim.s * start.T_w_c[:, :3, 3] @ sim.R.T + sim.t
    path_m = float(np.sum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)))
    assert np.linalg.norm(aligned[-1] - gt[-1]) <= 0.02 * path_m
    # the scale convention, and a state that matches the last pose
    depth = points_in_cameras(invert_pose(start.T_w_c[-1:]), start.points_w)[0, :, 2]
    assert np.median(depth) == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(start.x_v[:3], start.T_w_c[-1, :3, 3])
    assert len(start.points_w) >= MultiViewStartConfig().min_points


def depth_errors_along_rays(start: MultiViewStart, truth: np.ndarray,
                            seq: SyntheticSequence) -> tuple[np.ndarray, np.ndarray]:
    """Each started point against the rendered surface seen at its pixel in the start
    frame, in the reconstruction's gauge (first view the world, scale from the true
    baseline): the NEES (N,) of its error along the ray from the start frame's camera
    (the depth, which carries the map's scale) and that error over the distance (N,)."""
    T_c0_w = invert_pose(truth[start.frame_indices[0]])
    T_c0_clast = T_c0_w @ truth[start.start_frame]
    s = np.linalg.norm(start.T_w_c[-1, :3, 3]) / np.linalg.norm(T_c0_clast[:3, 3])
    surface_w = seq.point_on_surface(truth[start.start_frame], start.uv_px)
    true_c0 = s * (surface_w @ T_c0_w[:3, :3].T + T_c0_w[:3, 3])
    ray = start.points_w - start.T_w_c[-1, :3, 3]
    dist = np.linalg.norm(ray, axis=1)
    u = ray / dist[:, None]
    error_along = np.einsum("ni,ni->n", u, start.points_w - true_c0)
    var_along = np.einsum("ni,nij,nj->n", u, start.point_covariances(), u)
    return error_along**2 / var_along, np.abs(error_along) / dist


def test_rendered_start_depths_within_their_covariance() -> None:
    """The depths of a rendered start are within the covariance the start gives them
    (median NEES of that one degree of freedom at most chi2(1)'s median, 0.45: not
    over-confident) and within 8 % (median)."""
    start, truth, seq = rendered_start("smooth", 1)
    assert start is not None
    nees, rel = depth_errors_along_rays(start, truth, seq)
    assert np.median(nees) <= 0.45
    assert np.median(rel) <= 0.08


def test_a_degree_of_parallax_resolves_a_biased_start() -> None:
    """Rendered smooth seed 2, a clean camera: at the default parallax test (0.5 deg at
    f = 250 px) the start has a depth bias several times its covariance (the
    rotation / translation ambiguity of a short baseline, which the first-order
    covariance does not hold); at the multi-view configuration's (ORB-SLAM's 1 deg at
    this focal length) the depths are within their covariance."""
    config = load_config(REPO / "tools" / "configs" / "multiview_start.yaml")
    start, truth, seq = rendered_start("smooth", 2)
    assert start is not None
    nees, _ = depth_errors_along_rays(start, truth, seq)
    assert np.median(nees) > 1.0
    start, truth, seq = rendered_start("smooth", 2, config.frontend.multiview_start)
    assert start is not None
    assert start.parallax_deg >= 1.0
    assert start.timestamps_s[-1] - start.timestamps_s[0] <= 1.0
    nees, rel = depth_errors_along_rays(start, truth, seq)
    assert np.median(nees) <= 0.45
    assert np.median(rel) <= 0.08


def test_corner_tracks_follow_a_known_shift() -> None:
    image = cv2.resize(data.camera(), (320, 240), interpolation=cv2.INTER_AREA)
    shifts = [(0.0, 0.0), (0.4, -0.3), (1.1, -0.5), (2.3, 0.2)]
    frames = [cv2.warpAffine(image, np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]]), (320, 240),
                             flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
              for dx, dy in shifts]
    tracks = CornerTracks(frames[0], CornerTrackConfig(), KltConfig())
    assert tracks.n_corners >= 100
    for frame in frames[1:]:
        tracks.track(frame)
    uv = tracks.alive_pixels()
    assert tracks.n_alive >= 0.9 * tracks.n_corners
    assert uv.shape == (4, tracks.n_alive, 2)
    flow = uv - uv[0]
    for k, (dx, dy) in enumerate(shifts):
        assert np.median(np.abs(flow[k, :, 0] - dx)) < 0.05
        assert np.median(np.abs(flow[k, :, 1] - dy)) < 0.05
    border = CornerTrackConfig().border_px
    assert np.all(uv[0] >= border) and np.all(uv[0, :, 0] <= 319 - border)
