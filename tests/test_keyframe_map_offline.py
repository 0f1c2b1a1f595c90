"""The keyframe map beside the front end: offline runs, saved maps, the worker process."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from monoslam.backends.mapping.config import KeyframeMapConfig
from monoslam.backends.mapping.relocaliser import KeyframeRelocaliser
from monoslam.filters.config import FrontendConfig
from monoslam.filters.estimate import TrackingState
from monoslam.tools.config import Config
from monoslam.tools.dataset_args import keyframe_map_enabled
from monoslam.tools.io.dataset_base import DatasetFrame, InMemorySequence
from monoslam.tools.io.synth import SynthOptions, generate
from monoslam.tools.offline import (
    finish_keyframe_map,
    open_keyframe_map,
    run_frontend,
    summarise,
)

from tests.renders import rendered

INLINE = KeyframeMapConfig(worker="inline")


@pytest.fixture(scope="module")
def smooth() -> InMemorySequence:
    return rendered(SynthOptions(width=320, height=240, frames=120, motion="smooth",
                                 seed=3)).data


@pytest.fixture(scope="module")
def kidnapped() -> InMemorySequence:
    """``synth --kidnap 60:15`` (back): frames 60-74 black while the camera is taken back
    along its walk; the first lit frame (75) shows frame 15's place, mapped long before."""
    return rendered(SynthOptions(width=320, height=240, frames=140, motion="smooth", seed=3,
                                 kidnap=(60, 15))).data


def _subset(data: InMemorySequence, frames: list[DatasetFrame]) -> InMemorySequence:
    return InMemorySequence(data.camera, data.groundtruth, frames)


def test_run_builds_saves_and_reloads_a_map(smooth: InMemorySequence, tmp_path: Path) -> None:
    reloc = open_keyframe_map(smooth.camera, INLINE)
    run = run_frontend(smooth, FrontendConfig(), progress=False, relocaliser=reloc)
    path = tmp_path / "room.map"
    finish_keyframe_map(run, reloc, path)
    summary = summarise(run, smooth.groundtruth)
    assert summary["keyframe_map"]["keyframes"] >= 4
    assert summary["keyframe_map"]["points"] > 100
    assert summary["relocalisations"] == 0 and summary["loops_closed"] == 0
    assert summary["ate_corrected_rmse_m"] is None  # no loop: nothing corrected
    # the saved map relocalises a frame of the run near the EKF's own pose of it
    loaded = KeyframeRelocaliser(smooth.camera, INLINE, map_file=path)
    assert loaded.can_relocalise()
    for i in (30, 75, 110):
        f = smooth.frames[i]
        result = loaded.relocalise(f.gray, f.timestamp_s)
        assert result is not None
        ekf = run.estimates[i].T_w_c
        depth = np.median([np.linalg.norm(s.point_w - ekf[:3, 3]) for s in result.seeds])
        # measured: 0.3-0.6 % of the scene depth (map units)
        assert np.linalg.norm(result.T_w_c[:3, 3] - ekf[:3, 3]) < 0.02 * depth
    loaded.close()


def test_the_map_in_its_worker_process(smooth: InMemorySequence) -> None:
    config = dataclasses.replace(INLINE, worker="process")
    reloc = open_keyframe_map(smooth.camera, config)
    assert reloc.mode == "process"
    data = _subset(smooth, smooth.frames[:60])
    run = run_frontend(data, FrontendConfig(), progress=False, relocaliser=reloc)
    f = smooth.frames[45]
    result = reloc.relocalise(f.gray, f.timestamp_s)
    finish_keyframe_map(run, reloc)
    assert result is not None
    assert run.keyframe_map is not None and run.keyframe_map["mode"] == "process"
    assert run.keyframe_map["keyframes_added"] >= 3 and run.keyframe_map["add_errors"] == 0
    assert run.map_arrays is not None and len(run.map_arrays["kf_id"]) >= 3


def test_blackout_is_relocalised_without_a_new_map(smooth: InMemorySequence) -> None:
    black = np.zeros_like(smooth.frames[0].gray)
    frames = [DatasetFrame(f.index, f.timestamp_s, black if 60 <= f.index < 75 else f.gray, None,
                    f.source) for f in smooth.frames]
    reloc = open_keyframe_map(smooth.camera, INLINE)
    run = run_frontend(_subset(smooth, frames), FrontendConfig(), progress=False,
                       relocaliser=reloc)
    finish_keyframe_map(run, reloc)
    assert run.relocalisations >= 1
    assert run.reinitialisations == 0
    relocalised = [e.frame_index for e in run.estimates if e.relocalised]
    assert relocalised and relocalised[0] < 75 + 10


def test_keyframe_map_switches() -> None:
    def args(**kw: object) -> argparse.Namespace:
        base = {"keyframe_map": None, "save_map": None, "load_map": None}
        return argparse.Namespace(**{**base, **kw})

    on = Config()
    off = dataclasses.replace(on, keyframe_map=dataclasses.replace(on.keyframe_map,
                                                                   enabled=False))
    assert keyframe_map_enabled(args(), on) is on.keyframe_map.enabled
    assert keyframe_map_enabled(args(), off) is False
    assert keyframe_map_enabled(args(save_map="m.map"), off) is True
    assert keyframe_map_enabled(args(keyframe_map=True), off) is True
    assert keyframe_map_enabled(args(keyframe_map=False), on) is False
    with pytest.raises(ValueError, match="need the keyframe map"):
        keyframe_map_enabled(args(keyframe_map=False, load_map="m.map"), on)


def test_a_broken_map_never_stops_the_front_end(smooth: InMemorySequence) -> None:
    reloc = open_keyframe_map(smooth.camera, INLINE)

    def broken(*_: object) -> None:
        raise RuntimeError("simulated bug in the map")

    reloc._engine.add = broken  # type: ignore[method-assign]
    run = run_frontend(_subset(smooth, smooth.frames[:30]), FrontendConfig(), progress=False,
                       relocaliser=reloc)
    assert len(run.estimates) == 30
    assert reloc.failed is not None and "simulated bug" in reloc.failed
    assert not reloc.can_relocalise()
    finish_keyframe_map(run, reloc)
    assert run.map_arrays is None


def test_loops_of_a_loaded_map_do_not_correct_this_run() -> None:
    """``--load-map``: the loaded map's keyframes carry corrections (here +1 m in x) from
    the run that built it; they must not move this run's frames. Without a loop closed in
    this run nothing is corrected; with one, only this run's keyframes (identity
    corrections here) are used."""
    from types import SimpleNamespace

    from monoslam.filters.sim3 import Sim3
    from monoslam.tools.offline import OfflineRun, corrected_trajectories

    camera = generate(SynthOptions(width=64, height=48, frames=2, seed=0)).camera
    estimates = [SimpleNamespace(timestamp=float(t), T_w_c=np.eye(4), n_features_in_state=5)
                 for t in range(3)]
    moved = np.eye(4)
    moved[0, 3] = 1.0
    arrays = {
        "kf_id": np.array([0, 1, 2, 3]),
        "kf_timestamp_s": np.array([0.0, 2.0, 0.5, 1.5]),
        "kf_sim3": np.array([Sim3.from_pose(T).to_array() for T in (moved, moved,
                                                                      np.eye(4), np.eye(4))]),
        "kf_T_w_c_ekf": np.stack([np.eye(4)] * 4),
        "loop_old": np.array([0]),
    }
    summary = {"loops_closed": 0, "keyframes_loaded": 2, "first_run_kf_id": 2}
    run = OfflineRun(estimates=estimates, camera=camera,  # type: ignore[arg-type]
                     keyframe_map=summary, map_arrays=arrays)
    assert corrected_trajectories(run) == {}
    run.keyframe_map = dict(summary, loops_closed=1)
    out = corrected_trajectories(run)
    assert set(out) == {"loop"}
    np.testing.assert_allclose(out["loop"].positions_w, 0.0, atol=1e-12)
    # all the map's keyframes would move the frames by up to 1 m (what was reported)
    from monoslam.backends.mapping.offline import corrected_poses

    assert np.abs(corrected_poses(estimates, arrays)[:, 0, 3]).max() > 0.5  # type: ignore[arg-type]


def test_a_kidnap_to_a_place_seen_before_is_relocalised(kidnapped: InMemorySequence) -> None:
    from monoslam.tools.bench.keyframe_map import dark_span, relocalisation_error

    assert dark_span(kidnapped.frames) == (60, 74)
    reloc = open_keyframe_map(kidnapped.camera, INLINE)
    run = run_frontend(kidnapped, FrontendConfig(), progress=False, relocaliser=reloc)
    finish_keyframe_map(run, reloc)
    back = relocalisation_error(run, kidnapped.groundtruth, 60, 74)
    assert run.reinitialisations == 0
    assert back["relocalised_frame"] is not None and back["frames_after_light"] <= 15, back
    # the target is 2 cm at 640x480 (measured there: 14 mm, 0.28 degrees); at
    # 320x240 measured: relocalised on the first lit frame, 12 mm, 0.15 degrees
    assert back["position_error_m"] < 0.03 and back["rotation_error_deg"] < 1.0, back


def test_a_kidnap_is_relocalised_by_the_one_query_of_a_lost_filter(
        kidnapped: InMemorySequence) -> None:
    """Not resumed after the dark (``health.resume_after_dark`` off), the filter is lost and
    asks the map on the first lit frame only (``relocalisation.queries`` 1): a place mapped
    before is recognised there, so no new map is started."""
    from monoslam.tools.bench.keyframe_map import relocalisation_error

    base = FrontendConfig()
    assert base.relocalisation.queries == 1
    frontend = dataclasses.replace(
        base, health=dataclasses.replace(base.health, resume_after_dark=False))
    reloc = open_keyframe_map(kidnapped.camera, INLINE)
    run = run_frontend(kidnapped, frontend, progress=False, relocaliser=reloc)
    finish_keyframe_map(run, reloc)
    back = relocalisation_error(run, kidnapped.groundtruth, 60, 74)
    assert run.reinitialisations == 0 and run.relocalisations >= 1
    assert back["relocalised_frame"] == 75, back
    assert back["position_error_m"] < 0.03 and back["rotation_error_deg"] < 1.0, back


def test_pose_alignment_recovers_a_similarity_from_poses() -> None:
    from monoslam.filters.geometry import quat_to_rotmat
    from monoslam.tools.bench.keyframe_map import pose_alignment

    rng = np.random.default_rng(4)
    gt = np.tile(np.eye(4), (20, 1, 1))
    for T in gt:
        q = rng.normal(size=4)
        T[:3, :3] = quat_to_rotmat(q / np.linalg.norm(q))
        T[:3, 3] = rng.normal(size=3)
    q = rng.normal(size=4)
    R, s, t = quat_to_rotmat(q / np.linalg.norm(q)), 2.5, rng.normal(size=3)
    est = gt.copy()  # est = the inverse similarity applied to the truth
    est[:, :3, :3] = np.einsum("ij,njk->nik", R.T, gt[:, :3, :3])
    est[:, :3, 3] = (gt[:, :3, 3] - t) @ R / s
    scale, R_fit, t_fit = pose_alignment(est, gt)
    assert scale == pytest.approx(s) and np.allclose(R_fit, R) and np.allclose(t_fit, t)


def test_a_new_map_that_recognises_the_old_one_is_merged_into_it(
        kidnapped: InMemorySequence) -> None:
    """No relocalisation time (timeout 0): after the kidnap back the front end starts a new
    map at once; its keyframes recognise the old map and are merged into it
    (backends/mapping/reanchor.py), so the corrected trajectory puts the new map's frames in the
    old frame. Measured at 320x240: merged at frame 110; corrected ATE 24 mm against the
    EKF's 93 mm (two frames, one alignment); without re-anchoring nothing is corrected."""
    from monoslam.filters.relocalisation import RelocalisationConfig

    base = FrontendConfig()
    # a kidnap: the filter lost in the dark is not resumed (health.resume_after_dark).
    # The single-frame start: with the multi-view start the new map's keyframes begin at
    # its start on frame 80, and the revisit (frames 75-120) holds one keyframe fewer than
    # the two agreeing anchors of a merge need here (no merge; README, known limitations)
    frontend = dataclasses.replace(
        base, relocalisation=RelocalisationConfig(timeout_s=0.0),
        health=dataclasses.replace(base.health, resume_after_dark=False),
        multiview_start=dataclasses.replace(base.multiview_start, enabled=False))
    out = {}
    for reanchor in (True, False):
        config = dataclasses.replace(INLINE, loops=dataclasses.replace(INLINE.loops,
                                                                       reanchor=reanchor))
        reloc = open_keyframe_map(kidnapped.camera, config)
        run = run_frontend(kidnapped, frontend, progress=False, relocaliser=reloc)
        finish_keyframe_map(run, reloc)
        assert run.reinitialisations >= 1 and run.relocalisations == 0
        assert run.map_arrays is not None
        out[reanchor] = (summarise(run, kidnapped.groundtruth),
                         set(run.map_arrays["kf_segment"].tolist()))
    merged, segments = out[True]
    assert merged["reanchors"] == 1 and segments == {0}
    (old_frame, new_frame), = merged["keyframe_map"]["reanchor_frames"]
    assert old_frame < 60 <= 75 <= new_frame
    assert merged["ate_corrected_rmse_m"] < 0.5 * merged["ate_rmse_m"]
    apart, segments = out[False]
    assert apart["reanchors"] == 0 and len(segments) == 2
    assert apart["ate_corrected_rmse_m"] is None


def test_the_dark_bench_table_shows_both_runs() -> None:
    from monoslam.tools.bench.keyframe_map import format_bench

    lit = {"reinitialisations": 0, "relocalised_frame": 130, "frames_after_light": 0,
           "position_error_m": 0.0141, "rotation_error_deg": 0.28, "ate_rmse_m": 0.0156,
           "ate_percent_of_path": 0.77, "reanchors": 0, "ate_corrected_rmse_m": None,
           "tracked_fraction": 0.97, "frames_scored": 240, "state_at_end": "tracking",
           "alignment_frames": [40, 99], "reinitialised_before_dark_at": 40,
           "lost_frame": 101, "tracking_error_before_dark_m": 0.0052}
    lost = dict(lit, reinitialisations=3, relocalised_frame=None, frames_after_light=None,
                position_error_m=None, rotation_error_deg=None, ate_rmse_m=None,
                tracked_fraction=0.63, frames_scored=180, state_at_end="lost",
                reinitialised_before_dark_at=None, lost_frame=109,
                tracking_error_before_dark_m=None)
    lines = format_bench({"dark": {"dark_frames": [100, 129], "off": lost,
                                   "map": lit}}).splitlines()
    assert "first lit frame 130" in lines[0]
    assert lines[1].split(" | ")[:4] == ["  map off", "109", "3", "None"]
    assert lines[1].split(" | ")[-3:] == ["0.63", "180", "lost (LOST AT THE END)"]
    assert lines[2].split(" | ")[0] == "  map on "
    assert lines[2].split(" | ")[1:9] == ["101", "0", "130", "0", "5.2", "14.1", "0.28",
                                          "15.6"]
    assert lines[2].split(" | ")[-3:] == ["0.97", "240", "tracking"]
    assert "re-initialised at frame 40" in lines[3] and "frames 40..99" in lines[3]


def test_dark_span_needs_a_lit_frame_after_the_dark() -> None:
    from monoslam.tools.bench.keyframe_map import dark_span

    def frames(*lit: bool) -> list[Any]:
        return [SimpleNamespace(gray=np.full((4, 4), 9 if on else 0, np.uint8))
                for on in lit]

    assert dark_span(frames(True, False, False, True)) == (1, 2)
    with pytest.raises(ValueError, match="no lit frame follows"):
        dark_span(frames(True, True, False, False))  # --max-frames cut at the dark
    with pytest.raises(ValueError, match="not contiguous"):
        dark_span(frames(True, False, True, False, True))


def test_the_relocalisation_error_is_aligned_on_the_map_in_use_before_the_dark() -> None:
    """A re-initialisation before the dark starts a new EKF map in a frame of its own:
    the alignment is fitted on that map's frames only (fitted across both, the error of a
    perfect relocalisation here would be metres)."""
    from monoslam.tools.bench.keyframe_map import relocalisation_error

    stamps = np.arange(40) / 30.0
    gt_T = np.tile(np.eye(4), (40, 1, 1))
    gt_T[:, 0, 3] = np.linspace(0.0, 1.0, 40)
    gt_T[:, 1, 3] = 0.2 * np.sin(np.linspace(0.0, 3.0, 40))
    gt = SimpleNamespace(stamps_s=stamps, poses=lambda: gt_T)
    estimates = []
    for k in range(40):
        T = gt_T[k].copy()
        if k >= 10:  # the map restarted at frame 10: another frame, twice the scale
            T[:3, 3] = 2.0 * T[:3, 3] + np.array([5.0, -3.0, 1.0])
        estimates.append(SimpleNamespace(timestamp=stamps[k], frame_index=k, T_w_c=T,
                                         n_features_in_state=12, multiview_start=False,
                                         reinitialised=k in (0, 10),  # 0: the first map
                                         relocalised=k == 35,
                                         # lost on frame 9, before the new map
                                         state=(TrackingState.LOST if 26 <= k < 35 or k == 9
                                                else TrackingState.TRACKING)))
    out = relocalisation_error(SimpleNamespace(estimates=estimates), gt, 25, 34)
    assert out["reinitialised_before_dark_at"] == 10 and out["alignment_frames"] == [10, 24]
    assert out["relocalised_frame"] == 35 and out["frames_after_light"] == 0
    assert out["position_error_m"] < 1e-9 and out["rotation_error_deg"] < 1e-6
    assert out["lost_frame"] == 26 and out["lost_after"] == 1
    assert out["tracking_error_before_dark_m"] < 1e-9


def test_a_multi_view_start_before_the_dark_is_not_a_restart() -> None:
    """The first start and a multi-view start replacing its provisional map are not
    re-initialisations; a new map after a lost frame is (and its own multi-view start is
    not another), and the dark run's alignment starts there."""
    from monoslam.tools.bench.keyframe_map import alignment_estimates, reinitialisations_before

    def estimate(i: int, state: TrackingState, restart: bool = False,
                 multiview: bool = False) -> Any:
        return SimpleNamespace(frame_index=i, state=state, reinitialised=restart,
                               multiview_start=multiview,
                               n_features_in_state=0 if state == TrackingState.LOST else 9)

    T, L = TrackingState.TRACKING, TrackingState.LOST
    run = [estimate(0, T, True), estimate(1, T), estimate(2, T, True, True),
           estimate(3, T), estimate(4, L), estimate(5, T, True),  # a new map after a loss
           estimate(6, T), estimate(7, T, True, True), estimate(8, T)]
    assert reinitialisations_before(run, 9) == [5]
    assert reinitialisations_before(run, 5) == []
    assert [e.frame_index for e in alignment_estimates(run, 5)] == [0, 1, 2, 3]
    assert [e.frame_index for e in alignment_estimates(run, 9)] == [5, 6, 7, 8]
