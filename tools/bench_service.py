"""``monoslam bench service``: the live service measured from outside, over loopback zenoh.

The service runs as a child process (``monoslam serve``); this process publishes
pre-rendered synthetic frames and receives the poses. Three measurements:

1. latency at a fixed rate (30 Hz): publish wall clock (frame header) to pose received,
   median and p99, next to the front end's own per-frame time reported in the status;
2. the highest sustained frame rate: rates from 10 Hz up by x1.5 while at least 95 % of
   the frames sent become poses; and the pose rate when publishing as fast as possible
   (the service then drops what it cannot process: newest frame wins);
3. resident memory (VmRSS) of the service after its first frames, and every 2,000 of the
   next N frames received (10,000 by default).
"""

from __future__ import annotations

import itertools
import logging
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from dataclasses import replace as dataclasses_replace
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.service.client import PoseWatcher
from monoslam.service.publisher import CameraPublisher, PublishOptions
from monoslam.service.session import free_loopback_port, loopback_settings, open_session
from monoslam.service.sources import SourceFrame, SyntheticSource, default_synthetic_options
from monoslam.tools.demo import stop_process

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchOptions:
    """What to measure (see the module docstring)."""

    frontend: str = "ekf"
    width: int = 320
    height: int = 240
    latency_rate_hz: float = 30.0
    first_step_hz: float = 10.0
    keep_fraction: float = 0.95
    latency_frames: int = 300
    step_s: float = 2.0
    max_rate_hz: float = 4000.0
    memory_frames: int = 10_000
    encoding: str = "mono8"
    backend: str = "none"
    latency_only: bool = False
    workers: str = "process"
    # "off" / "on": the service publishes map (2 Hz) and annotated frames (5 Hz) as for a
    # viewer, and with "on" a ``monoslam view --save`` child subscribes to all its topics.
    viewer: str = ""
    # "on" / "off": the keyframe map (keyframe_map.enabled) of each camera; "": the
    # configuration's default (on)
    keyframe_map: str = ""


@dataclass
class BenchResult:
    """Measured numbers (milliseconds, frames per second, MiB)."""

    options: dict[str, Any]
    latency_ms_median: float = float("nan")
    latency_ms_p99: float = float("nan")
    frontend_ms_median: float = float("nan")
    frontend_ms_p99: float = float("nan")
    latency_poses: int = 0
    sustained_fps: float = 0.0
    steps: list[dict[str, float]] = field(default_factory=list)
    max_rate_sent_fps: float = 0.0
    max_rate_pose_fps: float = 0.0
    rss_start_mib: float = float("nan")
    rss_end_mib: float = float("nan")
    rss_series_mib: list[tuple[int, float]] = field(default_factory=list)
    memory_frames_received: int = 0
    viewer_summary: str = ""
    viewer_cpu_s: float = 0.0
    # the camera's last status with a keyframe map: relocalisations, loops_closed,
    # keyframe_map {keyframes, points, ...}
    keyframe_map: dict[str, Any] = field(default_factory=dict)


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


class _Looper:
    """Endless frames from a finite list, timestamps always increasing."""

    def __init__(self, frames: list[SourceFrame], fps: float) -> None:
        self._frames = frames
        self._period_s = 1.0 / fps
        self._i = 0

    def next(self) -> tuple[np.ndarray, float]:
        frame = self._frames[self._i % len(self._frames)]
        stamp = self._i * self._period_s
        self._i += 1
        return frame.image, stamp


def _received(watcher: PoseWatcher, camera: str) -> tuple[int, int]:
    status = watcher.status(camera) or {}
    return int(status.get("frames_received", 0)), int(status.get("frames_processed", 0))


def _send(publisher: CameraPublisher, looper: _Looper, n: int, rate_hz: float | None) -> float:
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


def _settle(watcher: PoseWatcher, camera: str, quiet_s: float = 0.6,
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


def run_bench(options: BenchOptions, progress: bool = True) -> BenchResult:
    result = BenchResult(options=asdict(options))
    source = SyntheticSource(default_synthetic_options(width=options.width,
                                                       height=options.height, supersample=1))
    source.render()
    frames = list(source.frames())
    port = free_loopback_port()
    camera = "bench"
    workdir = Path(tempfile.mkdtemp(prefix="monoslam-bench-"))
    config = workdir / "service.yaml"
    outputs = ("  map_rate_hz: 2.0\n  annotated_rate_hz: 5.0\n" if options.viewer
               else "  map_rate_hz: 0.0\n")
    kmap = (f"keyframe_map:\n  enabled: {str(options.keyframe_map == 'on').lower()}\n"
            if options.keyframe_map else "")
    config.write_text("service:\n  status_period_s: 0.2\n" + outputs +
                      f"  workers: {options.workers}\n"
                      f"backend:\n  kind: {options.backend}\n" + kmap)
    service_log = (workdir / "serve.log").open("wb")
    log.info("service log: %s", workdir / "serve.log")
    proc = subprocess.Popen(
        [sys.executable, "-m", "monoslam.tools.cli", "serve", "--config", str(config),
         "--frontend", options.frontend, "-l", f"tcp/127.0.0.1:{port}", "--no-multicast",
         "--camera", camera],
        stdout=service_log, stderr=subprocess.STDOUT)
    viewer = _start_viewer(workdir, port, camera) if options.viewer == "on" else None
    looper = _Looper(frames, source.fps)

    def say(text: str) -> None:
        if progress:
            print(text, file=sys.stderr, flush=True)

    try:
        with open_session(loopback_settings(port, listen=False)) as session:
            watcher = PoseWatcher(session, camera)
            publisher = CameraPublisher(session, PublishOptions(camera=camera,
                                                                encoding=options.encoding),
                                        source.camera)
            if not publisher.wait_for_subscriber(30.0, threading.Event()):
                raise RuntimeError("the service did not come up")
            # warm-up: first frames, calibration query, front end construction
            _send(publisher, looper, 30, options.latency_rate_hz)
            _settle(watcher, camera)
            result.rss_start_mib = rss_mib(proc.pid)

            say(f"latency: {options.latency_frames} frames at {options.latency_rate_hz:g} Hz")
            watcher.clear_latencies()
            viewer_cpu0_s = cpu_s(viewer.pid) if viewer is not None else 0.0
            _send(publisher, looper, options.latency_frames, options.latency_rate_hz)
            _settle(watcher, camera)
            lat = watcher.latencies_ms(camera)
            result.latency_poses = int(lat.size)
            if lat.size:
                result.latency_ms_median = float(np.median(lat))
                result.latency_ms_p99 = float(np.percentile(lat, 99))
            if viewer is not None:
                result.viewer_cpu_s = cpu_s(viewer.pid) - viewer_cpu0_s
            status = watcher.status(camera) or {}
            lat_status = status.get("latency_ms") or {}
            fe = lat_status.get("frontend_median")
            fe99 = lat_status.get("frontend_p99")
            result.frontend_ms_median = float(fe) if fe is not None else float("nan")
            result.frontend_ms_p99 = float(fe99) if fe99 is not None else float("nan")
            if "keyframe_map" in status:
                result.keyframe_map = {k: status.get(k) for k in
                                       ("relocalisations", "loops_closed", "keyframe_map")}

            rate = options.first_step_hz
            if options.latency_only:
                publisher.close()
                watcher.close()
                return result
            while rate <= options.max_rate_hz:
                n = max(30, int(rate * options.step_s))
                received0, processed0 = _received(watcher, camera)
                elapsed = _send(publisher, looper, n, rate)
                _settle(watcher, camera)
                received1, processed1 = _received(watcher, camera)
                kept = (processed1 - processed0) / n
                step = {"rate_hz": rate, "sent_fps": n / elapsed, "sent": n,
                        "received": received1 - received0, "poses": processed1 - processed0,
                        "kept_fraction": kept}
                result.steps.append(step)
                say(f"rate {rate:g} Hz: {step['poses']}/{n} frames became poses")
                if kept < options.keep_fraction:
                    break
                result.sustained_fps = n / elapsed
                rate *= 1.5

            say("as fast as possible")
            received0, processed0 = _received(watcher, camera)
            n = 2000
            elapsed = _send(publisher, looper, n, None)
            _settle(watcher, camera)
            received1, processed1 = _received(watcher, camera)
            result.max_rate_sent_fps = n / elapsed
            result.max_rate_pose_fps = (processed1 - processed0) / elapsed

            say(f"memory: until {options.memory_frames} frames received")
            target = options.memory_frames
            start_received, _ = _received(watcher, camera)
            deadline = time.monotonic() + 600
            next_reading = 0
            while time.monotonic() < deadline:
                done = _received(watcher, camera)[0] - start_received
                if done >= next_reading:
                    result.rss_series_mib.append((done, round(rss_mib(proc.pid), 1)))
                    next_reading += max(target // 5, 1)
                if done >= target:
                    break
                _send(publisher, looper, 200, 1000.0)
                time.sleep(0.25)
            _settle(watcher, camera)
            result.memory_frames_received = _received(watcher, camera)[0] - start_received
            result.rss_end_mib = rss_mib(proc.pid)
            publisher.close()
            watcher.close()
    finally:
        for child in (proc, viewer):
            if child is not None:
                stop_process(child, 15.0)
        service_log.close()
        if viewer is not None:
            lines = (workdir / "view.log").read_text().splitlines()
            result.viewer_summary = next(
                (ln for ln in lines if ln.startswith("viewer: done")), "")
    return result


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc), seconds."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _start_viewer(workdir: Path, port: int, camera: str) -> subprocess.Popen[bytes]:
    """``monoslam view --save`` subscribed to every topic of the camera (a second client
    of the service, as a user's viewer is); returns once it has subscribed, so that its
    start-up (imports, session) is not measured."""
    log_path = workdir / "view.log"
    with log_path.open("wb") as out:
        child = subprocess.Popen(
            [sys.executable, "-m", "monoslam.tools.cli", "view", "--save",
             str(workdir / "view.rrd"), "-e", f"tcp/127.0.0.1:{port}", "--no-multicast",
             "--camera", camera], stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60.0
    while "viewer: subscribed" not in log_path.read_text() and child.poll() is None:
        if time.monotonic() > deadline:
            child.kill()
            raise RuntimeError("the viewer did not subscribe within 60 s")
        time.sleep(0.1)
    return child


def format_bench(r: BenchResult) -> str:
    o = r.options
    lines = [
        f"monoslam bench service: front end {o['frontend']} in {o['workers']} workers, "
        f"{o['width']}x{o['height']} {o['encoding']} frames, loopback tcp",
        f"  latency at {o['latency_rate_hz']:g} Hz (publish -> pose received): median "
        f"{r.latency_ms_median:.2f} ms, p99 {r.latency_ms_p99:.2f} ms over {r.latency_poses} "
        f"poses; front end alone: median {r.frontend_ms_median:.2f} ms, p99 "
        f"{r.frontend_ms_p99:.2f} ms (last {o['latency_frames']} frames or fewer)",
        f"  overhead over the front end (median): "
        f"{r.latency_ms_median - r.frontend_ms_median:.2f} ms (target <= 2 ms)",
        f"  highest sustained rate (>= {100 * o['keep_fraction']:.0f} % of frames become poses): "
        f"{r.sustained_fps:.0f} fps",
    ]
    for s in r.steps:
        lines.append(f"    {s['rate_hz']:7.0f} Hz asked, {s['sent_fps']:7.1f} sent, "
                     f"{int(s['poses'])}/{int(s['sent'])} poses ({100 * s['kept_fraction']:.1f} %)")
    lines += [
        f"  as fast as possible: {r.max_rate_sent_fps:.0f} puts/s, poses "
        f"{r.max_rate_pose_fps:.0f} fps (the rest dropped, newest frame wins)",
        f"  service RSS: {r.rss_start_mib:.1f} MiB at start, {r.rss_end_mib:.1f} MiB after "
        f"{r.memory_frames_received} more frames received "
        f"({r.rss_end_mib - r.rss_start_mib:+.1f} MiB)",
        "    RSS by frames received: " + ", ".join(f"{n}: {m} MiB" for n, m in r.rss_series_mib),
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- cameras
@dataclass(frozen=True)
class CamerasOptions:
    """Several cameras at once: ``cameras`` publisher processes (synthetic sequences with
    seeds 1, 2, ...) into one ``monoslam serve``; each camera alone first when
    ``alone_first``."""

    cameras: int = 3
    frames: int = 300
    width: int = 320
    height: int = 240
    fps: float = 30.0
    frontend: str = "ekf"
    workers: str = "process"
    alone_first: bool = False
    timeout_s: float = 300.0


@dataclass
class CameraRun:
    """One camera of one run: frames published, poses, losses, ATE streamed and offline."""

    camera: str
    seed: int
    published: int = 0
    received: int = 0
    poses: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    losses: int = 0
    ate_streamed_m: float = float("nan")
    ate_offline_m: float = float("nan")
    path_m: float = float("nan")
    frontend_ms_median: float = float("nan")

    @property
    def kept(self) -> float:
        return self.poses / self.published if self.published else 0.0


@dataclass
class CamerasResult:
    options: dict[str, Any]
    together: list[CameraRun] = field(default_factory=list)
    alone: list[CameraRun] = field(default_factory=list)
    load_before: tuple[float, float, float] = (0.0, 0.0, 0.0)
    load_after: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "monoslam.tools.cli", *args]


def _synth_spec(o: CamerasOptions, seed: int) -> str:
    return (f"synthetic:frames={o.frames},width={o.width},height={o.height},fps={o.fps},"
            f"seed={seed}")


def _stream_cameras(o: CamerasOptions, seeds: list[int], workdir: Path) -> list[CameraRun]:
    """One run: serve + one publisher process per seed; poses and losses per camera."""
    port = free_loopback_port()
    runs = {f"cam{s}": CameraRun(f"cam{s}", s) for s in seeds}
    states: dict[str, list[str]] = {c: [] for c in runs}
    lock = threading.Lock()

    def on_pose(message: dict[str, Any]) -> None:
        with lock:
            states.setdefault(str(message.get("camera")), []).append(str(message.get("state")))

    config = workdir / "service.yaml"
    config.write_text("service:\n  status_period_s: 0.5\n  map_rate_hz: 0.0\n"
                      f"  workers: {o.workers}\n  spare_workers: {len(seeds)}\n")
    logs = [(workdir / f"{name}.log").open("wb") for name in ("serve", *runs)]
    serve = subprocess.Popen(_cli("serve", "--config", str(config), "--frontend", o.frontend,
                                  "-l", f"tcp/127.0.0.1:{port}", "--no-multicast"),
                             stdout=logs[0], stderr=subprocess.STDOUT)
    publishers: list[subprocess.Popen[bytes]] = []
    try:
        with open_session(loopback_settings(port, listen=False)) as session:
            watcher = PoseWatcher(session, "*", on_pose=on_pose)
            for (camera, run), log_file in zip(runs.items(), logs[1:], strict=True):
                publishers.append(subprocess.Popen(
                    _cli("publish", _synth_spec(o, run.seed), "-e", f"tcp/127.0.0.1:{port}",
                         "--no-multicast", "--camera", camera, "--wait-subscriber", "120"),
                    stdout=log_file, stderr=subprocess.STDOUT))
            deadline = time.monotonic() + o.timeout_s
            while any(p.poll() is None for p in publishers) and time.monotonic() < deadline:
                time.sleep(0.2)
            for camera in runs:
                _settle(watcher, camera, quiet_s=1.0)
            for camera, run in runs.items():
                status = watcher.status(camera) or {}
                run.received = int(status.get("frames_received", 0))
                run.poses = watcher.pose_count(camera)
                run.dropped = dict(status.get("dropped") or {})
                fe = (status.get("latency_ms") or {}).get("frontend_median")
                run.frontend_ms_median = float(fe) if fe is not None else float("nan")
                seen = states.get(camera, [])
                run.losses = sum(1 for a, b in itertools.pairwise(seen)
                                 if b == "lost" and a != "lost")
                run.published = o.frames
                traj = watcher.trajectory(camera)
                np.savez(workdir / f"{camera}.npz", stamps=traj.stamps_s,
                         positions=traj.positions_w, quats=traj.quats_wxyz)
            watcher.close()
    finally:
        for proc in [*publishers, serve]:
            stop_process(proc, 20.0)
        for f in logs:
            f.close()
    return list(runs.values())


def _score(o: CamerasOptions, runs: list[CameraRun], workdir: Path) -> None:
    """ATE of the streamed poses and of the same front end run offline (after streaming,
    so that it does not compete for the cores)."""
    from monoslam.filters.config import FrontendConfig
    from monoslam.service.serve import frontend_factory
    from monoslam.tools.io.evaluation import evaluate
    from monoslam.tools.io.trajectory import Trajectory
    from threadpoolctl import threadpool_limits

    for run in runs:
        source = SyntheticSource(default_synthetic_options(
            frames=o.frames, width=o.width, height=o.height, fps=o.fps, seed=run.seed))
        gt = source.groundtruth
        run.path_m = gt.path_length()
        data = np.load(workdir / f"{run.camera}.npz")
        if len(data["stamps"]) >= 3:
            streamed = Trajectory(data["stamps"], data["positions"], data["quats"])
            run.ate_streamed_m = float(evaluate(gt, streamed, align="sim3").ate_rmse)
        if o.frontend != "ekf":
            continue
        with threadpool_limits(limits=1):
            assert source.camera is not None
            fe = frontend_factory("ekf", FrontendConfig())(source.camera)
            frames = list(source.frames())
            poses = [fe.process(f.image, f.stamp_s, i).T_w_c for i, f in enumerate(frames)]
        offline = Trajectory.from_poses(np.array([f.stamp_s for f in frames]), np.array(poses))
        run.ate_offline_m = float(evaluate(gt, offline, align="sim3").ate_rmse)


def run_cameras(options: CamerasOptions, progress: bool = True) -> CamerasResult:
    """Each camera alone (optional), then all cameras together (see CamerasOptions)."""
    import os

    result = CamerasResult(options=asdict(options), load_before=os.getloadavg())
    seeds = list(range(1, options.cameras + 1))
    workdir = Path(tempfile.mkdtemp(prefix="monoslam-cameras-"))

    def say(text: str) -> None:
        if progress:
            print(text, file=sys.stderr, flush=True)

    if options.alone_first:
        for seed in seeds:
            say(f"camera cam{seed} alone")
            sub = workdir / f"alone{seed}"
            sub.mkdir()
            runs = _stream_cameras(options, [seed], sub)
            _score(dataclasses_replace(options, frontend="none"), runs, sub)
            result.alone.extend(runs)
    say(f"{options.cameras} cameras together")
    sub = workdir / "together"
    sub.mkdir()
    result.together = _stream_cameras(options, seeds, sub)
    result.load_after = os.getloadavg()
    _score(options, result.together, sub)
    return result


def format_cameras(r: CamerasResult) -> str:
    o = r.options
    alone = {run.camera: run for run in r.alone}
    lines = [f"monoslam bench service --cameras {o['cameras']}: {o['frames']} synthetic "
             f"{o['width']}x{o['height']} frames per camera at {o['fps']:g} Hz, one publisher "
             f"process each, front end {o['frontend']} in {o['workers']} workers; load "
             f"average {r.load_before[0]:.1f} before, {r.load_after[0]:.1f} after"]
    for run in r.together:
        ratio = run.ate_streamed_m / run.ate_offline_m if run.ate_offline_m else float("nan")
        line = (f"  {run.camera}: {run.poses}/{run.published} frames became poses "
                f"({100 * run.kept:.1f} %), received {run.received}, dropped {run.dropped}, "
                f"tracking losses {run.losses}, front end median {run.frontend_ms_median:.2f} "
                f"ms; ATE streamed {1000 * run.ate_streamed_m:.1f} mm, offline "
                f"{1000 * run.ate_offline_m:.1f} mm (x{ratio:.2f}) over {run.path_m:.2f} m")
        if run.camera in alone and alone[run.camera].kept > 0:
            a = alone[run.camera]
            line += (f"; alone {a.poses}/{a.published} ({100 * a.kept:.1f} %): together "
                     f"keeps {100 * run.kept / a.kept:.1f} % of it")
        lines.append(line)
    return "\n".join(lines)


# ---------------------------------------------------------------------------- faults
@dataclass(frozen=True)
class FaultsOptions:
    """A small deployment on loopback: a router process, two service instances
    (clients of it, ``--frontend none`` unless changed), two looping synthetic publishers
    (64x48 at 30 Hz). Faults, one after the other: a publisher SIGKILLed (and started
    again), the instance serving a camera SIGKILLed (and started again), the router
    SIGKILLed and started again."""

    frontend: str = "none"
    width: int = 64
    height: int = 48
    fps: float = 30.0
    steady_s: float = 3.0
    timeout_s: float = 20.0


@dataclass
class FaultsResult:
    options: dict[str, Any]
    recovery_s: dict[str, dict[str, float]] = field(default_factory=dict)
    accounting: dict[str, dict[str, int]] = field(default_factory=dict)
    instance_exit_codes: dict[str, int | None] = field(default_factory=dict)


class _Deployment:
    """The processes of the fault bench, addressable by name."""

    def __init__(self, o: FaultsOptions, workdir: Path) -> None:
        self.o = o
        self.port = free_loopback_port()
        self.workdir = workdir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: list[Any] = []

    def _spawn(self, name: str, args: list[str]) -> None:
        log_file = (self.workdir / f"{name}.log").open("ab")
        self._logs.append(log_file)
        self.procs[name] = subprocess.Popen(_cli(*args), stdout=log_file,
                                            stderr=subprocess.STDOUT)

    def router(self) -> None:
        """Start the router and wait until it listens (a zenoh client that cannot reach
        its router at start-up fails to open; once connected it retries on its own)."""
        import socket

        self._spawn("router", ["serve", "--route-only", "--mode", "router", "-l",
                               f"tcp/127.0.0.1:{self.port}", "--no-multicast"])
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.05)
        raise RuntimeError("the router did not start listening")

    def client_config(self, name: str) -> Path:
        """A zenoh config file: a fixed zenoh id per instance (to tell them apart in the
        status), reconnection retries every 100-500 ms (zenoh's default starts at 1 s)."""
        conf = self.workdir / f"{name}.json5"
        zid = {"serveA": "aaaa", "serveB": "bbbb"}.get(name)
        conf.write_text("{" + (f'id: "{zid}", ' if zid else "")
                        + "connect: {retry: {period_init_ms: 100, period_max_ms: 500}}}\n")
        return conf

    def _client_args(self, name: str) -> list[str]:
        return ["--mode", "client", "-e", f"tcp/127.0.0.1:{self.port}", "--no-multicast",
                "--zenoh-config", str(self.client_config(name))]

    def instance(self, name: str) -> None:
        self._spawn(name, ["serve", "--frontend", self.o.frontend, *self._client_args(name)])

    def publisher(self, camera: str) -> None:
        o = self.o
        spec = (f"synthetic:frames=60,width={o.width},height={o.height},fps={o.fps},"
                "supersample=1")
        self._spawn(camera, ["publish", spec, "--camera", camera, "--loop",
                             *self._client_args(camera)])

    def kill(self, name: str) -> None:
        proc = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)

    def close(self) -> dict[str, int | None]:
        codes = {name: stop_process(proc, 20.0) for name, proc in self.procs.items()}
        for f in self._logs:
            f.close()
        return codes


def _time_to_poses(watcher: PoseWatcher, cameras: list[str], t0: float,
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


def run_faults(options: FaultsOptions, progress: bool = True) -> FaultsResult:
    """Run the fault sequence (see FaultsOptions); recovery times in seconds from the
    fault (or from the restart of what was killed) to the next poses."""
    result = FaultsResult(options=asdict(options))
    workdir = Path(tempfile.mkdtemp(prefix="monoslam-faults-"))
    dep = _Deployment(options, workdir)
    cams = ["cam1", "cam2"]
    statuses: dict[tuple[str, str], dict[str, Any]] = {}
    lock = threading.Lock()

    def on_status(m: dict[str, Any]) -> None:
        with lock:
            statuses[(str(m.get("instance")), str(m.get("camera")))] = m

    def say(text: str) -> None:
        if progress:
            print(text, file=sys.stderr, flush=True)

    def owner(camera: str) -> str | None:
        s = watcher.status(camera) or {}
        return s.get("instance")

    try:
        dep.router()
        dep.instance("serveA")
        dep.instance("serveB")
        for c in cams:
            dep.publisher(c)
        settings = dataclasses_replace(loopback_settings(dep.port, listen=False),
                                       mode="client",
                                       config_file=str(dep.client_config("watcher")))
        with open_session(settings) as session:
            watcher = PoseWatcher(session, "*", on_status=on_status)
            if any(np.isnan(v) for v in _time_to_poses(watcher, cams, time.monotonic(),
                                                        120.0, n=30).values()):
                raise RuntimeError(f"the deployment did not start (logs in {workdir})")
            time.sleep(options.steady_s)

            say("fault: publisher cam1 SIGKILLed")
            t0 = time.monotonic()
            dep.kill("cam1")
            others = _time_to_poses(watcher, ["cam2"], t0, options.timeout_s, n=10)
            t1 = time.monotonic()
            dep.publisher("cam1")
            back = _time_to_poses(watcher, ["cam1"], t1, options.timeout_s + 60.0)
            result.recovery_s["publisher_killed"] = {
                "other camera, 10 poses after the kill": others["cam2"],
                "killed camera, from its publisher's restart": back["cam1"]}
            time.sleep(options.steady_s)

            victim = owner("cam2") or "aaaa"
            name = "serveA" if victim == "aaaa" else "serveB"
            say(f"fault: instance {name} (serving cam2) SIGKILLed")
            orphaned = [c for c in cams if owner(c) == victim]
            t0 = time.monotonic()
            dep.kill(name)
            taken = _time_to_poses(watcher, orphaned, t0, options.timeout_s, n=1)
            result.recovery_s["instance_killed"] = {
                f"{c}: next pose (taken over)": taken[c] for c in orphaned}
            dep.instance(name)
            time.sleep(options.steady_s + 3.0)

            say("fault: router SIGKILLed and started again")
            dep.kill("router")
            time.sleep(0.5)
            t0 = time.monotonic()
            dep.router()
            again = _time_to_poses(watcher, cams, t0, options.timeout_s + 10.0)
            result.recovery_s["router_restarted"] = {
                f"{c}: from the router's restart": again[c] for c in cams}
            time.sleep(options.steady_s)
            with lock:
                last = dict(statuses)
            watcher.close()
        for (instance, camera), st in sorted(last.items()):
            result.accounting[f"{instance}/{camera}"] = {
                "received": int(st.get("frames_received", 0)),
                "processed": int(st.get("frames_processed", 0)),
                "dropped": int(st.get("frames_dropped", 0)),
                "sequence_gaps": int(st.get("sequence_gaps", 0)),
                "stream_restarts": int(st.get("stream_restarts", 0)),
                "in_flight": int(st.get("frames_received", 0)) - int(
                    st.get("frames_processed", 0)) - int(st.get("frames_dropped", 0)),
                **{f"dropped_{k}": int(v) for k, v in (st.get("dropped") or {}).items()},
            }
    finally:
        result.instance_exit_codes = dep.close()
    return result


def format_faults(r: FaultsResult) -> str:
    lines = ["monoslam bench service --faults: router + 2 instances + 2 publishers "
             "(loopback, zenoh clients of the router)"]
    for fault, times in r.recovery_s.items():
        lines.append(f"  {fault}: " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()))
    lines.append("  last status of each instance and camera (received = processed + dropped "
                 "+ in flight; sequence gaps = frames that never arrived):")
    for key, counts in r.accounting.items():
        lines.append(f"    {key}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    lines.append(f"  exit codes at the end (SIGINT): {r.instance_exit_codes}")
    return "\n".join(lines)
