"""The pieces of ``monoslam bench service`` that decide its figures: frame pacing
timestamps, the counts taken from pose messages, and the offline references the
streamed ATE is compared with (no service is started here)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from monoslam.service.trajectory import Trajectory
from monoslam.tools.bench.ab import interleaved, median_ratio
from monoslam.tools.bench.harness import Looper, PoseLog
from monoslam.tools.bench.service_cameras import CameraRun, CamerasResult, format_cameras
from monoslam.tools.bench.service_faults import FaultsOptions
from monoslam.tools.bench.service_latency import BenchOptions, bench_config
from monoslam.tools.bench.service_overload import OverloadResult, format_overload
from monoslam.tools.bench.service_scoring import (
    drop_pattern,
    frame_indices,
    max_position_diff_m,
    offline_reference,
    offline_trajectory,
)
from monoslam.tools.config import config_from_mapping, config_to_yaml
from monoslam.tools.live.sources import SourceFrame, SyntheticSource, default_synthetic_options


def _frames(stamps: list[float]) -> list[SourceFrame]:
    return [SourceFrame(t, np.full((2, 2), i, np.uint8)) for i, t in enumerate(stamps)]


def test_looper_keeps_the_frames_own_stamps_then_shifts_each_pass() -> None:
    # synthetic frames carry 6-digit stamps (0.033333): a bench that published i/fps
    # instead fed the service other time steps than the offline run it is compared with
    looper = Looper(_frames([0.0, 0.033333, 0.066667]), fps=30.0)
    stamps = [looper.next()[1] for _ in range(7)]
    assert stamps[:3] == [0.0, 0.033333, 0.066667]
    assert stamps[3] == pytest.approx(0.066667 + 1 / 30)
    assert stamps[6] == pytest.approx(2 * (0.066667 + 1 / 30))
    assert all(b > a for a, b in itertools.pairwise(stamps))


def test_pose_log_counts_losses_and_new_maps_after_the_first() -> None:
    log = PoseLog()
    states = ["initialising", "tracking", "tracking", "lost", "lost", "initialising",
              "tracking", "lost", "tracking"]
    # the first start and its multi-view start, one new map after the loss of frames 3-4
    # and its multi-view start
    reinit, multiview = {1, 2, 5, 6}, {2, 6}
    for seq, state in enumerate(states):
        log({"camera": "c", "seq": seq, "state": state, "reinitialised": seq in reinit,
             "multiview_start": seq in multiview, "relocalised": seq == 8,
             "valid": state != "lost" and seq >= 1})
    assert log.losses("c") == 2
    assert log.reinitialisations("c") == 1
    assert log.relocalisations("c") == 1
    assert log.losses("other") == 0 and log.reinitialisations("other") == 0


@pytest.mark.parametrize("missing", [set(), {1}, {3, 4}, {2, 3, 4}])
def test_pose_log_counts_new_maps_from_the_messages_that_arrived(missing: set[int]) -> None:
    """Poses go with congestion control DROP: without the first start's message, the
    lost frames', or the multi-view start's and the lost frames', one new map is still
    one (and a map loaded at start-up, relocalised rather than started, is not a new
    map)."""
    rows = [("initialising", False, False, False), ("tracking", True, False, True),
            ("tracking", True, True, True), ("lost", False, False, False),
            ("lost", False, False, False), ("initialising", True, False, True),
            ("tracking", True, True, True), ("tracking", False, False, True)]
    log = PoseLog()
    for seq, (state, reinit, multiview, valid) in enumerate(rows):
        if seq not in missing:
            log({"camera": "c", "seq": seq, "state": state, "reinitialised": reinit,
                 "multiview_start": multiview, "relocalised": False, "valid": valid})
    assert log.reinitialisations("c") == 1
    loaded = PoseLog()
    for seq, (state, relocalised) in enumerate([("initialising", False), ("tracking", True),
                                                ("tracking", False)]):
        loaded({"camera": "c", "seq": seq, "state": state, "reinitialised": False,
                "relocalised": relocalised, "valid": relocalised or seq > 1})
    assert loaded.reinitialisations("c") == 0


def test_frame_indices_match_stamps_to_the_microsecond() -> None:
    frame_stamps = np.array([0.0, 0.033333, 0.066667, 0.1])
    assert frame_indices(frame_stamps, np.array([0.1, 0.0333330004, 0.5])) == [1, 3]


def test_drop_pattern_keeps_frame_zero_and_is_seeded() -> None:
    a = drop_pattern(100, 40, np.random.default_rng(3))
    b = drop_pattern(100, 40, np.random.default_rng(3))
    assert a == b and a[0] == 0 and len(a) == 40 == len(set(a))
    assert a == sorted(a) and max(a) < 100
    assert drop_pattern(10, 99, np.random.default_rng(0)) == list(range(10))


def test_max_position_diff_compares_shared_stamps_only() -> None:
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    a = Trajectory(np.array([0.0, 1.0, 2.0]), np.zeros((3, 3)), q)
    b = Trajectory(np.array([1.0, 2.0, 3.0]),
                   np.array([[0.0, 0.0, 0.5], [0.0, 2.0, 0.0], [9.0, 9.0, 9.0]]), q)
    assert max_position_diff_m(a, b) == pytest.approx(2.0)
    c = Trajectory(np.array([5.0]), np.zeros((1, 3)), q[:1])
    assert math.isnan(max_position_diff_m(a, c))


def test_offline_on_the_same_frames_reproduces_a_run_of_them() -> None:
    # what the bench relies on: the front end is deterministic, so a streamed run whose
    # frames are known is reproduced exactly by the offline run on those frames
    source = SyntheticSource(default_synthetic_options(frames=24, width=160, height=120,
                                                       supersample=1, seed=2))
    frames = list(source.frames())
    assert source.camera is not None
    kept = [i for i in range(len(frames)) if i % 3 != 1]
    streamed, _ = offline_trajectory(source.camera, frames, kept)
    ref = offline_reference(source.camera, frames, source.groundtruth, streamed, kept,
                            patterns=2, pattern_seed=1)
    assert ref.max_position_diff_m == 0.0
    assert math.isfinite(ref.full_m) and math.isfinite(ref.same_frames_m)
    assert len(ref.drop_patterns_m) == 2
    low, high = ref.spread()
    assert low <= high


def test_reports_format_without_measurements() -> None:
    text = format_cameras(CamerasResult(options={
        "cameras": 1, "frames": 3, "width": 8, "height": 8, "fps": 30.0, "frontend": "ekf",
        "workers": "process", "frontend_queue_frames": 1, "startup_backlog_frames": 30,
        "worker_warmup_frames": 8},
        together=[CameraRun("cam1", published=3, seed=1)]))
    assert "cam1: 0/3 frames became poses" in text
    assert "not processed: 3 of the first 90 frames, 0 after" in text
    run = CameraRun("cam2", published=100, processed=[*range(5, 95), 97])
    assert run.unprocessed(90) == (5, 4)  # 0-4; 95, 96, 98, 99
    over = format_overload(OverloadResult(options={
        "width": 8, "height": 8, "seed": 1, "frames": 3, "workers": "process",
        "factor": 2.0, "ramp": {"keep_fraction": 0.95}, "frontend_queue_frames": 1}))
    assert "live: 0/0 frames became poses" in over


def test_faults_options_bound_the_instances() -> None:
    assert FaultsOptions(instances=3).instances == 3
    with pytest.raises(ValueError, match="instances"):
        FaultsOptions(instances=1)


def test_ab_runs_interleave_the_states_and_compare_medians() -> None:
    order: list[str] = []

    def run(state: str) -> float:
        order.append(state)
        return {"off": 10.0, "on": 12.0}[state] + len(order)

    runs = interleaved(run, ("off", "on"), repeats=2)
    assert order == ["off", "on", "off", "on"]
    assert [s for s, _ in runs] == order
    # off: 11, 13 (median 12); on: 14, 16 (median 15)
    assert median_ratio(runs, lambda v: v) == pytest.approx(15.0 / 12.0)


@pytest.mark.parametrize("options", [BenchOptions(), BenchOptions(
    viewer="on", keyframe_map="off", backend="isam2", workers="thread")])
def test_the_service_bench_config_is_a_config_that_round_trips(options: BenchOptions) -> None:
    config = bench_config(options)
    assert config_from_mapping(yaml.safe_load(config_to_yaml(config))) == config
    assert config.service.status_period_s == 0.2
    assert config.service.workers == options.workers
    assert config.backend.kind == options.backend
    assert (config.service.map_rate_hz, config.service.annotated_rate_hz) == (
        (2.0, 5.0) if options.viewer else (0.0, 0.0))
    assert config.keyframe_map.enabled == (options.keyframe_map != "off")


@pytest.mark.timeout(120)
def test_a_publisher_process_feed_is_ready_and_streams(tmp_path: Path) -> None:
    """The harness waits for each `monoslam publish` child's "publishing" line (logged at
    INFO, so the child runs with -v) before it starts the service; the frames then flow."""
    from monoslam.service.config import ServiceConfig
    from monoslam.tools.bench.harness import CameraFeed, running_service
    from monoslam.tools.config import Config
    from test_service_doubles import wait_until

    # 3 s of frames: the bench's watcher subscribes after the service starts, so the first
    # poses may come before it does
    feed = CameraFeed("cam0", source="synthetic:frames=90,width=96,height=72,seed=1")
    config = Config(service=ServiceConfig(status_period_s=0.2, map_rate_hz=0.0))
    with running_service(config, [feed], frontend="none", workdir=tmp_path,
                         timeout_s=60.0) as run:
        assert wait_until(lambda: run.watcher.pose_count("cam0") >= 6, 30.0, 0.1), \
            run.publisher_processes["cam0"].log_path.read_text()
