"""The causal optimised pose (backends/mapping/optimised.py): each frame uses only the
optimised keyframes made before it, composed with the EKF's motion since."""

from __future__ import annotations

import dataclasses

import numpy as np
from monoslam.backends.mapping.optimised import (
    KeyframeUpdate,
    OptimisedPoseTracker,
    causal_optimised_poses,
)
from monoslam.backends.mapping.relocaliser import KeyframeRelocaliser
from monoslam.filters.config import FrontendConfig
from monoslam.filters.estimate import Estimate, TrackingState
from monoslam.filters.geometry import quat_to_rotmat, rotvec_to_quat
from monoslam.filters.sim3 import Sim3
from monoslam.tools.io.synth import SynthOptions
from monoslam.tools.offline import run_frontend

from tests.mapworld import inline_config
from tests.renders import rendered


def _estimate(i: int, T: np.ndarray, reinitialised: bool = False) -> Estimate:
    return Estimate(0.1 * i, i, T, np.eye(6) * 1e-4, np.zeros(3), np.zeros(3),
                    TrackingState.TRACKING, reinitialised=reinitialised)


def _walk(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    poses = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = quat_to_rotmat(rotvec_to_quat(np.array([0.0, 0.02 * i, 0.0])))
        T[:3, 3] = [0.05 * i, 0.0, 0.01 * rng.normal()]
        poses.append(T)
    return poses


def _correction(rng: np.random.Generator) -> Sim3:
    R = quat_to_rotmat(rotvec_to_quat(rng.normal(0.0, 0.05, 3)))
    return Sim3(float(np.exp(rng.normal(0.0, 0.1))), R, rng.normal(0.0, 0.1, 3))


def test_each_frame_uses_only_keyframes_optimised_before_it() -> None:
    rng = np.random.default_rng(1)
    poses = _walk(40, rng)
    estimates = [_estimate(i, T) for i, T in enumerate(poses)]
    # keyframes every 5 frames; the map answers each 3 frames later (basis: the newest
    # keyframe it had seen), and one answer about keyframe 10 comes after keyframe 15's
    updates = [KeyframeUpdate(k + 3, k, 0.1 * k, _correction(rng), 0, "local_ba")
               for k in range(0, 40, 5)]
    updates.append(KeyframeUpdate(20, 10, 1.0, _correction(rng), 0, "loop"))
    out = causal_optimised_poses(estimates, updates)
    for est, pose in zip(estimates, out):
        usable = [u for u in updates if u.basis_frame <= est.frame_index]
        if not usable:
            assert pose.source == "ekf" and np.array_equal(pose.T_w_c, est.T_w_c)
            continue
        # the newest keyframe among the updates made by then, never one from the future
        newest = max(usable, key=lambda u: (u.timestamp_s, updates.index(u)))
        assert pose.keyframe_stamp_s is not None
        assert pose.keyframe_stamp_s <= est.timestamp
        assert pose.keyframe_frame == newest.frame_index
        assert pose.keyframe_age_s == est.timestamp - newest.timestamp_s
        assert np.allclose(pose.T_w_c, newest.correction.apply_pose(est.T_w_c))
    assert out[12].source == "local_ba" and out[12].keyframe_frame == 5


def test_the_optimised_keyframe_plus_the_ekf_motion_since_is_the_truth() -> None:
    # an EKF whose world is off by a Sim(3) from the truth: the keyframe correction
    # takes it back, and the EKF's relative motion carries it to the later frames
    rng = np.random.default_rng(2)
    truth = _walk(20, rng)
    S_ekf_true = _correction(rng)
    estimates = [_estimate(i, S_ekf_true.apply_pose(T)) for i, T in enumerate(truth)]
    # the map holds keyframe 5 at the truth, in its own scale (1 / the EKF's)
    S_opt = Sim3.from_pose(truth[5], 1.0 / S_ekf_true.s)
    C = S_opt.compose(Sim3.from_pose(estimates[5].T_w_c).inverse())
    out = causal_optimised_poses(estimates, [KeyframeUpdate(5, 5, 0.5, C, 0, "local_ba")])
    for i in range(5, 20):
        assert np.allclose(out[i].T_w_c, truth[i], atol=1e-9)


def test_a_new_ekf_map_makes_the_old_correction_unusable() -> None:
    rng = np.random.default_rng(3)
    poses = _walk(12, rng)
    estimates = [_estimate(i, T, reinitialised=i == 6) for i, T in enumerate(poses)]
    updates = [KeyframeUpdate(2, 2, 0.2, _correction(rng), 0, "local_ba"),
               KeyframeUpdate(9, 8, 0.8, _correction(rng), 0, "local_ba")]
    sources = [p.source for p in causal_optimised_poses(estimates, updates)]
    assert sources == ["ekf"] * 2 + ["local_ba"] * 4 + ["ekf"] * 3 + ["local_ba"] * 3


def test_a_move_of_the_ekf_is_composed_into_the_correction() -> None:
    rng = np.random.default_rng(4)
    tracker = OptimisedPoseTracker()
    C = _correction(rng)
    tracker.give(KeyframeUpdate(0, 0, 0.0, C, 0, "loop"))
    T_old = _walk(3, rng)[2]
    S = _correction(rng)  # the EKF moved from frame 0 into frame 1 by S
    tracker.frame_changed(1, S)
    pose = tracker.pose(_estimate(2, S.apply_pose(T_old)))
    assert np.allclose(pose.T_w_c, C.apply_pose(T_old), atol=1e-9)


def test_the_live_stream_of_an_inline_map_is_causal_and_reproduced_offline() -> None:
    seq = rendered(SynthOptions(width=320, height=240, frames=50, motion="smooth",
                                seed=3)).data
    base = inline_config()  # a smaller map and BA: the test is about time, not accuracy
    config = dataclasses.replace(
        base, orb=dataclasses.replace(base.orb, features=300),
        local_ba=dataclasses.replace(base.local_ba, enabled=True, iterations=3,
                                     max_points=300))
    reloc = KeyframeRelocaliser(seq.camera, config, lossless=True)
    live = []
    run = run_frontend(seq, FrontendConfig(), progress=False, relocaliser=reloc,
                       on_estimate=lambda e, _g: live.append(reloc.optimised_pose(e)))
    updates = reloc.updates()
    reloc.close()
    assert updates, "the map never optimised a keyframe"
    sent = {u.frame_index for u in updates}
    for est, pose in zip(run.estimates, live):  # frame by frame
        if pose.source == "ekf":
            continue
        assert pose.keyframe_frame in sent
        assert pose.keyframe_frame <= est.frame_index
        assert pose.keyframe_stamp_s is not None and pose.keyframe_stamp_s <= est.timestamp
    # an inline map answers within the frame: the live stream is the offline one, from
    # the estimates as published (before a multi-view start replaced the first frames')
    offline = causal_optimised_poses(run.as_published(), updates)
    assert [p.source for p in offline] == [p.source for p in live]
    assert all(np.allclose(a.T_w_c, b.T_w_c) for a, b in zip(offline, live))
    assert any(p.source == "local_ba" for p in live)
