"""``service.frontend_queue_frames``: the front end's slot as a bounded backlog (frames
kept in order, the oldest dropped as ``busy`` when full) instead of newest-frame-wins."""

from __future__ import annotations

import time

import pytest
from monoslam.filters.configuration import section_from_mapping
from monoslam.service.config import ServiceConfig
from monoslam.service.errors import DropReason
from monoslam.service.ingest import LatestSlot
from test_service_doubles import wait_until
from test_service_pipeline import make_pipeline, raw_sample


def test_slot_with_capacity_keeps_order_and_drops_the_oldest() -> None:
    replaced: list[int] = []
    slot: LatestSlot[int] = LatestSlot(replaced.append, capacity=3)
    assert [slot.put(i) for i in range(1, 6)] == [False, False, False, True, True]
    assert replaced == [1, 2] and len(slot) == 3
    assert [slot.take(0.0) for _ in range(4)] == [3, 4, 5, None]
    with pytest.raises(ValueError, match="capacity"):
        LatestSlot(capacity=0)


def test_the_setting_is_validated() -> None:
    assert ServiceConfig().frontend_queue_frames == 1  # newest frame wins by default
    with pytest.raises(ValueError, match=r"service\.frontend_queue_frames"):
        section_from_mapping(ServiceConfig, {"frontend_queue_frames": 0}, "service")


@pytest.mark.parametrize(("queue", "kept"), [(1, [0, 5]), (3, [0, 3, 4, 5])])
def test_a_slow_first_frame_loses_fewer_frames_with_a_backlog(
        queue: int, kept: list[int]) -> None:
    # the front end is busy with frame 0 while frames 1-5 arrive (a slow first frame, as
    # the EKF's start-up is): newest-wins keeps only frame 5, a backlog of 3 keeps 3-5
    results: list[object] = []
    pipe, _ = make_pipeline(delay_s=0.3, result_handlers=[results.append],
                            frontend_queue_frames=queue)
    try:
        pipe.decode_and_offer(raw_sample(0, 0.0))
        assert wait_until(lambda: pipe._decoded.empty(), 2.0)  # frame 0 taken
        for i in range(1, 6):
            pipe.decode_and_offer(raw_sample(i, i / 30.0))
        assert wait_until(lambda: len(results) == len(kept), 5.0)
        time.sleep(0.35)  # nothing more comes
        assert [r.seq for r in results] == kept  # type: ignore[attr-defined]
        assert pipe.stats.drop_count(DropReason.BUSY) == 6 - len(kept)
    finally:
        pipe.close()
