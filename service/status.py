"""Per-camera accounting for the status message, and logging that does not flood.

:class:`StreamStats` is written by the receive, decode and worker threads (under one lock)
and read by the status timer; rates are frames per second between two snapshots.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import numpy as np

from .errors import DropReason
from .messages import STATUS_SCHEMA


class StreamStats:
    """Counters of one camera stream."""

    def __init__(self, camera: str, latency_window: int = 1000,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.camera = camera
        self._clock = clock
        self._lock = threading.Lock()
        self._start_s = clock()
        self._received = 0
        self._processed = 0
        self._dropped: Counter[str] = Counter()
        self._restarts = 0
        self._resumes = 0
        self._seq_gaps = 0
        self._latency_ms: deque[float] = deque(maxlen=latency_window)
        self._frontend_ms: deque[float] = deque(maxlen=latency_window)
        self._state = "waiting"
        self._n_features = 0
        self._last_seq: int | None = None
        self._last_snapshot = (self._start_s, 0, 0)

    def received(self) -> None:
        with self._lock:
            self._received += 1

    def dropped(self, reason: DropReason) -> None:
        with self._lock:
            self._dropped[reason.value] += 1

    def restarted(self) -> None:
        """The stream started again (its timestamps went back): the filter was reset."""
        with self._lock:
            self._restarts += 1

    def resumed(self) -> None:
        """The publisher was silent longer than the timeout and came back."""
        with self._lock:
            self._resumes += 1

    def sequence_gap(self, n_missing: int) -> None:
        """Frames that never reached the service (sequence numbers skipped on arrival)."""
        with self._lock:
            self._seq_gaps += n_missing

    def processed(self, seq: int, total_ms: float, frontend_ms: float, state: str,
                  n_features: int) -> None:
        with self._lock:
            self._processed += 1
            self._latency_ms.append(total_ms)
            self._frontend_ms.append(frontend_ms)
            self._state = state
            self._n_features = n_features
            self._last_seq = seq

    def drop_count(self, reason: DropReason) -> int:
        with self._lock:
            return self._dropped[reason.value]

    @property
    def processed_count(self) -> int:
        with self._lock:
            return self._processed

    def snapshot(self) -> dict[str, Any]:
        """The status message (see README.md); rates cover the time since the last call."""
        with self._lock:
            now = self._clock()
            t0, received0, processed0 = self._last_snapshot
            dt = max(now - t0, 1e-9)
            self._last_snapshot = (now, self._received, self._processed)
            lat = np.asarray(self._latency_ms, dtype=np.float64)
            fe = np.asarray(self._frontend_ms, dtype=np.float64)

            def pct(a: np.ndarray, q: float) -> float | None:
                return round(float(np.percentile(a, q)), 3) if a.size else None

            return {
                "schema": STATUS_SCHEMA,
                "camera": self.camera,
                "uptime_s": round(now - self._start_s, 3),
                "fps_in": round((self._received - received0) / dt, 2),
                "fps_out": round((self._processed - processed0) / dt, 2),
                "frames_received": self._received,
                "frames_processed": self._processed,
                "frames_dropped": int(sum(self._dropped.values())),
                "dropped": dict(sorted(self._dropped.items())),
                "sequence_gaps": self._seq_gaps,
                "stream_restarts": self._restarts,
                "stream_resumes": self._resumes,
                "latency_ms": {"median": pct(lat, 50), "p99": pct(lat, 99),
                               "frontend_median": pct(fe, 50), "frontend_p99": pct(fe, 99),
                               "window": int(lat.size)},
                "state": self._state,
                "n_features": self._n_features,
                "last_seq": self._last_seq,
            }


class ThrottledLog:
    """Logs the first occurrence of each kind at once, then at most once per
    ``every_s`` seconds with the number of occurrences in between."""

    def __init__(self, logger: logging.Logger, every_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._logger = logger
        self._every_s = every_s
        self._clock = clock
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def warning(self, kind: str, message: str) -> bool:
        """Log ``message`` unless ``kind`` was logged recently; True when it was logged."""
        with self._lock:
            now = self._clock()
            last = self._last.get(kind)
            if last is not None and now - last < self._every_s:
                self._suppressed[kind] += 1
                return False
            n = self._suppressed.pop(kind, 0)
            self._last[kind] = now
        suffix = f" ({n} more since the last report)" if n else ""
        self._logger.warning("%s%s", message, suffix)
        return True
