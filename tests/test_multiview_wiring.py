"""The multi-view start wired into the front end (``frontend.multiview_start.enabled``).

On rendered sequences without a target (320x240, 30 Hz): the map is replaced by the
reconstruction's within 1 s of frames, every frame before it gets the reconstruction's
pose, and the first pose is within 2 % of the true path after the Sim(3) that aligns the
whole run with the truth. The filter starts with the reconstruction's mean and joint
covariance; under pure rotation the start is given up and the single-frame map, running
meanwhile, goes on; a known target starts the map as before.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from monoslam.filters.config import FrontendConfig
from monoslam.filters.frontend import Frontend
from monoslam.filters.geometry import pose_matrix
from monoslam.filters.klt import KltConfig
from monoslam.filters.multiview_start import (
    MultiViewInitialiser,
    MultiViewStart,
    MultiViewStartConfig,
)
from monoslam.filters.patches import make_appearance
from monoslam.filters.sim3 import umeyama
from monoslam.filters.start_map import choose_points, start_store
from monoslam.filters.state import CAMERA_DIM
from monoslam.filters.target import TargetSpec
from monoslam.tools.io.dataset_base import InMemorySequence
from monoslam.tools.io.synth import SyntheticSequence, SynthOptions, generate
from monoslam.tools.offline import run_frontend, summarise

FRAMES = 60
ON = dataclasses.replace(FrontendConfig(),
                         multiview_start=MultiViewStartConfig(enabled=True))


def rendered(motion: str, seed: int, **kw: object) -> tuple[InMemorySequence,
                                                            SyntheticSequence]:
    seq = generate(SynthOptions(width=320, height=240, frames=FRAMES, motion=motion,
                                seed=seed, **kw))  # type: ignore[arg-type]
    return InMemorySequence.from_rendered(seq), seq


@pytest.mark.parametrize(("motion", "seed"), [("smooth", 1), ("forward", 3)])
def test_run_starts_from_the_reconstruction(motion: str, seed: int) -> None:
    data, seq = rendered(motion, seed)
    run = run_frontend(data, ON, progress=False, seed=0)
    assert run.multiview_starts == 1 and run.reinitialisations == 0
    # every frame has a pose: the ones before the start from the reconstruction
    traj = run.trajectory
    assert len(traj) == FRAMES
    start = max(run.reconstructed_frames) + 1
    assert start >= 2 and seq.stamps_s[start] - seq.stamps_s[0] <= 1.0
    assert run.reconstructed_frames == set(range(start))
    assert run.estimates[start].reinitialised
    # that frame, and only it, says that the new map is the reconstruction's
    assert [e.frame_index for e in run.estimates if e.multiview_start] == [start]
    truth = np.array([seq.pose(i)[:3, 3] for i in range(FRAMES)])
    est = np.array([e.T_w_c[:3, 3] for e in run.estimates])
    sim = umeyama(est, truth, with_scale=True)
    aligned = sim.s * est @ sim.R.T + sim.t
    path_m = float(np.sum(np.linalg.norm(np.diff(truth, axis=0), axis=1)))
    assert np.linalg.norm(aligned[0] - truth[0]) <= 0.02 * path_m
    assert np.linalg.norm(aligned[start] - truth[start]) <= 0.02 * path_m
    summary = summarise(run, data.groundtruth)
    assert summary["tracked_fraction"] >= 0.9
    assert summary["associated_poses"] == FRAMES


def reconstruction(motion: str, seed: int) -> tuple[MultiViewStart, np.ndarray]:
    """A start on a rendered sequence and the image of its last frame."""
    seq = generate(SynthOptions(width=320, height=240, frames=40, motion=motion, seed=seed))
    init = MultiViewInitialiser(seq.camera, MultiViewStartConfig(enabled=True), KltConfig(),
                                1.0)
    for i in range(40):
        gray = seq.render(i)
        found = init.process(gray, float(seq.stamps_s[i]), i)
        if found is not None:
            return found, gray
    raise AssertionError("no start")


def test_filter_gets_the_reconstruction_mean_and_covariance() -> None:
    start, gray = reconstruction("smooth", 1)
    camera = generate(SynthOptions(width=320, height=240, frames=1)).camera
    config = FrontendConfig()
    store = start_store(start, gray, camera, config, np.eye(4), 5, 0)
    state = store.state
    n_max = min(config.max_searched_per_frame, config.map.max_features)
    assert 0 < len(store) <= n_max
    coords = start.filter_coordinates()
    sizes = np.array([k.value for k in coords.kinds])
    offsets = CAMERA_DIM + np.concatenate([[0], np.cumsum(sizes)[:-1]])
    # the features are the points chosen, in order, among those with a patch
    usable = np.array([make_appearance(gray, uv, camera, start.T_w_c[-1], config.patches)
                       is not None for uv in start.uv_px])
    assert not usable.all()  # some corners lie too close to the border for a patch
    chosen = choose_points(start, n_max, (camera.width, camera.height), usable)
    rows = np.concatenate([np.arange(CAMERA_DIM)]
                          + [np.arange(offsets[i], offsets[i] + sizes[i]) for i in chosen])
    assert len(store) == len(chosen)
    assert np.allclose(state.x, coords.x[rows], atol=1e-12)
    P_ref = coords.P[np.ix_(rows, rows)]
    assert np.allclose(state.P, P_ref, atol=1e-9 * np.abs(P_ref).max())
    # a re-initialisation puts the reconstruction's first view at the last pose
    T_ref = pose_matrix(np.array([1.0, -2.0, 0.5]), np.array([0.9, 0.1, -0.3, 0.2]) /
                        np.linalg.norm([0.9, 0.1, -0.3, 0.2]))
    moved = start_store(start, gray, camera, config, T_ref, 5, 100).state
    T_last = pose_matrix(moved.x_v[0:3], moved.x_v[3:7])
    assert np.allclose(T_last, T_ref @ start.T_w_c[-1], atol=1e-9)
    assert moved.feature_ids()[0] == 100


def test_points_spread_over_the_image() -> None:
    start, _ = reconstruction("forward", 3)
    chosen = choose_points(start, 20, (320, 240))
    assert len(chosen) == 20 and len(set(chosen.tolist())) == 20
    # the first ones taken keep the tiling radius apart
    radius = np.sqrt(320 * 240 / (np.pi * 20))
    uv = start.uv_px[chosen[:5]]
    gaps = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(5) * 1e9
    assert gaps.min() >= radius


def test_known_target_start_is_unchanged() -> None:
    data, seq = rendered("smooth", 3, target=True)
    assert seq.target is not None
    target = TargetSpec.from_mapping(seq.target.to_mapping())
    frontend = Frontend(data.camera, ON, seed=0, target=target)
    reference = Frontend(data.camera, FrontendConfig(), seed=0, target=target)
    for frame in data.frames[:10]:
        a = frontend.process(frame.gray, frame.timestamp_s, frame.index)
        b = reference.process(frame.gray, frame.timestamp_s, frame.index)
        assert np.array_equal(a.T_w_c, b.T_w_c)
    assert frontend.n_multiview_starts == 0 and not frontend.start_poses
    assert frontend.state is not None and reference.state is not None
    assert np.array_equal(frontend.state.x, reference.state.x)


def test_pure_rotation_gives_up_and_the_single_frame_map_goes_on() -> None:
    frames = 45  # max_wait_s (1 s here) at 30 Hz, and some after
    seq = generate(SynthOptions(width=320, height=240, frames=frames, motion="rotation",
                                seed=1))
    data = InMemorySequence.from_rendered(seq)
    config = dataclasses.replace(ON, multiview_start=dataclasses.replace(
        ON.multiview_start, max_wait_s=1.0))
    frontend = Frontend(data.camera, config, seed=0)
    estimates = [frontend.process(f.gray, f.timestamp_s, f.index) for f in data.frames]
    assert frontend.n_multiview_starts == 0 and not frontend.start_poses
    assert frontend.n_reinitialisations == 0
    assert all(e.n_features_in_state > 0 for e in estimates)  # no frame without a map
    # the pending start does not touch the map: the run is the single-frame start's
    reference = Frontend(data.camera, FrontendConfig(), seed=0)
    for f, e in zip(data.frames, estimates, strict=True):
        assert np.array_equal(reference.process(f.gray, f.timestamp_s, f.index).T_w_c,
                              e.T_w_c)
