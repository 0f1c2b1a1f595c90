"""Relocalisation against a keyframe map built from ground-truth poses (rendered room)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from monoslam.backends.map_engine import MapEngine

from tests.mapworld import engine_from_poses, inline_config, smooth_sequence

FRAMES = 60


@pytest.fixture(scope="module")
def seq():  # type: ignore[no-untyped-def]
    return smooth_sequence(FRAMES, seed=1)


@pytest.fixture(scope="module")
def engine(seq) -> MapEngine:  # type: ignore[no-untyped-def]
    return engine_from_poses(seq, list(range(0, FRAMES, 6)))


@pytest.mark.parametrize("index", [9, 28, 47])
def test_relocalises_between_keyframes_within_the_measured_bound(seq, engine,  # type: ignore[no-untyped-def]
                                                                 index: int) -> None:
    result = engine.relocalise(seq.render(index), float(seq.stamps_s[index]))
    assert result is not None
    truth = seq.pose(index)
    # measured at 320x240, walls 2.5-3.5 m away: 22 mm at frame 9 (the first keyframes,
    # 6 frames apart, triangulate with little parallax), 2-11 mm further on
    assert np.linalg.norm(result.T_w_c[:3, 3] - truth[:3, 3]) < 0.04
    cos = (np.trace(result.T_w_c[:3, :3].T @ truth[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.5
    assert result.n_inliers >= 30 and len(result.seeds) == result.n_inliers
    assert 0 < result.pose_sigma_m < 0.05 and 0 < result.pose_sigma_rad < 0.05
    # seeds: map points in the world frame, seen where the truth projects them
    p_w = np.array([s.point_w for s in result.seeds])
    p_c = (p_w - truth[:3, 3]) @ truth[:3, :3]
    uv, _ = seq.camera.project(p_c)
    err = np.linalg.norm(uv - np.array([s.uv_px for s in result.seeds]), axis=1)
    assert np.median(err) < 1.5
    assert all(s.sigma_w > 0 for s in result.seeds)


def test_rejects_a_random_image_and_another_room(engine) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(7)
    noise = rng.integers(0, 256, (240, 320), dtype=np.uint8)
    assert engine.relocalise(noise, 10.0) is None
    other = smooth_sequence(20, seed=5)  # other textures on the walls
    for i in (0, 10, 19):
        assert engine.relocalise(other.render(i), 11.0 + i) is None
    blank = np.full((240, 320), 3, np.uint8)
    before = engine.stats.relocalisations
    assert engine.relocalise(blank, 12.0) is None
    assert engine.stats.relocalisations == before


def test_no_vocabulary_yet_tries_the_newest_keyframes(seq) -> None:  # type: ignore[no-untyped-def]
    config = dataclasses.replace(inline_config(), vocabulary_min_keyframes=10)
    eng = engine_from_poses(seq, [0, 12, 24], config)
    assert eng.map.vocabulary is None
    result = eng.relocalise(seq.render(18), 1.0)
    assert result is not None
    assert np.linalg.norm(result.T_w_c[:3, 3] - seq.pose(18)[:3, 3]) < 0.03


def test_an_empty_map_cannot_relocalise(seq) -> None:  # type: ignore[no-untyped-def]
    eng = MapEngine(seq.camera, inline_config())
    assert not eng.can_relocalise()
    assert eng.relocalise(seq.render(0), 0.0) is None
