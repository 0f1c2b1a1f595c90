"""Relocalisation against a keyframe map built from ground-truth poses (rendered room)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from monoslam.backends.mapping import local_map
from monoslam.backends.mapping.engine import MapEngine
from monoslam.backends.mapping.local_map import track_local_map
from monoslam.backends.mapping.place_recognition import recognise
from monoslam.tools.io.synth import REPEAT_PERIOD_M, SynthOptions, generate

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
    # the fit's RMS, which decides whether a filter kept through the dark resumes here
    assert 0 < result.fit_rms_px <= engine.config.local_map.max_rms_px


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


@pytest.fixture(scope="module")
def repeated():  # type: ignore[no-untyped-def]
    """A map of the repeated-texture room (the wall faced is one photo tile repeated), at
    640x480: at 320x240 the tiles leave too few points to relocalise at all."""
    seq = generate(SynthOptions(width=640, height=480, frames=FRAMES, seed=1,
                                motion="smooth", repeated_texture=True))
    return seq, engine_from_poses(seq, list(range(0, FRAMES, 6)))


@pytest.mark.parametrize("index", [28, 39])
def test_a_repeated_view_is_refused_by_its_local_map_and_the_true_one_accepted(
        repeated, monkeypatch: pytest.MonkeyPatch, index: int) -> None:  # type: ignore[no-untyped-def]
    """The true candidate tracks in its local map and relocalises; the same candidate
    moved by one tile along the wall, as a PnP fit on the tile's twins is, projects the
    local map's other points (boxes, floor, other walls) onto nothing and is refused."""
    seq, engine = repeated
    frame = seq.render(index)
    truth = seq.pose(index)
    right = engine.relocalise(frame, 200.0 + index)
    assert right is not None
    assert np.linalg.norm(right.T_w_c[:3, 3] - truth[:3, 3]) < 0.03  # measured 1-20 mm
    query = engine.orb.extract(frame)
    match = recognise(engine.map, engine.camera, query, engine.config.verification)
    assert match is not None
    track = track_local_map(engine.map, engine.camera, query, match.pnp.T_w_c,
                            match.keyframe_id, engine.config.local_map,
                            engine.config.verification)
    assert track is not None and track.accepted
    assert track.query_index.size >= engine.config.local_map.min_inliers
    real = local_map.verify
    for shift in (REPEAT_PERIOD_M, -REPEAT_PERIOD_M):
        wrong_T = match.pnp.T_w_c.copy()
        wrong_T[0, 3] += shift  # along the wall (y = max): the tiles' twins line up
        wrong = (dataclasses.replace(match.pnp, T_w_c=wrong_T), match.query_index,
                 match.point_ids, match.n_matches)
        # every candidate's PnP gives that wrong pose
        monkeypatch.setattr(local_map, "verify", lambda *a, _w=wrong, **k: _w)
        before = engine.stats.relocalisations
        assert engine.relocalise(frame, 300.0 + index) is None
        assert engine.stats.relocalisations == before
    monkeypatch.setattr(local_map, "verify", real)
    assert engine.relocalise(frame, 400.0 + index) is not None


def test_the_local_map_check_refuses_what_it_cannot_track(seq, engine) -> None:  # type: ignore[no-untyped-def]
    """The inlier floors of ``local_map`` apply: the true pose of a frame is accepted with
    the defaults and refused when they ask for more than its local map holds."""
    query = engine.orb.extract(seq.render(28))
    kf = min(engine.map.keyframes, key=lambda k: abs(engine.map.keyframes[k].frame_index - 28))
    config = engine.config.local_map
    track = track_local_map(engine.map, engine.camera, query, seq.pose(28), kf, config,
                            engine.config.verification)
    assert track is not None and track.accepted
    assert 0.3 < track.inlier_ratio <= 1.0  # measured 0.64 at 320x240
    assert np.linalg.norm(track.pnp.T_w_c[:3, 3] - seq.pose(28)[:3, 3]) < 0.02
    for stricter in (dataclasses.replace(config, min_inliers=track.query_index.size + 1),
                     dataclasses.replace(config, min_inlier_ratio=track.inlier_ratio + 0.01)):
        again = track_local_map(engine.map, engine.camera, query, seq.pose(28), kf,
                                stricter, engine.config.verification)
        assert again is not None and not again.accepted
