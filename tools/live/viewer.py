"""``monoslam view`` as a library: a client that subscribes to a running service's pose,
map, status, annotated and backend topics (one camera or all) and logs them to Rerun
through :mod:`monoslam.tools.io.rerun_log`.

Nothing here touches the service's hot path: the viewer is one more zenoh subscriber.
zenoh's callbacks only copy and enqueue (a bounded queue; when the viewer falls behind
the oldest messages are dropped and counted); one worker thread does the Rerun logging.
The calibration (for the frustum) is queried from ``<prefix>/<camera>/calibration``, which
``monoslam publish`` answers; without one the camera is drawn without its frustum. The
image view shows the ``annotated`` JPEGs when the service sends them
(``service.annotated_rate_hz``), and each map message's features projected at the pose of
its frame, coloured by outcome (points only: the map message carries no innovation
covariances; the annotated JPEG has the search ellipses).

Message fields that later versions may add are used when present and ignored when absent:
``nis`` and ``relocalised`` in the pose, ``status`` / ``searched`` per map feature,
``loop_closures`` (pairs of keyframe frame numbers) in the backend message.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import pose_matrix
from monoslam.service.client import TopicSubscriber, fetch_calibration
from monoslam.service.config import ZenohSettings
from monoslam.service.keys import camera_key
from monoslam.service.messages import from_json
from monoslam.service.session import Session, link_summary, open_session
from monoslam.tools.io.rerun_log.logger import RerunLogger
from monoslam.tools.io.rerun_log.records import (
    BackendRecord,
    MapRecord,
    PoseRecord,
    overlay_from_map,
)
from monoslam.tools.io.rerun_log.sinks import Outputs, open_recording

log = logging.getLogger(__name__)
TOPICS = ("pose", "map", "status", "annotated", "backend/trajectory")
CALIBRATION_RETRY_S = 5.0
POSES_KEPT = 300  # recent poses by frame, to draw a map message at its own frame


def _vector(values: Any, n: int) -> np.ndarray:
    """A list of numbers (JSON ``null`` for non-finite) as an (n,) float array."""
    if not isinstance(values, list) or len(values) != n:
        return np.full(n, np.nan)
    return np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)


def pose_record(m: dict[str, Any], received_ns: int | None = None) -> PoseRecord:
    """A pose message (service/README.md) as a record; ``end_to_end`` latency from the
    frame's publish time (``sent_ns``) to ``received_ns`` when both are known (same-host
    clocks)."""
    latency = {k: float(v) for k, v in (m.get("latency_ms") or {}).items()
               if k in ("frontend", "total") and isinstance(v, int | float)}
    sent = m.get("sent_ns")
    if received_ns is not None and isinstance(sent, int) and sent > 0:
        latency["end_to_end"] = (received_ns - sent) * 1e-6
    cov = _vector(m.get("pose_cov_w"), 36).reshape(6, 6)[:3, :3]
    nis = m.get("nis")
    return PoseRecord(
        frame=int(m.get("seq", 0)), stamp_s=float(m.get("stamp_s", np.nan)),
        position_w=_vector(m.get("position_w"), 3), q_wc_wxyz=_vector(m.get("q_wc_wxyz"), 4),
        cov_position_w=cov, state=str(m.get("state", "")),
        n_features=int(m.get("n_features", 0)), n_matched=int(m.get("n_matched", 0)),
        latency_ms=latency, nis=float(nis) if isinstance(nis, int | float) else None,
        reinitialised=bool(m.get("reinitialised", False)),
        relocalised=bool(m.get("relocalised", False)),
        multiview_start=bool(m.get("multiview_start", False)),
    )


def _feature_status(f: dict[str, Any]) -> str:
    if isinstance(f.get("status"), str):
        return str(f["status"])
    if f.get("matched"):
        return "matched"
    if f.get("predicted"):
        return "missed" if f.get("searched", True) else "not_searched"
    return "not_predicted"


def map_record(m: dict[str, Any]) -> MapRecord:
    """A map message as a record (features with malformed fields are skipped)."""
    feats = [f for f in (m.get("features") or []) if isinstance(f, dict)
             and isinstance(f.get("p_w"), list) and len(f["p_w"]) == 3]
    n = len(feats)
    return MapRecord(
        frame=int(m.get("seq", 0)), stamp_s=float(m.get("stamp_s", np.nan)),
        ids=np.array([int(f.get("id", -1)) for f in feats], dtype=np.int64),
        p_w=np.array([_vector(f["p_w"], 3) for f in feats]).reshape(n, 3),
        cov_p_w=np.array([_vector(f.get("cov_p_w"), 9).reshape(3, 3) for f in feats]
                         ).reshape(n, 3, 3),
        inverse_depth=np.array([f.get("parametrisation") == "inverse_depth" for f in feats],
                               dtype=bool),
        status=np.array([_feature_status(f) for f in feats], dtype=object),
    )


def backend_record(m: dict[str, Any]) -> BackendRecord:
    """A backend trajectory message as a record."""
    T = np.asarray(m.get("T_w_c") or np.zeros((0, 4, 4)), dtype=np.float64).reshape(-1, 4, 4)
    loops = np.asarray(m.get("loop_closures") or np.zeros((0, 2)), dtype=np.int64)
    return BackendRecord(
        kind=str(m.get("kind", "")),
        frame_indices=np.asarray(m.get("frame_indices") or [], dtype=np.int64),
        stamps_s=np.asarray(m.get("stamps_s") or [], dtype=np.float64),
        T_w_c=T, landmarks_p_w=np.asarray(m.get("p_w") or np.zeros((0, 3)),
                                          dtype=np.float64).reshape(-1, 3),
        loop_closures=loops.reshape(-1, 2),
    )


@dataclass
class ViewCounts:
    """Messages logged per topic, dropped (viewer behind) and malformed; what the
    session reached at the end (``link``, :func:`~monoslam.service.session.link_summary`)
    and, when the viewer gave up waiting for a first message, after how long."""

    logged: dict[str, int] = field(default_factory=lambda: dict.fromkeys(TOPICS, 0))
    dropped: int = 0
    bad: int = 0
    cameras: list[str] = field(default_factory=list)
    link: str = ""
    gave_up_after_s: float | None = None

    @property
    def received_any(self) -> bool:
        """True once anything at all arrived on the service's keys."""
        return bool(sum(self.logged.values()) or self.dropped or self.bad)


class ViewerClient:
    """Subscribes to the service's outputs and logs them with ``logger``.

    Args:
        session: an open zenoh session.
        logger: where the entities go.
        camera: a camera name or ``*``.
        key_prefix: the service's key prefix.
        queue_size: messages waiting for the logging thread at most (oldest dropped).
    """

    def __init__(self, session: Session, logger: RerunLogger, camera: str = "*",
                 key_prefix: str = "monoslam", queue_size: int = 512) -> None:
        self._session = session
        self._logger = logger
        self._prefix = key_prefix
        self._pending: deque[tuple[str, str, bytes, int]] = deque(maxlen=queue_size)
        self._wake = threading.Condition()
        self._stopping = False
        self.counts = ViewCounts()
        self._last_pose: dict[str, tuple[int, float]] = {}
        self._calibration_tried: dict[str, float] = {}
        self._models: dict[str, CameraModel] = {}
        self._poses: dict[str, dict[int, np.ndarray]] = {}
        # the newest map per camera whose frame's pose has not arrived yet (the topics
        # are separate subscriptions: a map can overtake the pose of its own frame)
        self._maps_waiting: dict[str, MapRecord] = {}
        self._thread = threading.Thread(target=self._work, name="viewer-log", daemon=True)
        self._thread.start()
        self._subscriber = TopicSubscriber(session, TOPICS, self._on_sample, camera,
                                           key_prefix)

    def _on_sample(self, topic: str, name: str | None, payload: bytes,
                   received_ns: int) -> None:
        if name is None:
            self._count_bad()
            return
        with self._wake:  # a full deque drops its oldest item on append
            if len(self._pending) == self._pending.maxlen:
                self.counts.dropped += 1
            self._pending.append((topic, name, payload, received_ns))
            self._wake.notify()

    def _count_bad(self) -> None:
        with self._wake:
            self.counts.bad += 1

    def _work(self) -> None:
        while True:
            with self._wake:
                while not self._pending and not self._stopping:
                    self._wake.wait()
                if not self._pending:
                    return  # stopping, and everything queued is logged
                topic, name, payload, received_ns = self._pending.popleft()
            try:
                self._log(topic, name, payload, received_ns)
            except (ValueError, TypeError, KeyError) as exc:
                log.debug("camera %s: bad %s message: %s", name, topic, exc)
                self._count_bad()
                continue
            with self._wake:
                self.counts.logged[topic] += 1
                if name not in self.counts.cameras:
                    self.counts.cameras.append(name)

    def _log(self, topic: str, name: str, payload: bytes, received_ns: int) -> None:
        self._ensure_calibration(name)
        if topic == "annotated":
            frame, stamp = self._last_pose.get(name, (None, None))  # type: ignore[assignment]
            if payload[:2] != b"\xff\xd8":
                raise ValueError("annotated payload is not a JPEG")
            self._logger.image_jpeg(name, payload, frame, stamp)
            return
        m = from_json(payload)
        if topic == "pose":
            record = pose_record(m, received_ns)
            self._last_pose[name] = (record.frame, record.stamp_s)
            self._logger.pose(name, record)
            if record.finite:
                poses = self._poses.setdefault(name, {})
                poses[record.frame] = pose_matrix(record.position_w, record.q_wc_wxyz)
                while len(poses) > POSES_KEPT:  # for the maps, which trail the poses
                    del poses[next(iter(poses))]
                waiting = self._maps_waiting.get(name)
                if waiting is not None and waiting.frame == record.frame:
                    del self._maps_waiting[name]
                    self._draw_map(name, waiting)
        elif topic == "map":
            record = map_record(m)
            self._logger.map(name, record)
            if record.frame in self._poses.get(name, {}):
                self._draw_map(name, record)
            else:
                self._maps_waiting[name] = record
        elif topic == "status":
            frame = m.get("last_seq")
            self._logger.scalars(name, "rates", {
                "fps_in": m.get("fps_in"), "fps_out": m.get("fps_out"),
                "frames_dropped": m.get("frames_dropped")},
                frame=frame if isinstance(frame, int) else None)
        elif topic == "backend/trajectory":
            record = backend_record(m)
            self._logger.backend(name, record, self._last_pose.get(name, (None, None))[0])
            if m.get("error"):
                self._logger.text(name, f"backend error: {m['error']}", level="ERROR")

    def _draw_map(self, name: str, record: MapRecord) -> None:
        """The map drawn in the image at its frame's pose (needs the calibration)."""
        model = self._models.get(name)
        if model is not None:
            self._logger.overlay(name, record.frame, record.stamp_s,
                                 overlay_from_map(record, self._poses[name][record.frame],
                                                  model))

    def fetch_calibration(self, name: str, timeout_s: float = 1.0) -> bool:
        """Query camera ``name``'s calibration now (one query of up to ``timeout_s``),
        for a caller that wants the frustum and the map overlays from the first message;
        otherwise the first message of a camera triggers the query. True when known."""
        self._calibration_tried[name] = time.monotonic()
        self._query_calibration(name, timeout_s)
        return self._logger.has_calibration(name)

    def _ensure_calibration(self, name: str) -> None:
        """Query the publisher's calibration once per camera (again every few seconds
        while there is none)."""
        if self._logger.has_calibration(name):
            return
        now = time.monotonic()
        if now - self._calibration_tried.get(name, -1e9) < CALIBRATION_RETRY_S:
            return
        self._calibration_tried[name] = now
        self._query_calibration(name, 1.0)

    def _query_calibration(self, name: str, timeout_s: float) -> None:
        model = fetch_calibration(self._session, name, self._prefix, timeout_s)
        if model is not None:
            self._models[name] = model
            self._logger.calibration(name, model)

    def close(self) -> None:
        """Undeclare the subscriptions, log what is queued, stop the thread."""
        self._subscriber.close()
        with self._wake:
            self._stopping = True
            self._wake.notify()
        self._thread.join(10.0)
        self._logger.flush_paths()


def view(settings: ZenohSettings, stop: threading.Event, outputs: Outputs, *,
         camera: str = "*", key_prefix: str = "monoslam", duration_s: float | None = None,
         wait_s: float | None = None, out: TextIO | None = None) -> ViewCounts:
    """View until ``stop`` or ``duration_s``: open the Rerun outputs, subscribe, log.
    With ``wait_s``, give up (``counts.gave_up_after_s``) when nothing at all arrived
    within it. With ``outputs.web`` the viewer's URL is printed to ``out``."""
    recording = open_recording(outputs)
    try:
        logger = RerunLogger(recording.stream)
        if out is not None and recording.url:
            print(f"Rerun web viewer: {recording.url}", file=out, flush=True)
        with open_session(settings) as session:
            client = ViewerClient(session, logger, camera, key_prefix)
            if out is not None:
                print(f"viewer: subscribed to {camera_key(key_prefix, camera, 'pose')} and "
                      "map, status, annotated, backend/trajectory", file=out, flush=True)
            try:
                _wait(client, stop, duration_s, wait_s)
            finally:
                client.close()
                client.counts.link = link_summary(session)
    finally:
        recording.close()
    counts = client.counts
    if out is not None and counts.gave_up_after_s is not None:
        print(f"viewer: nothing received within {counts.gave_up_after_s:g} s", file=out,
              flush=True)
    if out is not None:
        logged = ", ".join(f"{k} {v}" for k, v in counts.logged.items())
        print(f"viewer: done; cameras {counts.cameras or 'none'}; logged {logged}; dropped "
              f"{counts.dropped}, malformed {counts.bad}", file=out, flush=True)
    return counts


def _wait(client: ViewerClient, stop: threading.Event, duration_s: float | None,
          wait_s: float | None) -> None:
    """Until ``stop``, ``duration_s`` (None: no limit) or, while nothing has arrived,
    ``wait_s`` (None: no limit; then ``client.counts.gave_up_after_s`` is set)."""
    t0 = time.monotonic()
    end = None if duration_s is None else t0 + duration_s
    while True:
        now = time.monotonic()
        if end is not None and now >= end:
            return
        step: float | None = None if end is None else end - now
        if wait_s is not None and not client.counts.received_any:
            if now - t0 >= wait_s:
                client.counts.gave_up_after_s = wait_s
                return
            step = 0.1 if step is None else min(step, 0.1)
        if stop.wait(step):
            return
