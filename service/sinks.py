"""Estimate sinks: consumers of processed frames that run outside the front end's thread.

This is where the factor-graph backend (issue 5) plugs in: implement
:class:`EstimateSink` (``handle`` every processed frame, pick keyframes there, e.g. from
``frame.estimate.observations()``), and pass a factory ``Callable[[str], EstimateSink]``
(camera name -> sink) to :class:`monoslam.service.node.ServiceNode` ``sink_factories``.
Each sink is wrapped in a :class:`QueuedSink`: a bounded queue and its own thread, so a slow
sink never slows the live loop; when its queue is full the oldest frame is dropped and
counted (``QueuedSink.dropped``, reported in the status under ``sinks``).
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Protocol

from .frames import ProcessedFrame

log = logging.getLogger(__name__)


class EstimateSink(Protocol):
    """A consumer of processed frames (called from its :class:`QueuedSink` thread)."""

    name: str

    def handle(self, frame: ProcessedFrame) -> None:
        """Consume one frame; exceptions are logged and the sink keeps running."""
        ...

    def close(self) -> None:
        """Release resources; called once from the sink's thread after the last frame."""
        ...


_STOP = object()


class QueuedSink:
    """Runs ``sink`` on its own thread behind a queue of at most ``max_frames``."""

    def __init__(self, sink: EstimateSink, max_frames: int = 8) -> None:
        self.sink = sink
        self._queue: queue.Queue[object] = queue.Queue(maxsize=max_frames)
        self._lock = threading.Lock()
        self.dropped = 0
        self.handled = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name=f"sink-{sink.name}",
                                        daemon=True)
        self._thread.start()

    def offer(self, frame: ProcessedFrame) -> None:
        """Enqueue without blocking; a full queue loses its oldest frame."""
        while True:
            try:
                self._queue.put_nowait(frame)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    with self._lock:
                        self.dropped += 1
                except queue.Empty:
                    pass

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                break
            assert isinstance(item, ProcessedFrame)
            try:
                self.sink.handle(item)
                with self._lock:
                    self.handled += 1
            except Exception:
                with self._lock:
                    self.errors += 1
                    first = self.errors == 1
                if first:
                    log.exception("sink %s failed (further failures are only counted)",
                                  self.sink.name)
        try:
            self.sink.close()
        except Exception:
            log.exception("sink %s failed to close", self.sink.name)

    def close(self, timeout_s: float = 5.0) -> None:
        """Let the queued frames finish, then stop the thread."""
        try:
            self._queue.put(_STOP, timeout=timeout_s)
        except queue.Full:
            log.warning("sink %s is stuck; leaving it behind", self.sink.name)
            return
        self._thread.join(timeout_s)

    def counts(self) -> dict[str, object]:
        """Frames handled / dropped / failed, plus the sink's own ``status()`` if it has
        one (the backend's queue, timing and errors)."""
        with self._lock:
            counts: dict[str, object] = {"handled": self.handled, "dropped": self.dropped,
                                         "errors": self.errors}
        own = getattr(self.sink, "status", None)
        if callable(own):
            try:
                counts["status"] = own()
            except Exception as exc:  # a status must never take the service down
                counts["status"] = {"error": f"{type(exc).__name__}: {exc}"}
        return counts
