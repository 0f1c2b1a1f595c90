"""The whole front end on rendered synthetic sequences with exact ground truth.

Sequences are rendered at 320x240 (4x fewer pixels than the default, same field of view)
to keep the suite fast; each is rendered once per test process (tests/renders.py), and a
default-configuration run that several tests read is made once per module.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import cv2
import numpy as np
import pytest
from monoslam.filters.config import FrontendConfig
from monoslam.filters.estimate import Estimate, TrackingState
from monoslam.filters.frame import predict_frame
from monoslam.filters.frontend import FrameRejected, Frontend
from monoslam.filters.inverse_depth import FeatureInitConfig
from monoslam.filters.iterated import IteratedConfig
from monoslam.filters.klt import KltConfig
from monoslam.filters.measurement import innovation_covariances
from monoslam.filters.noise_adaptation import NoiseAdaptationConfig
from monoslam.filters.relocalisation import MapSeed, Relocalisation, RelocalisationConfig
from monoslam.filters.target import TargetSpec
from monoslam.tools.io.dataset_base import InMemorySequence
from monoslam.tools.io.evaluation import evaluate
from monoslam.tools.io.synth import SyntheticSequence, SynthOptions
from monoslam.tools.offline import OfflineRun, run_frontend, summarise
from threadpoolctl import threadpool_limits

from tests.renders import rendered


def _render(options: SynthOptions) -> tuple[InMemorySequence, SyntheticSequence]:
    r = rendered(options)
    return r.data, r.sequence


@pytest.fixture(scope="module")
def smooth_rendered() -> tuple[InMemorySequence, SyntheticSequence]:
    return _render(SynthOptions(width=320, height=240, frames=300, motion="smooth", seed=3))


@pytest.fixture(scope="module")
def smooth(smooth_rendered: tuple[InMemorySequence, SyntheticSequence]) -> InMemorySequence:
    return smooth_rendered[0]


@pytest.fixture(scope="module")
def smooth_run(smooth: InMemorySequence) -> Callable[[int], OfflineRun]:
    """Front-end seed -> the default configuration's run over ``smooth``."""
    return functools.cache(
        lambda seed: run_frontend(smooth, FrontendConfig(), progress=False, seed=seed))


@pytest.fixture(scope="module")
def disturbance() -> InMemorySequence:
    return _render(SynthOptions(width=320, height=240, frames=200, motion="disturbance",
                                seed=3))[0]


@pytest.fixture(scope="module")
def disturbance_run(disturbance: InMemorySequence) -> OfflineRun:
    """The default configuration's run over ``disturbance`` (front-end seed 0)."""
    return run_frontend(disturbance, FrontendConfig(), progress=False)


@pytest.fixture(scope="module")
def with_target() -> tuple[InMemorySequence, TargetSpec]:
    data, seq = _render(SynthOptions(width=320, height=240, frames=150, motion="smooth",
                                     seed=3, target=True))
    assert seq.target is not None
    return data, TargetSpec.from_mapping(seq.target.to_mapping())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smooth_sequence_within_a_percent_of_path(smooth: InMemorySequence, smooth_run,
                                                  seed: int) -> None:
    """Front-end seeds 0-2 (RANSAC hypotheses, detection boxes): ATE measured 0.38, 0.36,
    0.33 % of the path, 24.9-25.4 features measured per frame."""
    run = smooth_run(seed)
    summary = summarise(run, smooth.groundtruth)
    assert summary["frames"] == 300
    assert summary["lost_frames"] == 0 and summary["reinitialisations"] == 0
    # Only the start-up frames (before the health monitor has seen enough matches) are
    # not 'tracking'.
    assert summary["tracked_fraction"] >= 0.98
    assert summary["ate_percent_of_path"] <= 0.9
    assert summary["features_measured_mean"] >= 20
    # the innovation statistics of tools/innovations, from the run's own reports: the
    # default 1 px is pessimistic on rendered frames (NIS far below 2)
    assert 0 < summary["inlier_nis_mean"] < 0.5
    assert summary["innovation_lag1_pairs"] > 1000


def test_noise_free_run_converges_to_truth(smooth: InMemorySequence, smooth_run) -> None:
    """The images are noise-free: once the map has converged (last third of the run) the
    Sim(3)-aligned camera is within 0.5% of the path length of the truth (measured 0.25 %,
    0.22-0.26 % over front-end seeds 0-3)."""
    run = smooth_run(0)
    result = evaluate(smooth.groundtruth, run.trajectory, align="sim3")
    late = result.stamps_s >= result.stamps_s[0] + (2 / 3) * (
        result.stamps_s[-1] - result.stamps_s[0]
    )
    late_rmse = float(np.sqrt(np.mean(result.ate_errors_m[late] ** 2)))
    assert late_rmse <= 0.005 * result.gt_path_length_m


def test_target_start_gives_metric_scale(
    with_target: tuple[InMemorySequence, TargetSpec],
) -> None:
    data, target = with_target
    run = run_frontend(data, FrontendConfig(), target=target, progress=False)
    assert run.estimates[0].n_features_in_state > 0, "target not found in the first frame"
    sim3 = evaluate(data.groundtruth, run.trajectory, align="sim3")
    se3 = evaluate(data.groundtruth, run.trajectory, align="se3")
    # measured (front-end seeds 0-2): scale off by 0.6-0.9 %, SE(3) ATE 3.6 mm = 0.42 %
    # of the path, first pose 2.7 mm from the truth
    assert abs(sim3.scale - 1.0) <= 0.02
    assert se3.ate_rmse <= 0.01 * se3.gt_path_length_m
    # The first pose comes from PnP on the target: it is metric from frame 0.
    first_error = np.linalg.norm(run.estimates[0].T_w_c[:3, 3] - data.groundtruth.positions_w[0])
    assert first_error < 0.008


def test_bad_frames_are_rejected_and_change_nothing(smooth: InMemorySequence) -> None:
    fe = Frontend(smooth.camera, FrontendConfig())
    frames = smooth.frames
    for f in frames[:5]:
        fe.process(f.gray, f.timestamp_s, f.index)
    assert fe.state is not None
    x_before = fe.state.x.copy()
    with pytest.raises(FrameRejected, match="camera is 320x240"):
        fe.process(np.zeros((10, 10), np.uint8), frames[5].timestamp_s, 5)
    with pytest.raises(FrameRejected, match="uint8"):
        fe.process(frames[5].gray.astype(np.float32), frames[5].timestamp_s, 5)
    with pytest.raises(FrameRejected, match="not after"):
        fe.process(frames[5].gray, frames[4].timestamp_s, 5)
    np.testing.assert_array_equal(fe.state.x, x_before)
    # and the run continues normally afterwards
    e = fe.process(frames[5].gray, frames[5].timestamp_s, 5)
    assert e.n_measured > 10


@pytest.mark.parametrize("per_feature", [True, False])
def test_per_feature_noise_reaches_the_state_and_the_gates(smooth: InMemorySequence,
                                                           per_feature: bool) -> None:
    """``noise.adaptation: residuals`` with ``per_feature``: after 40 rendered frames the features
    of the state carry ratios of their own (measured 0.39-0.79 of the frame-wide std, which
    is still falling from 1 px; the clean features sit at the 0.05 px floor),
    and the next frame's gates are H P H^T + (sigma * ratio_i)^2 I; without it every
    ratio is 1."""
    config = dataclasses.replace(FrontendConfig(), noise=NoiseAdaptationConfig(
        adaptation="residuals", per_feature=per_feature))
    fe = Frontend(smooth.camera, config)
    for f in smooth.frames[:40]:
        fe.process(f.gray, f.timestamp_s, f.index)
    assert fe.store is not None and fe.pixel_noise is not None
    state = fe.store.state
    ids = np.array(state.feature_ids())
    ratios = state.pixel_noise_ratios(ids)
    if not per_feature:
        np.testing.assert_array_equal(ratios, np.ones(ids.size))
        return
    assert ratios.min() < 0.9 and ratios.max() > 1.5 * ratios.min(), ratios
    sigma = fe.pixel_noise.sigma_pixel
    frame = predict_frame(fe.store, fe.camera, sigma)
    np.testing.assert_array_equal(frame.pred.noise_ratio, ratios)
    bare = innovation_covariances(state, frame.pred, 0.0)
    np.testing.assert_allclose(frame.S - bare, (sigma * ratios)[:, None, None] ** 2
                               * np.eye(2), rtol=1e-9, atol=1e-12)


def _single_frame_start(config: FrontendConfig) -> FrontendConfig:
    """``config`` with the single-frame start only: a multi-view start flags the frame on
    which it replaces the first map as a re-initialisation, which the tests that count
    the restarts after a loss would count with them."""
    return dataclasses.replace(config, multiview_start=dataclasses.replace(
        config.multiview_start, enabled=False))


def _blindness_off(config: FrontendConfig) -> FrontendConfig:
    """``config`` without the frames-without-information checks (``health.py``): blank
    frames are then only bad frames, lost after ``frames_to_lose`` (those checks are
    tested in tests/test_health_frontend.py)."""
    return dataclasses.replace(config, health=dataclasses.replace(
        config.health, min_contrast=0.0, blind_gate_px=0.0))


def test_blank_frames_report_lost_and_reinitialise(smooth: InMemorySequence) -> None:
    """The ENSTA failure: with nothing to see the filter must not drift silently."""
    config = _blindness_off(FrontendConfig())
    fe = Frontend(smooth.camera, config)
    frames = smooth.frames
    for f in frames[:20]:
        fe.process(f.gray, f.timestamp_s, f.index)
    assert fe.state is not None
    ids_before = set(fe.state.feature_ids())
    blank = np.full_like(frames[0].gray, 128)
    states = []
    t = frames[19].timestamp_s
    for i in range(config.health.frames_to_lose + 5):
        t += 1 / 30
        states.append(fe.process(blank, t, 20 + i).state)
    assert TrackingState.LOST in states
    assert fe.n_reinitialisations >= 1
    # Real images again: it starts over and tracks.
    tail = [fe.process(f.gray, t + (k + 1) / 30, 100 + k).state
            for k, f in enumerate(frames[40:60])]
    assert tail[-1] == TrackingState.TRACKING
    # the restarted map's ids are new: the backend keys landmarks by feature id
    assert fe.state is not None and not ids_before & set(fe.state.feature_ids())


@pytest.mark.parametrize("changes", [
    {"outlier_rejection": "gate"},
    {"outlier_rejection": "jcbb"},
    {"outlier_rejection": "jcbb", "iterated": IteratedConfig(iterations=2)},
    {"features": FeatureInitConfig(method="particles")},
])
def test_other_update_options_also_track(smooth: InMemorySequence, changes: dict) -> None:
    short = InMemorySequence(smooth.camera, smooth.groundtruth, smooth.frames[:120])
    config = dataclasses.replace(FrontendConfig(), **changes)
    summary = summarise(run_frontend(short, config, progress=False), short.groundtruth)
    assert summary["lost_frames"] == 0
    # measured 0.77 (gate), 0.77 (jcbb: these scenes have no outliers, see
    # tests/test_rejection.py for scenes that tell them apart), 0.80 (jcbb iterated),
    # 0.70 % (particles)
    assert summary["ate_percent_of_path"] <= 1.6


def test_klt_recovery_keeps_track_through_jolts(disturbance: InMemorySequence,
                                                disturbance_run: OfflineRun) -> None:
    """Liu et al. 2014: short strong jolts (up to ~40 px per frame) break the constant
    velocity prediction; the KLT-assisted re-prediction keeps the estimate on track."""
    data = disturbance
    with_klt = summarise(disturbance_run, data.groundtruth)
    without = summarise(
        run_frontend(data, dataclasses.replace(FrontendConfig(), klt=KltConfig(enabled=False)),
                     progress=False),
        data.groundtruth,
    )
    assert with_klt["lost_frames"] == 0
    # the summary counts the recoveries (monoslam run --json: klt_recoveries)
    assert with_klt["klt_recoveries"] > 0 and without["klt_recoveries"] == 0
    # measured 0.53 % with KLT, 6.9 % without (front-end seed 0)
    assert with_klt["ate_percent_of_path"] <= 1.0
    assert with_klt["ate_percent_of_path"] < without["ate_percent_of_path"]


def test_motion_impulse_between_reproduces_the_pose() -> None:
    from monoslam.filters.motion import f_cv, impulse_between

    rng = np.random.default_rng(2)
    x_v = np.r_[rng.normal(size=3), 0.9, 0.1, -0.3, 0.2, rng.normal(size=6) * 0.3]
    x_v[3:7] /= np.linalg.norm(x_v[3:7])
    target = f_cv(x_v, 1 / 30, rng.normal(size=6) * 0.5)
    n = impulse_between(x_v, target, 1 / 30)
    reached = f_cv(x_v, 1 / 30, n)
    np.testing.assert_allclose(reached[0:3], target[0:3], atol=1e-12)
    np.testing.assert_allclose(abs(reached[3:7] @ target[3:7]), 1.0, atol=1e-12)


def test_delayed_initialisation_survives_a_changing_map() -> None:
    """Regression: with particles, promotions and deletions in one frame once left the
    prediction used to place new corners stale (KeyError on a deleted feature)."""
    data, _ = _render(SynthOptions(frames=80, motion="fast", seed=1))  # 640x480: failed at 71
    config = dataclasses.replace(FrontendConfig(), features=FeatureInitConfig(method="particles"))
    summary = summarise(run_frontend(data, config, progress=False), data.groundtruth)
    assert summary["frames"] == 80 and summary["lost_frames"] == 0


@pytest.mark.parametrize("changes", [{}, {"features": FeatureInitConfig(method="particles")}])
def test_chaotic_input_never_raises_and_stays_finite(smooth: InMemorySequence,
                                                     changes: dict) -> None:
    """Noise, blank frames, teleports between views and irregular time steps: the front
    end reports lost and restarts as needed, but never raises and never outputs NaN."""
    rng = np.random.default_rng(0)
    frames = smooth.frames
    fe = Frontend(smooth.camera, dataclasses.replace(FrontendConfig(), **changes), seed=1)
    t = 0.0
    for k in range(80):
        kind = int(rng.integers(0, 5))
        if kind == 0:
            img = rng.integers(0, 256, frames[0].gray.shape, dtype=np.uint8)
        elif kind == 1:
            img = np.full_like(frames[0].gray, int(rng.integers(0, 256)))
        elif kind == 2:
            img = frames[int(rng.integers(0, len(frames)))].gray
        else:
            img = frames[k].gray
        t += float(rng.choice([1 / 30, 1e-6, 0.5, 3.0]))
        estimate = fe.process(img, t, k)
        assert np.isfinite(estimate.T_w_c).all() and np.isfinite(estimate.pose_cov_w).all()


def test_searching_for_the_target_is_not_being_lost(
    with_target: tuple[InMemorySequence, TargetSpec],
) -> None:
    """Frames without the target before start-up are 'initialising', never 'lost'."""
    data, target = with_target
    fe = Frontend(data.camera, FrontendConfig(), target=target)
    blank = np.full_like(data.frames[0].gray, 90)
    states = [fe.process(blank, 0.1 * k + 1e-3, k).state for k in range(15)]
    assert set(states) == {TrackingState.INITIALISING}
    assert fe.n_reinitialisations == 0
    first = data.frames[0]
    assert fe.process(first.gray, 2.0, 15).n_features_in_state > 0  # the target starts it


def test_frame_index_is_only_a_label(disturbance: InMemorySequence,
                                     disturbance_run: OfflineRun) -> None:
    """Issue 11: the front end counts its own frames. Indices with holes (dropped frames
    upstream, a publisher's sequence numbers) give exactly the trajectory of contiguous
    ones; on the disturbance sequence that needs KLT recovery from the previous processed
    frame, which the old ``last_seen_frame == frame_index - 1`` switched off at a hole.
    The contiguous trajectory is the first 120 frames of the default run (indices 0, 1,
    ...; the front end is causal, so later frames do not change them)."""
    frames = disturbance.frames[:120]
    assert [f.index for f in frames] == list(range(len(frames)))
    holes = [3 * i + 7 * (i // 10) + 1000 for i in range(len(frames))]
    a = np.array([e.T_w_c[:3, 3] for e in disturbance_run.estimates[:len(frames)]])
    fe = Frontend(disturbance.camera, FrontendConfig())
    with threadpool_limits(limits=1):  # as run_frontend: the same sums in the same order
        estimates = [fe.process(f.gray, f.timestamp_s, label)
                     for f, label in zip(frames, holes)]
    # the frames before a multi-view start get its poses, as run_frontend gives them
    b = np.array([fe.start_poses.get(label, e.T_w_c)[:3, 3]
                  for e, label in zip(estimates, holes)])
    np.testing.assert_array_equal(a, b)
    assert [e.frame_index for e in estimates] == holes and fe.n_processed == len(frames)


class GroundTruthRelocaliser:
    """A fake map for the relocalisation contract (``filters.relocalisation``): it
    recognises every frame that is not black and answers with the rendered sequence's true
    pose and true surface points at corners of the image (so the filter lives in the
    ground-truth frame, metric)."""

    def __init__(self, seq: SyntheticSequence, times_s: np.ndarray) -> None:
        self.seq = seq
        self.times_s = times_s
        self.observed = 0
        self.queries = 0

    def observe(self, gray: np.ndarray, estimate: object) -> None:
        self.observed += 1

    def can_relocalise(self) -> bool:
        return True

    def relocalise(self, gray: np.ndarray, timestamp_s: float) -> Relocalisation | None:
        self.queries += 1
        if gray.max() < 10:
            return None
        i = int(np.argmin(np.abs(self.times_s - timestamp_s)))
        T_w_c = self.seq.pose(i)
        corners = cv2.goodFeaturesToTrack(gray, 30, 0.01, 12, blockSize=5)
        uv = corners.reshape(-1, 2).astype(np.float64)
        points_w = self.seq.point_on_surface(T_w_c, uv)
        seeds = tuple(MapSeed(p, u, 0.01, k) for k, (p, u) in enumerate(zip(points_w, uv)))
        return Relocalisation(T_w_c, 0.01, 0.01, seeds, keyframe_id=i, n_inliers=len(seeds))

    def take_frame_change(self) -> None:
        return None


def _run_with_blackout(data: InMemorySequence, relocaliser: GroundTruthRelocaliser | None,
                       black: range, config: FrontendConfig | None = None
                       ) -> tuple[Frontend, list[Estimate]]:
    fe = Frontend(data.camera, config or FrontendConfig(), relocaliser=relocaliser)
    dark = np.zeros_like(data.frames[0].gray)
    estimates = [fe.process(dark if f.index in black else f.gray, f.timestamp_s, f.index)
                 for f in data.frames]
    return fe, estimates


def test_relocalisation_after_a_blackout_keeps_the_map_frame(
    smooth_rendered: tuple[InMemorySequence, SyntheticSequence],
) -> None:
    """Williams, Klein and Reid 2007 through the ``Relocaliser`` contract: one second of
    black frames (100-129 of 300); the filter is lost, relocalises when the light returns
    instead of starting a new map, and stays in the map's (here the true, metric) frame:
    no alignment is applied to the error."""
    data, seq = smooth_rendered
    black = range(100, 130)
    times = np.array([f.timestamp_s for f in data.frames])
    fake = GroundTruthRelocaliser(seq, times)
    fe, estimates = _run_with_blackout(data, fake, black)
    assert estimates[0].relocalised  # start-up in the (loaded) map
    assert fe.n_reinitialisations == 0 and fe.n_relocalisations == 2
    assert fake.observed == len(data.frames)
    states = [e.state for e in estimates]
    assert TrackingState.LOST in states[100:130]
    back = [e.frame_index for e in estimates if e.relocalised][1]
    assert 130 <= back <= 131
    assert states[-1] == TrackingState.TRACKING
    err_m = np.array([np.linalg.norm(e.T_w_c[:3, 3] - data.groundtruth.positions_w[e.frame_index])
                      for e in estimates])
    after = float(np.sqrt(np.mean(err_m[back:] ** 2)))
    before = float(np.sqrt(np.mean(err_m[:100] ** 2)))
    # measured: 6.2 mm before the blackout, 6.9 mm after it, on a 1.68 m path
    assert before <= 0.015 and after <= 0.015


def test_without_a_relocaliser_a_blackout_means_a_new_map(
    smooth_rendered: tuple[InMemorySequence, SyntheticSequence],
) -> None:
    data, _ = smooth_rendered
    short = InMemorySequence(data.camera, data.groundtruth, data.frames[:160])
    fe, estimates = _run_with_blackout(short, None, range(100, 130),
                                       _blindness_off(FrontendConfig()))
    assert fe.n_reinitialisations >= 1 and fe.n_relocalisations == 0
    assert not any(e.relocalised for e in estimates)


class NeverRecognises:
    """A loaded map that never recognises anything."""

    def __init__(self) -> None:
        self.queries: list[float] = []

    def observe(self, gray: np.ndarray, estimate: object) -> None:
        pass

    def can_relocalise(self) -> bool:
        return True

    def relocalise(self, gray: np.ndarray, timestamp_s: float) -> Relocalisation | None:
        self.queries.append(timestamp_s)
        return None

    def take_frame_change(self) -> None:
        return None


def test_relocalisation_gives_up_after_its_timeout(smooth: InMemorySequence) -> None:
    """At start-up and after a loss (with more queries allowed than the timeout holds) the
    front end asks the map for ``timeout_s`` of frame time, then starts a new map (only the
    one after a loss counts as a re-initialisation)."""
    config = dataclasses.replace(_blindness_off(FrontendConfig()),
                                 relocalisation=RelocalisationConfig(timeout_s=0.5,
                                                                     queries=1000))
    fake = NeverRecognises()
    fe = Frontend(smooth.camera, config, relocaliser=fake)
    frames = smooth.frames
    start = [fe.process(f.gray, f.timestamp_s, f.index) for f in frames[:40]]
    t0 = frames[0].timestamp_s
    assert all(t - t0 <= 0.5 for t in fake.queries) and len(fake.queries) == 16
    first_map = next(e for e in start if e.reinitialised)
    assert first_map.frame_index == 16 and fe.n_reinitialisations == 0
    assert {e.state for e in start[:16]} == {TrackingState.INITIALISING}
    blank = np.full_like(frames[0].gray, 128)
    lost = [fe.process(blank, f.timestamp_s, f.index) for f in frames[40:70]]
    # lost on the 10th bad frame (49); frames 50-64 (0.5 s) ask the map and report lost;
    # frame 65 starts a new map
    assert [e.frame_index for e in lost if e.state == TrackingState.LOST] == list(range(49, 65))
    assert fake.queries[16:] == [f.timestamp_s for f in frames[50:65]]
    assert [e.frame_index for e in lost if e.reinitialised] == [65]
    assert fe.n_reinitialisations == 1 and fe.n_relocalisations == 0


class MappedAfterStart(NeverRecognises):
    """A map of this run that never recognises anything: nothing to relocalise against
    before the first frame is observed."""

    def __init__(self) -> None:
        super().__init__()
        self.observed = 0

    def observe(self, gray: np.ndarray, estimate: object) -> None:
        self.observed += 1

    def can_relocalise(self) -> bool:
        return self.observed > 0


@pytest.mark.parametrize("queries", [1, 3])
def test_lost_in_an_unmapped_place_starts_a_new_map_after_its_queries(
        smooth: InMemorySequence, queries: int) -> None:
    """Lost where the map recognises nothing (a car driving on): the map is asked on the
    next ``queries`` frames and the new map starts on the last of them, well before the
    timeout (3 s, 90 frames here); with one query, on the frame a front end without a map
    starts it, with the same states."""
    frames = smooth.frames
    blank = np.full_like(frames[0].gray, 128)
    config = dataclasses.replace(_single_frame_start(_blindness_off(FrontendConfig())),
                                 relocalisation=RelocalisationConfig(queries=queries))

    def run(relocaliser: NeverRecognises | None) -> tuple[Frontend, list[Estimate]]:
        fe = Frontend(smooth.camera, config, relocaliser=relocaliser)
        out = [fe.process(blank if 40 <= f.index < 70 else f.gray, f.timestamp_s, f.index)
               for f in frames[:120]]
        return fe, out

    fake = MappedAfterStart()
    fe_map, with_map = run(fake)
    fe_none, without = run(None)
    restarts = [e.frame_index for e in with_map if e.reinitialised]
    # lost on the 10th blank frame (49); asked on 50 .. 49 + queries; the new map is lost
    # again on its 10th frame, and the map asked on the next
    assert fake.queries[:queries + 1] == [f.timestamp_s for f in frames[50:50 + queries]] + [
        frames[59 + queries].timestamp_s]
    assert restarts[:2] == [0, 49 + queries]
    assert [e.frame_index for e in with_map[:59] if e.state == TrackingState.LOST] == list(
        range(49, 49 + queries))
    assert fe_map.n_relocalisations == 0 and fe_map.n_reinitialisations >= 1
    if queries == 1:
        assert restarts == [e.frame_index for e in without if e.reinitialised]
        assert [e.state for e in with_map] == [e.state for e in without]
        assert fe_none.n_reinitialisations == fe_map.n_reinitialisations


class EmptyMap(NeverRecognises):
    """A map with no keyframes yet: nothing to relocalise against."""

    def can_relocalise(self) -> bool:
        return False


def test_an_empty_map_is_not_waited_for(smooth: InMemorySequence) -> None:
    """Lost with a relocaliser that holds no keyframes: a new map on the same frame as
    without a relocaliser, not ``timeout_s`` later (the KITTI symptom: 33 lost frames with
    the map vs 5 without it)."""
    frames = smooth.frames
    blank = np.full_like(frames[0].gray, 128)

    def run(relocaliser: NeverRecognises | None) -> tuple[Frontend, list[Estimate]]:
        fe = Frontend(smooth.camera, _single_frame_start(_blindness_off(FrontendConfig())),
                      relocaliser=relocaliser)
        out = [fe.process(blank if 40 <= f.index < 70 else f.gray, f.timestamp_s, f.index)
               for f in frames[:70]]
        return fe, out

    fake = EmptyMap()
    fe_map, with_map = run(fake)
    fe_none, without = run(None)
    restarts = [e.frame_index for e in with_map if e.reinitialised]
    assert restarts == [e.frame_index for e in without if e.reinitialised]
    # lost on the 10th blank frame (49), a new map on the next one (with the 0.5 s
    # timeout and a map that never answers it would be frame 65)
    assert restarts[:2] == [0, 50]
    assert [e.state for e in with_map] == [e.state for e in without]
    assert fake.queries == [] and fe_map.n_reinitialisations == fe_none.n_reinitialisations


class RecordsObserved(EmptyMap):
    """An empty map that keeps the estimates the front end hands it."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[Estimate] = []

    def observe(self, gray: np.ndarray, estimate: object) -> None:
        assert isinstance(estimate, Estimate)
        self.seen.append(estimate)


@pytest.mark.parametrize("max_wait_s", [0.0, 10.0])
def test_the_map_learns_of_every_new_map_around_a_multi_view_start(
        smooth: InMemorySequence, max_wait_s: float) -> None:
    """While a multi-view start is pending the map is not handed the provisional map's
    frames; the restart of that map (the first start, the new map after a loss) reaches
    the map with the next frame it is handed, whether the start completes (its own frame
    is a restart) or expires at once (``max_wait_s`` 0: the provisional map goes on)."""
    frames = smooth.frames
    blank = np.full_like(frames[0].gray, 128)
    base = _blindness_off(FrontendConfig())
    config = dataclasses.replace(base, multiview_start=dataclasses.replace(
        base.multiview_start, max_wait_s=max_wait_s))
    fake = RecordsObserved()
    fe = Frontend(smooth.camera, config, relocaliser=fake)
    out = [fe.process(blank if 40 <= f.index < 70 else f.gray, f.timestamp_s, f.index)
           for f in frames[:110]]
    restarts = [e.frame_index for e in out if e.reinitialised]
    assert fe.n_reinitialisations >= 1 and len(restarts) >= 2
    seen = [e.frame_index for e in fake.seen]
    # every restart of the run reaches the map: on its frame, or on the next one it sees
    for frame in restarts:
        following = [e for e in fake.seen if e.frame_index >= frame]
        assert following and following[0].reinitialised, (frame, seen[:5])
    if max_wait_s == 0.0:  # expired on the frame after each start: one frame unseen
        assert fe.n_multiview_starts == 0
        assert set(range(110)) - set(seen) == {r for r in restarts}
    else:  # completed: the provisional map's frames were not handed over
        assert fe.n_multiview_starts >= 2 and len(seen) < 110 - 2 * 5
