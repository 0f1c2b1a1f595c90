"""The harness of ``monoslam bench service``: the service as a child process started
with a :class:`~monoslam.tools.config.Config` (written with the configuration's own
serialiser), its cameras and their publishers (:func:`running_service`, which gives back
the streams), child processes of the CLI, resident memory and CPU time from /proc, pacing
frames into the service, waiting for it to settle, and counting what its poses and status
messages say.

The benches themselves live in their own modules: ``service_latency`` (latency, sustained
rate, memory), ``service_cameras`` (several cameras at once), ``service_faults``
(processes killed in a small deployment), ``service_overload`` (frames published faster
than the service sustains) and ``service_startup`` (a worker's first frames).
"""

from __future__ import annotations

import itertools
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.service.client import PoseWatcher, query
from monoslam.service.image_publisher import ImagePublisher, PublishOptions
from monoslam.service.keys import camera_key
from monoslam.service.session import (
    Session,
    free_loopback_port,
    loopback_settings,
    open_session,
)
from monoslam.service.trajectory import Trajectory, TrajectoryError, read_tum
from monoslam.tools.config import Config, config_to_yaml
from monoslam.tools.demo import stop_process
from monoslam.tools.live.sources import SourceFrame

log = logging.getLogger(__name__)


def cli(*args: str) -> list[str]:
    """The argv of a ``monoslam`` child process run by this interpreter."""
    return [sys.executable, "-m", "monoslam.tools.cli", *args]


class ChildProcess:
    """A ``monoslam`` child process (``cli(*args)``) logging to ``workdir/<name>.log``
    (appended: a process started again keeps one log)."""

    def __init__(self, workdir: Path, name: str, *args: str) -> None:
        self.name = name
        self.log_path = workdir / f"{name}.log"
        self._log = self.log_path.open("ab")
        self.proc = subprocess.Popen(cli(*args), stdout=self._log, stderr=subprocess.STDOUT,
                                     cwd=workdir)  # relative paths (map_dir) land there

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def wait_for_log(self, text: str, timeout_s: float) -> None:
        """Until ``text`` appears in the log (RuntimeError if the process ends or
        ``timeout_s`` passes first)."""
        deadline = time.monotonic() + timeout_s
        while text not in self.log_path.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{self.name} did not log {text!r} (see {self.log_path})")
            time.sleep(0.1)

    def kill(self) -> None:
        """SIGKILL and wait (a fault, not a shutdown)."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, timeout_s: float = 20.0) -> int | None:
        """SIGINT, then SIGKILL after ``timeout_s``; returns the exit code."""
        try:
            return stop_process(self.proc, timeout_s)
        finally:
            self._log.close()


def start_service(workdir: Path, config: Config, port: int, *args: str) -> ChildProcess:
    """``monoslam serve`` with ``config`` (saved as ``workdir/service.yaml``) listening on
    ``tcp/127.0.0.1:<port>`` with multicast scouting off; ``args``: more flags."""
    path = workdir / "service.yaml"
    path.write_text(config_to_yaml(config))
    return ChildProcess(workdir, "serve", "serve", "--config", str(path), "-l",
                        f"tcp/127.0.0.1:{port}", "--no-multicast", *args)


@dataclass(frozen=True)
class CameraFeed:
    """One camera of a service bench and how its frames arrive: published from this
    process (:attr:`ServiceRun.publishers`, serving ``model`` as its calibration), or with
    ``source`` by a ``monoslam publish SOURCE`` child process that renders or reads its
    source first and publishes once the service has subscribed."""

    name: str
    model: CameraModel | None = None
    source: str | None = None
    encoding: str = "mono8"


@dataclass
class ServiceRun:
    """The streams of a running service bench: the client session, one pose/status
    watcher of every camera with its :class:`PoseLog`, the in-process publishers by
    camera, the publisher processes by camera, the service process, its port and the
    working directory."""

    workdir: Path
    port: int
    service: ChildProcess
    session: Session
    watcher: PoseWatcher
    poses: PoseLog
    publishers: dict[str, ImagePublisher]
    publisher_processes: dict[str, ChildProcess]

    def wait_for_publisher_processes(self, timeout_s: float) -> None:
        """Until every publisher process has ended (published its whole source)."""
        deadline = time.monotonic() + timeout_s
        while (any(p.poll() is None for p in self.publisher_processes.values())
               and time.monotonic() < deadline):
            time.sleep(0.2)


@contextmanager
def running_service(config: Config, feeds: Sequence[CameraFeed], *, frontend: str = "ekf",
                    serve_named: bool = True, workdir: Path | None = None,
                    timeout_s: float = 30.0,
                    on_status: Callable[[dict[str, Any]], None] | None = None,
                    ) -> Iterator[ServiceRun]:
    """Start the service with ``config`` and ``feeds``' cameras and give back the streams.

    Publisher processes (feeds with a ``source``) start first, each until it has its
    frames and its session (``publishing`` in its log): the service then starts with
    every camera ready, and no rendering competes with the streaming. The service serves
    the feeds' cameras by name (``--camera``; with ``serve_named`` false: any camera
    that appears) with ``--frontend frontend``. In-process publishers are ready once the
    service has subscribed (``RuntimeError`` after ``timeout_s`` without it). Everything
    is stopped on exit; logs stay in ``workdir`` (a new temporary folder by default).
    """
    workdir = workdir or Path(tempfile.mkdtemp(prefix="monoslam-bench-"))
    port = free_loopback_port()
    # publisher processes start before the service listens: retry every 100 ms
    retry = workdir / "publisher.json5"
    retry.write_text("{connect: {retry: {period_init_ms: 100, period_max_ms: 100}}}\n")
    processes: dict[str, ChildProcess] = {}
    service: ChildProcess | None = None
    publishers: dict[str, ImagePublisher] = {}
    try:
        for feed in feeds:
            if feed.source is not None:
                # -v: `publish` logs at WARNING by default, and its "publishing" line (INFO)
                # is the sign that its frames are ready and its session is open
                processes[feed.name] = ChildProcess(
                    workdir, feed.name, "-v", "publish", feed.source, "-e",
                    f"tcp/127.0.0.1:{port}",
                    "--no-multicast", "--zenoh-config", str(retry), "--camera", feed.name,
                    "--encoding", feed.encoding, "--wait-subscriber", str(timeout_s))
        for proc in processes.values():  # its frames ready, its session open, waiting
            proc.wait_for_log("publishing ", timeout_s)
        named = [a for f in feeds for a in ("--camera", f.name)] if serve_named else []
        service = start_service(workdir, config, port, "--frontend", frontend, *named)
        log.info("service log: %s", service.log_path)
        poses = PoseLog()
        with open_session(loopback_settings(port, listen=False)) as session:
            watcher = PoseWatcher(session, "*", on_pose=poses, on_status=on_status)
            try:
                for feed in feeds:
                    if feed.source is None:
                        publishers[feed.name] = ImagePublisher(
                            session, PublishOptions(camera=feed.name, encoding=feed.encoding),
                            feed.model)
                for publisher in publishers.values():
                    if not publisher.wait_for_subscriber(timeout_s, threading.Event()):
                        raise RuntimeError(f"the service did not come up (see "
                                           f"{service.log_path})")
                yield ServiceRun(workdir, port, service, session, watcher, poses, publishers,
                                 processes)
            finally:
                for publisher in publishers.values():
                    publisher.close()
                watcher.close()
    finally:
        for proc in processes.values():
            proc.stop(20.0)
        if service is not None:
            service.stop(20.0)


def service_trajectory(session: Session, camera: str, path: Path) -> Trajectory:
    """The trajectory the service recorded for ``camera`` (its ``trajectory`` queryable:
    one pose per frame its front end processed, including poses a client missed: they
    are put with congestion control DROP), saved to ``path``; empty without a reply."""
    replies = query(session, camera_key("monoslam", camera, "trajectory"), timeout_s=10.0)
    if replies:
        path.write_bytes(replies[0][1])
        try:
            return read_tum(path)
        except TrajectoryError:  # no pose at all
            pass
    return Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))


def frontend_ms(status: dict[str, Any] | None) -> tuple[float, float]:
    """(median, p99) of the front end's own per-frame time in a status message, ms
    (nan when absent)."""
    lat = (status or {}).get("latency_ms") or {}

    def ms(key: str) -> float:
        value = lat.get(key)
        return float(value) if value is not None else float("nan")

    return ms("frontend_median"), ms("frontend_p99")


def printer(progress: bool) -> Callable[[str], None]:
    """A progress printer (to stderr) that is silent when ``progress`` is false."""

    def say(text: str) -> None:
        if progress:
            print(text, file=sys.stderr, flush=True)

    return say


def load_average() -> tuple[float, float, float]:
    """The machine's 1, 5 and 15 minute load averages (reported with every figure: the
    machine is shared)."""
    return os.getloadavg()


def _own_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out.extend(int(c) for c in text)
    return out


def rss_mib(pid: int) -> float:
    """Resident set size of a process and all its descendants (the service and its
    camera worker processes; Linux /proc), MiB."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            total += _own_rss_mib(p)
            todo.extend(_children(p))
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Looper:
    """Endless frames from a finite list, timestamps always increasing: the first pass
    has the frames' own timestamps (those of the ground truth), each later pass is
    shifted to start one frame period after the previous pass's last frame."""

    def __init__(self, frames: list[SourceFrame], fps: float) -> None:
        self._frames = frames
        self._pass_s = frames[-1].stamp_s - frames[0].stamp_s + 1.0 / fps
        self._i = 0

    def next(self) -> tuple[np.ndarray, float]:
        passes, k = divmod(self._i, len(self._frames))
        frame = self._frames[k]
        self._i += 1
        return frame.image, frame.stamp_s + passes * self._pass_s


def received(watcher: PoseWatcher, camera: str) -> tuple[int, int]:
    """(frames received, frames processed) of ``camera`` in its last status."""
    status = watcher.status(camera) or {}
    return int(status.get("frames_received", 0)), int(status.get("frames_processed", 0))


def send(publisher: ImagePublisher, looper: Looper, n: int, rate_hz: float | None) -> float:
    """Publish ``n`` frames at ``rate_hz`` (None: at once); returns the elapsed seconds."""
    t0 = time.monotonic()
    for i in range(n):
        if rate_hz is not None:
            due = t0 + i / rate_hz
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        image, stamp = looper.next()
        publisher.publish(image, stamp)
    return time.monotonic() - t0


def settle(watcher: PoseWatcher, camera: str, quiet_s: float = 0.6,
           timeout_s: float = 20.0) -> None:
    """Wait until no new pose arrived for ``quiet_s`` and a status came after that."""
    deadline = time.monotonic() + timeout_s
    last, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        n = watcher.pose_count(camera)
        if n != last:
            last, since = n, time.monotonic()
        elif time.monotonic() - since > quiet_s:
            break
        time.sleep(0.05)
    time.sleep(0.3)  # one status period (0.2 s) more


@dataclass(frozen=True)
class RampOptions:
    """The search for the highest sustained rate: from ``first_step_hz`` up by x1.5,
    ``step_s`` seconds (>= 30 frames) per rate, while at least ``keep_fraction`` of the
    frames sent become poses, up to ``max_rate_hz``."""

    first_step_hz: float = 10.0
    step_s: float = 2.0
    keep_fraction: float = 0.95
    max_rate_hz: float = 4000.0


def rate_ramp(publisher: ImagePublisher, watcher: PoseWatcher, camera: str, looper: Looper,
              ramp: RampOptions, say: Callable[[str], None],
              ) -> tuple[float, list[dict[str, float]]]:
    """The rate search of ``ramp`` on ``camera``. Returns the highest rate actually sent
    that kept enough frames (frames per second; 0 if none) and one row per step."""
    sustained, steps, rate = 0.0, [], ramp.first_step_hz
    while rate <= ramp.max_rate_hz:
        n = max(30, int(rate * ramp.step_s))
        received0, processed0 = received(watcher, camera)
        elapsed = send(publisher, looper, n, rate)
        settle(watcher, camera)
        received1, processed1 = received(watcher, camera)
        kept = (processed1 - processed0) / n
        step = {"rate_hz": rate, "sent_fps": n / elapsed, "sent": n,
                "received": received1 - received0, "poses": processed1 - processed0,
                "kept_fraction": kept}
        steps.append(step)
        say(f"rate {rate:g} Hz: {step['poses']}/{n} frames became poses")
        if kept < ramp.keep_fraction:
            break
        sustained = n / elapsed
        rate *= 1.5
    return sustained, steps


def time_to_poses(watcher: PoseWatcher, cameras: list[str], t0: float,
                  timeout_s: float, n: int = 3) -> dict[str, float]:
    """Seconds from ``t0`` until each camera has ``n`` more poses (nan: never)."""
    start = {c: watcher.pose_count(c) for c in cameras}
    out = {c: float("nan") for c in cameras}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(np.isnan(v) for v in out.values()):
        for c in cameras:
            if np.isnan(out[c]) and watcher.pose_count(c) >= start[c] + n:
                out[c] = time.monotonic() - t0
        time.sleep(0.01)
    return out


def _ms_or_nan(value: Any) -> float:
    """A latency in ms from a pose message, NaN when it is missing (0.0 stays 0.0)."""
    return float("nan") if value is None else float(value)

class PoseLog:
    """What the pose messages of each camera said, in arrival order (an ``on_pose``
    callback of :class:`PoseWatcher`): tracking state, sequence number, and whether the
    filter re-initialised or relocalised on that frame."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        # (state, seq, reinitialised, relocalised, multiview_start, valid)
        self._rows: dict[str, list[tuple[str, int, bool, bool, bool, bool]]] = {}
        self._latency: dict[str, list[tuple[int, float, float]]] = {}

    def __call__(self, message: dict[str, Any]) -> None:
        row = (str(message.get("state")), int(message.get("seq", -1)),
               bool(message.get("reinitialised")), bool(message.get("relocalised")),
               bool(message.get("multiview_start")), bool(message.get("valid")))
        lat = message.get("latency_ms") or {}
        timing = (row[1], _ms_or_nan(lat.get("receive_to_start")),
                  _ms_or_nan(lat.get("frontend")))
        with self._lock:
            self._rows.setdefault(str(message.get("camera")), []).append(row)
            self._latency.setdefault(str(message.get("camera")), []).append(timing)

    def first_latencies(self, camera: str, n: int = 8) -> list[tuple[int, float, float]]:
        """(seq, ms from receipt to the front end's start, the front end's ms) of the
        camera's first ``n`` poses received (where the start-up time goes)."""
        with self._lock:
            return list(self._latency.get(camera, ())[:n])

    def _of(self, camera: str) -> list[tuple[str, int, bool, bool, bool, bool]]:
        with self._lock:
            return list(self._rows.get(camera, ()))

    def losses(self, camera: str) -> int:
        """Times the camera went from another state to ``lost``."""
        states = [r[0] for r in self._of(camera)]
        return sum(1 for a, b in itertools.pairwise(states) if b == "lost" and a != "lost")

    def reinitialisations(self, camera: str) -> int:
        """New maps started after an earlier message had a pose (a map), counted from
        what arrived (poses go with congestion control DROP: any message may be missing).
        The pose's ``reinitialised`` is also true on the frame of the first start, and
        on the frame where a multi-view start replaces the provisional map
        (``multiview_start``); neither is counted."""
        count, had_map = 0, False
        for _, _, reinitialised, _, multiview_start, valid in self._of(camera):
            if reinitialised and not multiview_start and had_map:
                count += 1
            had_map = had_map or valid
        return count

    def relocalisations(self, camera: str) -> int:
        return sum(1 for r in self._of(camera) if r[3])


class PoseClock:
    """When each camera's poses arrived (an ``on_pose`` callback of
    :class:`PoseWatcher`, monotonic seconds), for the longest gap in the pose stream."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._times: dict[str, list[float]] = {}

    def __call__(self, message: dict[str, Any]) -> None:
        now = time.monotonic()
        with self._lock:
            self._times.setdefault(str(message.get("camera")), []).append(now)

    def longest_gap_s(self, camera: str, t0: float, t1: float) -> float:
        """The longest time without a pose of ``camera`` within [t0, t1], s: between
        consecutive poses, from t0 to the first and from the last to t1 (a stream that
        stopped counts to the end). nan when the window is empty."""
        if t1 <= t0:
            return float("nan")
        with self._lock:
            inside = [t for t in self._times.get(camera, ()) if t0 <= t <= t1]
        edges = [t0, *inside, t1]
        return max(b - a for a, b in itertools.pairwise(edges))
