"""Rerun recordings of offline work, read back with Rerun's own reader
(``rerun.chunk.RrdReader``): the entity tree of ``monoslam run --rerun`` (one pose per
processed frame, the map at its rate, the aligned ground truth and per-frame error) and of
``monoslam compare --rerun``; the covariance geometry the drawing uses."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from monoslam.filters.estimate import Estimate, FeatureReport, TrackingState
from monoslam.filters.geometry import quat_to_rotmat, rotvec_to_quat
from monoslam.service.trajectory import Trajectory

pytest.importorskip("rerun")

from monoslam.tools.io.rerun_log.records import (
    ellipse_polylines,
    ellipsoids,
    nis_per_measurement,
)
from monoslam.tools.io.rerun_log.sinks import rows_by_entity


def _static_entities(path: Path) -> set[str]:
    from monoslam.tools.io.rerun_log.sinks import read_recording

    return {c.entity_path for c in read_recording(path).stream() if c.is_static}


def test_ellipsoids_reproduce_the_covariance(rng: np.random.Generator) -> None:
    R = quat_to_rotmat(rotvec_to_quat(rng.normal(size=(5, 3))))
    sig = rng.uniform(0.01, 2.0, size=(5, 3))
    cov = R @ (sig[:, :, None] ** 2 * np.eye(3)) @ np.swapaxes(R, 1, 2)
    half, q_xyzw = ellipsoids(cov, n_sigma=3.0)
    R_q = quat_to_rotmat(q_xyzw[:, [3, 0, 1, 2]])
    rebuilt = R_q @ ((half[:, :, None] / 3.0) ** 2 * np.eye(3)) @ np.swapaxes(R_q, 1, 2)
    assert rebuilt == pytest.approx(cov, rel=1e-9, abs=1e-12)
    assert np.sort(half, axis=1) == pytest.approx(np.sort(3.0 * sig, axis=1))
    bad = np.full((1, 3, 3), np.nan)
    assert ellipsoids(bad)[0] == pytest.approx(np.zeros((1, 3)))


def test_ellipse_polylines_lie_on_the_3_sigma_contour() -> None:
    S = np.array([[[4.0, 1.5], [1.5, 2.0]], [[9.0, 0.0], [0.0, 1.0]]])
    c = np.array([[100.0, 50.0], [10.0, 20.0]])
    lines = ellipse_polylines(c, S, n_sigma=3.0, n_points=17)
    assert lines.shape == (2, 17, 2)
    for k in range(2):
        d = lines[k] - c[k]
        m = np.einsum("ti,ij,tj->t", d, np.linalg.inv(S[k]), d)
        assert m == pytest.approx(np.full(17, 9.0))


def _estimate(features: tuple[FeatureReport, ...]) -> Estimate:
    return Estimate(0.0, 0, np.eye(4), np.eye(6), np.zeros(3), np.zeros(3),
                    TrackingState.TRACKING, features)


def test_nis_is_the_mean_over_inliers() -> None:
    S = np.diag([4.0, 1.0])
    inlier = FeatureReport(1, np.zeros(3), np.eye(3), "xyz", uv_predicted=np.zeros(2), S=S,
                           uv_measured=np.array([2.0, 1.0]), matched=True)  # 1 + 1 = 2
    other = FeatureReport(2, np.zeros(3), np.eye(3), "xyz", uv_predicted=np.zeros(2), S=S,
                          uv_measured=np.array([4.0, 0.0]), matched=True)  # 4
    rejected = FeatureReport(3, np.zeros(3), np.eye(3), "xyz", uv_predicted=np.zeros(2), S=S,
                             uv_measured=np.array([40.0, 0.0]), matched=False)
    assert nis_per_measurement(_estimate((inlier, other, rejected))) == pytest.approx(3.0)
    assert nis_per_measurement(_estimate((rejected,))) is None


@pytest.mark.timeout(120)
def test_offline_run_recording(tmp_path: Path) -> None:
    from monoslam.filters.config import FrontendConfig
    from monoslam.tools.io.dataset_base import InMemorySequence
    from monoslam.tools.io.evaluation import evaluate
    from monoslam.tools.io.rerun_log.offline import OfflineRecorder
    from monoslam.tools.io.synth import SynthOptions, generate
    from monoslam.tools.offline import run_frontend

    synth = generate(SynthOptions(width=320, height=240, frames=24, seed=1, supersample=1))
    seq = InMemorySequence.from_rendered(synth)
    path = tmp_path / "run.rrd"
    recorder = OfflineRecorder(str(path), seq.camera, map_every=4)
    run = run_frontend(seq, FrontendConfig(), progress=False, on_estimate=recorder)
    out = recorder.finish(seq.groundtruth)
    # the recording holds each frame's pose as it was published (a multi-view start's
    # reconstruction replaces the first frames' poses in the run afterwards)
    started = run.started_as_published()
    assert len(started) >= 20 and out["aligned"]
    published = Trajectory.from_poses(np.array([e.timestamp for e in started]),
                                      np.stack([e.T_w_c for e in started]))
    assert out["ate_rmse_m"] == pytest.approx(
        evaluate(seq.groundtruth, published, align="sim3").ate_rmse_m)

    rows = rows_by_entity(path)
    n = len(started)
    assert rows["/world/cam0/camera"] == n  # one pose per processed frame
    assert rows["/world/cam0/position_cov"] == n
    assert rows["/world/cam0/camera/image"] == len(run.estimates)  # every frame's image
    assert rows["/world/cam0/camera/image/features/ellipses"] == n
    assert rows["/plots/cam0/features/measured"] == n
    assert rows["/plots/cam0/nis"] >= n - 2  # frames without inliers have none
    expected_maps = sum(1 for i, e in enumerate(run.estimates)
                        if e.n_features_in_state > 0 and i % 4 == 0)
    assert rows["/world/cam0/map/inverse_depth"] == expected_maps
    assert rows["/world/cam0/map/xyz/cov"] == expected_maps
    assert rows["/plots/cam0/error_m"] == evaluate(seq.groundtruth, run.trajectory).n_associated
    assert rows["/world/cam0/trajectory"] >= n // 5
    static = _static_entities(path)
    assert {"/world", "/world/cam0/camera/image", "/world/cam0/groundtruth"} <= static


def test_ground_truth_is_mapped_into_the_filters_world(rng: np.random.Generator) -> None:
    from monoslam.tools.io.evaluation import Alignment
    from monoslam.tools.io.rerun_log.offline import _inverse_alignment

    R = quat_to_rotmat(rotvec_to_quat(rng.normal(size=3)))
    a = Alignment(R, rng.normal(size=3), 2.5)
    p_est = rng.normal(size=(10, 3))
    assert _inverse_alignment(a, a.apply_positions(p_est)) == pytest.approx(p_est)


def test_comparison_recording(tmp_path: Path, rng: np.random.Generator) -> None:
    from monoslam.tools.io.rerun_log.offline import record_comparison

    t = np.arange(30) / 30.0
    p_gt = np.c_[np.sin(t), 0.3 * t, np.cos(t)]
    q = np.tile([1.0, 0.0, 0.0, 0.0], (30, 1))
    gt = Trajectory(t, p_gt, q)
    R = quat_to_rotmat(rotvec_to_quat(np.array([0.1, 0.2, -0.3])))
    ekf = Trajectory(t, 0.5 * p_gt @ R.T + 1.0, q)  # a similarity of the truth
    noisy = Trajectory(t, p_gt + rng.normal(scale=0.01, size=p_gt.shape), q)
    path = tmp_path / "compare.rrd"
    done = record_comparison(str(path), {"ekf": ekf, "isam2": noisy, "batch": noisy}, gt)
    assert done == ["ekf", "isam2", "batch"]
    rows = rows_by_entity(path)
    for method in done:
        assert rows[f"/plots/cam0/error_m/{method}"] == 30
    assert {f"/world/cam0/{m}" for m in (*done, "groundtruth")} <= _static_entities(path)


def test_map_overlay_projects_the_points_in_view(rng: np.random.Generator) -> None:
    from monoslam.filters.camera import CameraModel
    from monoslam.filters.geometry import pose_matrix
    from monoslam.tools.io.rerun_log.records import MapRecord, overlay_from_map

    camera = CameraModel(320, 240, 250.0, 240.0, 159.5, 119.5,
                         distortion_model="radtan", distortion=(-0.1, 0.01, 0.0, 0.0))
    T = pose_matrix(np.array([0.1, -0.2, 0.3]), rotvec_to_quat(np.array([0.05, -0.1, 0.02])))
    p_c = np.array([[0.1, 0.05, 2.0], [-0.3, 0.2, 1.5], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0]])
    p_w = p_c @ T[:3, :3].T + T[:3, 3]
    A = rng.normal(scale=0.02, size=(4, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2)
    m = MapRecord(3, 0.1, np.arange(4), p_w, cov, np.array([False, True, False, False]),
                  np.array(["matched", "missed", "matched", "matched"], dtype=object))
    o = overlay_from_map(m, T, camera)
    assert list(o.ids) == [0, 1]  # behind the camera / outside the image: left out
    assert o.uv_predicted == pytest.approx(camera.project(p_c[:2])[0])
    assert list(o.status) == ["matched", "missed"] and list(o.inverse_depth) == [False, True]
    assert np.isnan(o.S).all()  # no search ellipses without cross-covariances


def test_outputs_are_checked_and_a_missing_sdk_is_named(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from monoslam.tools.io.rerun_log.logger import import_rerun
    from monoslam.tools.io.rerun_log.sinks import Outputs

    with pytest.raises(ValueError, match="no Rerun output"):
        Outputs().validate()
    with pytest.raises(ValueError, match="folder does not exist"):
        Outputs(save=str(tmp_path / "missing" / "x.rrd")).validate()
    with pytest.raises(ValueError, match="both 9090"):
        Outputs(web=True, web_port=9090, grpc_port=9090).validate()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith("linux"):
        with pytest.raises(RuntimeError, match="no display"):
            Outputs(spawn=True).validate()
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    with pytest.raises(RuntimeError, match=r"monoslam\[viewer\]"):
        import_rerun()


def test_relocalisations_and_reinitialisations_are_marked(tmp_path: Path) -> None:
    from monoslam.tools.io.rerun_log.logger import RerunLogger
    from monoslam.tools.io.rerun_log.records import pose_from_estimate
    from monoslam.tools.io.rerun_log.sinks import Outputs, open_recording

    path = tmp_path / "events.rrd"
    recording = open_recording(Outputs(save=str(path)))
    logger = RerunLogger(recording.stream)
    flags = [dict(reinitialised=True), dict(reinitialised=True, multiview_start=True),
             dict(relocalised=True), {}, dict(reinitialised=True)]
    for i, flag in enumerate(flags):
        T = np.eye(4)
        T[0, 3] = 0.1 * i
        logger.pose("cam0", pose_from_estimate(Estimate(
            0.1 * i, i, T, np.eye(6), np.zeros(3), np.zeros(3), TrackingState.TRACKING,
            **flag)))  # type: ignore[arg-type]
    recording.close()
    rows = rows_by_entity(path)
    assert rows["/world/cam0/camera"] == 5
    assert rows["/world/cam0/events/relocalised"] == 1
    assert rows["/world/cam0/events/reinitialised"] == 1  # the first start is no event
    assert rows["/world/cam0/events/multiview_start"] == 1  # nor a re-initialisation
