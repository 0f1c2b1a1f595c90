"""``monoslam watch`` as a library function: print a live line per status message (and an
idle line every 5 s while nothing arrives) and record the streamed trajectory as TUM files
and/or a rosbag2 (MCAP) recording. With ``optimised`` it also takes the optimised pose
stream (``monoslam/<camera>/pose_optimised``: the newest optimised keyframe composed with
the EKF's motion since), prints its source and keyframe age on each line and records it
beside the pose (``traj.txt`` -> ``traj_optimised.txt``)."""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from monoslam.service.client import PoseWatcher, TopicSubscriber
from monoslam.service.config import ZenohSettings
from monoslam.service.session import link_summary, open_session
from monoslam.service.trajectory import Trajectory, trajectory_path, write_tum

log = logging.getLogger(__name__)

IDLE_LINE_PERIOD_S = 5.0
"""While nothing arrives (and while a camera's status says it is idle), one line per this
many seconds."""
BAG_TOPICS = ("map", "backend/trajectory")
"""Topics subscribed to beside pose and status when recording a bag."""


@dataclass
class WatchResult:
    """What a watch saw: poses in total, each camera's streamed trajectory, the files
    written, and what the session reached (for the error when nothing arrived)."""

    poses: int = 0
    trajectories: dict[str, Trajectory] = field(default_factory=dict)
    optimised_poses: int = 0
    optimised_trajectories: dict[str, Trajectory] = field(default_factory=dict)
    last_status: dict[str, dict[str, Any]] = field(default_factory=dict)
    written: list[Path] = field(default_factory=list)
    link: str = ""
    received_any: bool = False


def format_line(status: dict[str, Any] | None, pose: dict[str, Any] | None) -> str:
    """One live line: camera, rates, drops, latency, state, features, position."""
    parts = []
    if status:
        lat = status.get("latency_ms") or {}

        def ms(v: Any) -> str:
            return "-" if v is None else f"{v:.1f}"

        parts.append(
            f"{status.get('camera')}: in {status.get('fps_in', 0):5.1f} fps, out "
            f"{status.get('fps_out', 0):5.1f} fps, dropped {status.get('frames_dropped', 0)}, "
            f"latency {ms(lat.get('median'))}/{ms(lat.get('p99'))} ms (median/p99)"
        )
    if pose:
        p = pose.get("position_w") or [float("nan")] * 3
        p = [float("nan") if v is None else v for v in p]
        if not status:
            parts.append(f"{pose.get('camera')}:")
        parts.append(f"{pose.get('state')}, {pose.get('n_matched')}/{pose.get('n_features')} "
                     f"features, seq {pose.get('seq')}, "
                     f"position ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f})")
    return ", ".join(parts) if parts else "waiting for the service..."


def format_optimised(message: dict[str, Any] | None) -> str:
    """The optimised pose's part of a live line: position, source, keyframe age."""
    if not message:
        return "optimised: none yet"
    p = message.get("position_w")
    if not message.get("valid") or p is None:
        return f"optimised: no pose ({message.get('source')})"
    age = message.get("keyframe_age_s")
    when = "" if age is None else f", keyframe {age:.2f} s old"
    return (f"optimised ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f}) from "
            f"{message.get('source')}{when}")


class OptimisedTrack:
    """The optimised poses streamed per camera (thread-safe: zenoh's callback thread
    adds, the watch reads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._rows: dict[str, list[tuple[float, list[float], list[float]]]] = {}
        self._last: dict[str, dict[str, Any]] = {}
        self.count = 0

    def add(self, name: str, message: dict[str, Any]) -> None:
        with self._lock:
            self.count += 1
            self._last[name] = message
            p, q = message.get("position_w"), message.get("q_wc_wxyz")
            if message.get("valid") and p is not None and q is not None:
                self._rows.setdefault(name, []).append(
                    (float(message.get("stamp_s", 0.0)), list(p), list(q)))

    def last(self, name: str) -> dict[str, Any] | None:
        with self._lock:
            return self._last.get(name)

    def trajectories(self) -> dict[str, Trajectory]:
        with self._lock:
            return {name: Trajectory(np.array([r[0] for r in rows]),
                                     np.array([r[1] for r in rows]).reshape(-1, 3),
                                     np.array([r[2] for r in rows]).reshape(-1, 4))
                    for name, rows in self._rows.items()}


def optimised_path(path: Path) -> Path:
    """Where the optimised trajectory of a ``--out`` file goes (traj.txt -> traj_optimised.txt)."""
    return path.with_name(f"{path.stem}_optimised{path.suffix}")


def idle_line(key: str, waited_s: float, link: str) -> str:
    """The line printed while nothing has arrived."""
    return f"watch: nothing received on {key} for {waited_s:.0f} s ({link})"


def watch(settings: ZenohSettings, stop: threading.Event, *, camera: str = "*",
          key_prefix: str = "monoslam", record: str | None = None,
          record_bag: str | None = None, duration_s: float | None = None,
          max_poses: int | None = None, out: TextIO | None = None,
          idle_period_s: float = IDLE_LINE_PERIOD_S, optimised: bool = False) -> WatchResult:
    """Watch until ``stop``, ``duration_s`` or ``max_poses``; one line per status message
    (and per second of poses when the service sends no status) is written to ``out``,
    and while nothing at all arrives an idle line every ``idle_period_s``.

    Args:
        record: TUM file pattern written on exit (``{camera}`` is replaced).
        record_bag: rosbag2 folder written as the messages arrive (pose, map, status,
            backend snapshots; see :mod:`monoslam.tools.io.rosbag_record`); discarded,
            nothing left at the path, when no pose arrived or the watch fails.
        optimised: also take ``.../pose_optimised`` (module docstring).
    """
    result = WatchResult()
    lock = threading.Lock()
    count = [0]
    received = threading.Event()
    recorder = None
    if record_bag is not None:  # created now: a bad path fails before subscribing
        from monoslam.tools.io.rosbag_record import ServiceRecorder
        from monoslam.tools.io.rosbag_writer import BagRecording

        recorder = ServiceRecorder(BagRecording(record_bag))

    def on_pose(m: dict[str, Any]) -> None:
        received.set()
        if recorder is not None:
            recorder.on_pose(m)
        with lock:
            count[0] += 1
            if max_poses is not None and count[0] >= max_poses:
                stop.set()

    holder: list[PoseWatcher] = []
    idle_print_s: dict[str, float] = {}
    track = OptimisedTrack()

    def on_optimised(_topic: str, name: str | None, payload: bytes, _received_ns: int) -> None:
        received.set()
        try:
            message = json.loads(payload)
        except ValueError:
            return
        if name is not None and isinstance(message, dict):
            track.add(name, message)

    def on_status(m: dict[str, Any]) -> None:
        received.set()
        if recorder is not None:
            recorder.on_status(m)
        if not holder or out is None:
            return
        name = str(m.get("camera"))
        if not (m.get("fps_in") or m.get("fps_out")):  # idle: a line every 5 s at most
            now = time.monotonic()
            if now - idle_print_s.get(name, -1e9) < IDLE_LINE_PERIOD_S:
                return
            idle_print_s[name] = now
        line = format_line(m, holder[0].last_pose(name))
        if optimised:
            line += ", " + format_optimised(track.last(name))
        print(line, file=out, flush=True)

    def on_bag_sample(topic: str, name: str | None, payload: bytes, _received_ns: int) -> None:
        received.set()
        if recorder is None or name is None:
            return
        try:
            message = json.loads(payload)
        except ValueError:
            return
        if not isinstance(message, dict):
            return
        message.setdefault("camera", name)
        if topic == "map":
            recorder.on_map(message)
        else:
            recorder.on_backend(message)

    pose_key = f"{key_prefix}/{camera}/pose"
    try:
        with open_session(settings) as session:
            watcher = PoseWatcher(session, camera, key_prefix, on_pose=on_pose,
                                  on_status=on_status)
            holder.append(watcher)
            extra = (TopicSubscriber(session, BAG_TOPICS, on_bag_sample, camera, key_prefix)
                     if recorder is not None else None)
            optimised_sub = (TopicSubscriber(session, ("pose_optimised",), on_optimised,
                                             camera, key_prefix) if optimised else None)
            if out is not None:
                topics = "status, map, backend/trajectory" if extra else "status"
                topics += ", pose_optimised" if optimised else ""
                print(f"watch: subscribed to {pose_key} and {topics}", file=out, flush=True)
            t0 = time.monotonic()
            deadline = None if duration_s is None else t0 + duration_s
            next_idle = t0 + idle_period_s
            try:
                while not stop.is_set():
                    now = time.monotonic()
                    if not received.is_set() and now >= next_idle:
                        if out is not None:
                            print(idle_line(pose_key, now - t0, link_summary(session)),
                                  file=out, flush=True)
                        next_idle += idle_period_s
                    step = min(0.5, idle_period_s)
                    timeout = step if deadline is None else min(step, deadline - now)
                    if timeout <= 0:
                        break
                    stop.wait(timeout)
            finally:
                if extra is not None:
                    extra.close()
                if optimised_sub is not None:
                    optimised_sub.close()
                watcher.close()
                result.link = link_summary(session)
            for name in watcher.cameras:
                result.trajectories[name] = watcher.trajectory(name)
                status = watcher.status(name)
                if status is not None:
                    result.last_status[name] = status
        result.poses = count[0]
        result.optimised_poses = track.count
        result.optimised_trajectories = track.trajectories()
        result.received_any = received.is_set()
        if recorder is not None:
            if result.poses:
                result.written.append(recorder.close())
            else:
                recorder.abort()
            recorder = None
    finally:
        if recorder is not None:
            recorder.abort()
    if record:
        for name, traj in result.trajectories.items():
            if not len(traj):
                continue
            path = trajectory_path(record, name, len(result.trajectories))
            write_tum(path, traj)
            result.written.append(path)
            log.info("camera %s: %d streamed poses recorded to %s", name, len(traj), path)
        n = len(result.optimised_trajectories)
        for name, traj in result.optimised_trajectories.items():
            if not len(traj):
                continue
            path = optimised_path(trajectory_path(record, name, n))
            write_tum(path, traj)
            result.written.append(path)
            log.info("camera %s: %d optimised poses recorded to %s", name, len(traj), path)
    return result
