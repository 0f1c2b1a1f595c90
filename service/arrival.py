"""What happens to a sample where it arrives, shared by the in-process pipeline and the
service-process side of a worker: counting it (received, sequence gaps) and knowing the
camera's calibration (configured, or asked of the publisher at most every few seconds)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from monoslam.filters.camera import CameraModel

from .frames import SAMPLE_MONOSLAM, RawSample
from .ingest import SequenceTracker
from .ros2 import unpack_rmw_attachment
from .status import StreamStats
from .wire import HEADER_FIXED_BYTES, MAGIC

log = logging.getLogger(__name__)

CalibrationProvider = Callable[[str], CameraModel | None]
"""camera name -> its calibration, or None when not (yet) known."""


def sequence_number(sample: RawSample) -> int | None:
    """The publisher's sequence number of a raw sample without decoding it (monoslam
    header or rmw_zenoh attachment), or None."""
    if sample.kind == SAMPLE_MONOSLAM:
        a = sample.attachment
        if a is None or len(a) < HEADER_FIXED_BYTES or a[:4] != MAGIC:
            return None
        return int.from_bytes(a[8:16], "little")
    rmw = unpack_rmw_attachment(sample.attachment)
    return rmw[0] if rmw is not None else None


class ArrivalCounter:
    """Counts arriving samples in ``stats``. Sequence numbers are looked at on arrival,
    before any frame can be superseded, so that ``sequence_gaps`` counts only frames
    that never reached the service."""

    def __init__(self, stats: StreamStats) -> None:
        self._stats = stats
        self._sequence = SequenceTracker()

    def count(self, sample: RawSample) -> None:
        self._stats.received()
        seq = sequence_number(sample)
        if seq is not None:
            gap = self._sequence.missing(seq)
            if gap:
                self._stats.sequence_gap(gap)


class CalibrationCache:
    """A camera's calibration: the known one, else ``provider`` asked at most every
    ``retry_s`` seconds until it answers."""

    def __init__(self, camera: str, calibration: CameraModel | None,
                 provider: CalibrationProvider | None, retry_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.camera = camera
        self.model = calibration
        self._provider = provider
        self._retry_s = retry_s
        self._clock = clock
        self._next_try_s = 0.0

    def get(self) -> CameraModel | None:
        if self.model is None and self._provider is not None:
            now = self._clock()
            if now >= self._next_try_s:
                self._next_try_s = now + self._retry_s
                self.model = self._provider(self.camera)
                if self.model is not None:
                    log.info("camera %s: calibration %s", self.camera, self.model.to_mapping())
        return self.model
