"""A camera's start-up: the start-up backlog (``service.startup_backlog_frames``: the
first frames in order until the front end has caught up once, then newest wins) and the
worker warm-up (``service.worker_warmup_frames``)."""

from __future__ import annotations

import pytest
from monoslam.filters.configuration import section_from_mapping
from monoslam.service.config import ServiceConfig
from monoslam.service.errors import DropReason
from monoslam.service.ingest import LatestSlot, StartupBacklog
from monoslam.service.warmup import warm_up, warmup_frames
from test_service_doubles import wait_until
from test_service_pipeline import make_pipeline, raw_sample


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_startup_backlog_keeps_order_until_the_consumer_catches_up() -> None:
    dropped: list[int] = []
    slot: LatestSlot[int] = LatestSlot(dropped.append,
                                       startup=StartupBacklog(4, 5.0, idle_s=0.005))
    slot.put(0)
    assert slot.take(0.0) == 0  # the consumer starts on the first item
    assert [slot.put(i) for i in range(1, 7)] == [False] * 4 + [True, True]
    assert dropped == [1, 2]  # a full start-up backlog drops its oldest
    assert [slot.take(0.0) for _ in range(4)] == [3, 4, 5, 6]
    assert slot.take(0.0) is None and slot.starting  # no wait: not caught up yet
    assert slot.take(0.05) is None  # waited for an item longer than idle_s: caught up
    assert not slot.starting and slot.startups_caught_up == 1
    assert [slot.put(i) for i in (7, 8, 9)] == [False, True, True]
    assert slot.take(0.0) == 9 and dropped == [1, 2, 7, 8]  # newest wins from now on


def test_startup_backlog_ends_after_max_s_and_can_be_rearmed() -> None:
    dropped: list[int] = []
    clock = Clock()  # frozen: no wait ever counts as caught up here
    slot: LatestSlot[int] = LatestSlot(dropped.append, startup=StartupBacklog(10, 1.0),
                                       clock=clock)
    slot.put(0)
    assert slot.take(0.0) == 0
    for i in range(1, 4):
        slot.put(i)
    assert slot.take(0.0) == 1
    clock.t = 1.5  # the consumer did not catch up within max_s
    slot.put(4)
    assert not slot.starting and slot.startups_timed_out == 1
    assert dropped == [2, 3] and slot.take(0.0) == 4  # only the newest is left
    slot.rearm()  # a restarted filter: its first frames in order again
    for i in range(5, 8):
        slot.put(i)
    assert [slot.take(0.0) for _ in range(3)] == [5, 6, 7] and slot.starting
    clock.t = 3.0
    assert slot.take(0.0) is None and not slot.starting
    assert slot.startups_timed_out == 2
    off: LatestSlot[int] = LatestSlot(startup=StartupBacklog(1, 1.0))
    assert not off.starting  # 0 or 1 frame: no start-up backlog


def test_the_settings_are_validated() -> None:
    cfg = ServiceConfig()
    assert cfg.startup_backlog_frames > 1 and cfg.worker_warmup_frames > 0
    with pytest.raises(ValueError, match=r"service\.startup_backlog_frames"):
        section_from_mapping(ServiceConfig, {"startup_backlog_frames": -1}, "service")
    with pytest.raises(ValueError, match=r"service\.worker_warmup_frames"):
        section_from_mapping(ServiceConfig, {"worker_warmup_frames": 1000}, "service")


def test_pipeline_works_through_its_first_frames_then_the_newest_wins() -> None:
    results: list[object] = []
    pipe, frontends = make_pipeline(delay_s=0.1, result_handlers=[results.append],
                                    startup=StartupBacklog(30, 5.0))

    def seqs() -> list[int]:
        return [r.seq for r in results]  # type: ignore[attr-defined]

    def burst(first: int, last: int) -> None:
        pipe.decode_and_offer(raw_sample(first, first / 30.0))
        assert wait_until(lambda: pipe._decoded.empty(), 2.0)  # the front end took it
        for i in range(first + 1, last + 1):
            pipe.decode_and_offer(raw_sample(i, i / 30.0))

    try:
        burst(0, 5)  # frames 1-5 arrive while the front end is on frame 0
        assert wait_until(lambda: len(results) == 6, 5.0)
        assert seqs() == [0, 1, 2, 3, 4, 5]  # all of them, in order
        assert wait_until(lambda: not pipe._decoded.starting, 2.0)  # caught up
        burst(6, 9)
        assert wait_until(lambda: len(results) == 8, 5.0)
        assert seqs()[6:] == [6, 9]  # newest wins after the start-up
        assert pipe.stats.drop_count(DropReason.BUSY) == 2
        pipe.request_reset()
        pipe.decode_and_offer(raw_sample(10, 10 / 30.0))
        assert wait_until(lambda: frontends[0].resets == 1, 2.0)
        for i in (11, 12):
            pipe.decode_and_offer(raw_sample(i, i / 30.0))
        assert wait_until(lambda: len(results) == 11, 5.0)
        assert seqs()[8:] == [10, 11, 12]  # a new filter: its first frames in order again
    finally:
        pipe.close()


def test_warm_up_runs_a_real_front_end() -> None:
    frames = warmup_frames(3)
    assert len(frames) == 3 and frames[0].shape == (240, 320)
    assert (frames[1][:, :-2] == frames[0][:, 2:]).all()  # panned by two pixels
    done = warm_up(4)
    assert done["frames"] == 4 and done["features"] > 5  # the EKF started a map
    assert warm_up(0) == {"frames": 0}


def test_a_live_map_worker_starts_at_the_lower_priority() -> None:
    # set by the parent at once, so that the worker's own start-up (imports, ~0.65 s of
    # CPU) does not compete with the camera's first frames at normal priority
    import os

    from monoslam.backends.mapping.config import KeyframeMapConfig
    from monoslam.backends.mapping.worker import MapWorker
    from test_service_doubles import CAMERA

    own = os.getpriority(os.PRIO_PROCESS, 0)
    live = MapWorker(CAMERA, KeyframeMapConfig())
    lossless = MapWorker(CAMERA, KeyframeMapConfig(), lossless=True)
    set_apart = MapWorker(CAMERA, KeyframeMapConfig(worker_niceness=3))
    try:
        assert live.pid is not None and lossless.pid is not None
        assert os.getpriority(os.PRIO_PROCESS, live.pid) == min(own + 10, 19)
        assert os.getpriority(os.PRIO_PROCESS, lossless.pid) == own  # offline: not lowered
        assert os.getpriority(os.PRIO_PROCESS, set_apart.pid) == min(own + 3, 19)
    finally:  # not waiting for their start-up to finish (terminated after 0.5 s)
        live.close(timeout_s=0.5)
        lossless.close(timeout_s=0.5)
        set_apart.close(timeout_s=0.5)


def test_startup_bench_times_a_cold_and_a_warm_front_end() -> None:
    from monoslam.tools.bench.service_startup import (
        StartupOptions,
        format_startup,
        run_startup,
    )

    result = run_startup(StartupOptions(frames=3, width=160, height=120, warmup_frames=2))
    for run in (result.cold, result.warm):
        assert len(run.frame_ms) == 3 and min(run.frame_ms) > 0
        assert run.stages_ms[0]["map"] > 0  # frame 0 starts the map
        assert run.stages_ms[1]["predict"] > 0  # frame 1 predicts (first velocity)
    assert "warm (second front end, same process)" in format_startup(result)


def test_only_spare_workers_are_warmed_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """A spare worker (started in advance) gets the warm-up frames; one started because a
    camera is waiting and no spare was ready does not (it would delay that camera)."""
    from monoslam.service import workers

    started: list[int] = []

    class FakeHandle:
        standby_for = None  # no front end prepared (service/standby.py)

        def __init__(self, context: object, warmup_frames: int) -> None:
            started.append(warmup_frames)

        def wait_ready(self, timeout_s: float) -> bool:
            return True

        def stop(self, timeout_s: float) -> None:
            pass

    monkeypatch.setattr(workers, "WorkerHandle", FakeHandle)
    on_demand = workers.WorkerPool(spare=0, warmup_frames=8)
    on_demand.take()
    assert started == [0]
    started.clear()
    pool = workers.WorkerPool(spare=1, warmup_frames=8)
    assert pool.wait_spare(5.0)
    pool.take()
    assert started[0] == 8
