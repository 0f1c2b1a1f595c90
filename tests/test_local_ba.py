"""Local bundle adjustment of the keyframe map (backends/mapping/local_ba.py) against the
ground truth of a synthetic scene: known points, known poses, pixel noise, seeded."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from monoslam.backends.mapping.config import KeyframeMapConfig
from monoslam.backends.mapping.engine import MapEngine
from monoslam.backends.mapping.keyframe_map import KeyframeMap, MapKeyframe
from monoslam.backends.mapping.local_ba import local_bundle_adjust
from monoslam.backends.mapping.orb_features import ImageFeatures
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import quat_to_rotmat, rotvec_to_quat
from monoslam.filters.sim3 import Sim3

from tests.mapworld import inline_config, keyframe_input, smooth_sequence

CAMERA = CameraModel(320, 240, 250.0, 250.0, 160.0, 120.0)
CONFIG = KeyframeMapConfig(worker="inline")
LOCAL_BA = dataclasses.replace(CONFIG.local_ba, enabled=True)
N_KEYFRAMES = 16
NOISE_PX = 0.4


def _truth(rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    """(P, 3) points in front of a camera that slides sideways, and its (4, 4) poses."""
    points = rng.uniform([-1.5, -1.0, 2.0], [1.5, 1.0, 3.5], (700, 3))
    poses = []
    for k in range(N_KEYFRAMES):
        T = np.eye(4)
        T[:3, 3] = [0.04 * k, 0.01 * np.sin(k), 0.0]
        poses.append(T)
    return points, poses


def _perturbed(T: np.ndarray, rng: np.random.Generator, sigma_m: float,
               sigma_deg: float) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ quat_to_rotmat(rotvec_to_quat(
        rng.normal(0.0, np.radians(sigma_deg), 3)))
    out[:3, 3] += rng.normal(0.0, sigma_m, 3)
    return out


def _map(rng: np.random.Generator, points: np.ndarray, poses: list[np.ndarray],
         start: dict[int, np.ndarray], point_noise_m: float) -> KeyframeMap:
    """A map of ``poses`` keyframes observing ``points`` (pixel noise ``NOISE_PX``),
    keyframes placed at ``start`` (default the truth), points off by ``point_noise_m``."""
    kmap = KeyframeMap(CAMERA, CONFIG)
    pid_of: dict[int, int] = {}
    for k, T in enumerate(poses):
        p_c = points - T[:3, 3]
        xy = p_c[:, :2] / p_c[:, 2:] + rng.normal(0.0, NOISE_PX / CAMERA.fx, (len(points), 2))
        seen = np.flatnonzero((np.abs(xy[:, 0]) < 0.6) & (np.abs(xy[:, 1]) < 0.45))
        seen = rng.choice(seen, size=min(250, seen.size), replace=False)
        n = seen.size
        features = ImageFeatures(xy[seen] * CAMERA.fx + CAMERA.cx, xy[seen],
                                 np.zeros((n, 32), np.uint8), np.full(n, -1, np.int64),
                                 np.zeros(n, np.int64))
        pose = start.get(k, T)
        kf = MapKeyframe(k, k, float(k), Sim3.from_pose(pose), pose, features,
                         np.full(n, -1, np.int64), 0)
        kmap.keyframes[k] = kf
        for i, j in enumerate(seen.tolist()):
            if j not in pid_of:
                p_w = points[j] + rng.normal(0.0, point_noise_m, 3)
                pid_of[j] = kmap.new_point(p_w, point_noise_m).point_id
            kmap.attach(kf, i, kmap.points[pid_of[j]])
    return kmap


def _error_mm(kmap: KeyframeMap, poses: list[np.ndarray], ids: tuple[int, ...]) -> float:
    return float(np.mean([np.linalg.norm(kmap.keyframes[k].T_w_c[:3, 3] - poses[k][:3, 3])
                          for k in ids])) * 1e3


def test_local_ba_brings_noisy_keyframes_towards_the_truth() -> None:
    rng = np.random.default_rng(11)
    points, poses = _truth(rng)
    newest = N_KEYFRAMES - 1
    moving = range(N_KEYFRAMES - 6, N_KEYFRAMES)  # the newest keyframes start off
    start = {k: _perturbed(poses[k], rng, 0.01, 0.3) for k in moving}
    kmap = _map(rng, points, poses, start, point_noise_m=0.01)
    result = local_bundle_adjust(kmap, CAMERA, newest, CONFIG.local_ba)
    assert result is not None
    assert set(moving) <= set(result.moved)
    before = float(np.mean([np.linalg.norm(start[k][:3, 3] - poses[k][:3, 3])
                            for k in moving])) * 1e3
    after = _error_mm(kmap, poses, tuple(moving))
    # measured: 14.7 mm -> 4.1 mm (0.4 px on 250 points a view fix a pose to a few mm)
    assert after < 0.3 * before, (before, after)
    for k in result.fixed:  # the rest of the map holds still
        assert np.allclose(kmap.keyframes[k].T_w_c, poses[k], atol=1e-6)
    assert result.error_after < result.error_before


def test_a_young_map_fixes_its_two_oldest_keyframes() -> None:
    rng = np.random.default_rng(3)
    points, poses = _truth(rng)
    poses = poses[:4]
    start = {3: _perturbed(poses[3], rng, 0.01, 0.3)}
    kmap = _map(rng, points, poses, start, point_noise_m=0.005)
    result = local_bundle_adjust(kmap, CAMERA, 3, CONFIG.local_ba)
    assert result is not None
    assert sorted(result.fixed) == [0, 1]  # gauge and scale
    assert np.allclose(kmap.keyframes[0].T_w_c, poses[0], atol=1e-6)
    # a short baseline (12 cm at 2-3.5 m): the window is weak, but moves the right way
    assert _error_mm(kmap, poses, (3,)) < np.linalg.norm(start[3][:3, 3]
                                                         - poses[3][:3, 3]) * 1e3


def test_gross_outliers_are_detached() -> None:
    rng = np.random.default_rng(5)
    points, poses = _truth(rng)
    kmap = _map(rng, points, poses, {}, point_noise_m=0.002)
    newest = kmap.keyframes[N_KEYFRAMES - 1]
    # points seen from 4 keyframes or more: an error cannot hide in their depth
    corrupted = np.array([i for i in np.flatnonzero(newest.point_ids >= 0)
                          if len(kmap.points[int(newest.point_ids[i])].observations) >= 4][:10])
    newest.features.xy_n[corrupted] += 20.0 / CAMERA.fx  # 20 px off
    result = local_bundle_adjust(kmap, CAMERA, newest.kf_id, CONFIG.local_ba)
    assert result is not None
    assert result.outliers >= len(corrupted)
    assert np.all(newest.point_ids[corrupted] == -1)
    # the true poses stay (Huber: ten outliers do not pull the keyframe)
    assert _error_mm(kmap, poses, (newest.kf_id,)) < 3.0


def test_no_iteration_past_the_deadline_leaves_the_map_as_it_was() -> None:
    rng = np.random.default_rng(2)
    points, poses = _truth(rng)
    start = {N_KEYFRAMES - 1: _perturbed(poses[-1], rng, 0.01, 0.3)}
    kmap = _map(rng, points, poses, start, point_noise_m=0.01)
    before = {k: kf.T_w_c.copy() for k, kf in kmap.keyframes.items()}
    assert local_bundle_adjust(kmap, CAMERA, N_KEYFRAMES - 1, CONFIG.local_ba,
                               deadline_s=time.perf_counter() - 1.0) is None
    for k, kf in kmap.keyframes.items():
        assert np.array_equal(kf.T_w_c, before[k])


def test_the_engine_skips_its_local_ba_while_keyframes_wait() -> None:
    seq = smooth_sequence(30, seed=2)
    engine = MapEngine(seq.camera, dataclasses.replace(inline_config(), local_ba=LOCAL_BA))
    frames = list(range(0, 30, 5))
    for i in frames:
        engine.add(keyframe_input(seq, i, seq.pose(i)), busy=i == frames[-1])
    updates = engine.updates()
    assert engine.stats.local_ba_skipped == 1
    assert frames[-1] not in [u.basis_frame for u in updates]
    assert len(updates) == len(engine.stats.local_ba_ms) >= 2
    assert {u.source for u in updates} == {"local_ba"}
    # the correction takes the EKF's pose to the map's (the last update: no BA since)
    u = updates[-1]
    kf = next(k for k in engine.map.keyframes.values() if k.frame_index == u.frame_index)
    assert np.allclose(u.correction.apply_pose(kf.T_w_c_ekf), kf.T_w_c, atol=1e-9)
    assert engine.take_updates()  # the worker sends them back
    assert engine.take_updates() == []
