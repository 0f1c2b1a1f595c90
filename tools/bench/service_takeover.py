"""``monoslam bench service --takeover``: the owning instance SIGKILLed, ``runs`` times.

Per run, on loopback: a zenoh router (this process), two ``monoslam serve`` instances
(zenoh clients of it, fixed zenoh ids, the EKF front end with its keyframe map, the
service's default settings but for a shared ``service.map_dir``) and a camera published
from this process: a rendered sequence (``frames`` of ``motion``) at ``fps``, then its
last image again and again (a camera standing still), timestamps always increasing.
``kill_after_s`` (a range; each run its own delay, seeded) after the moving frames have
been sent (and once the owner's status counts ``min_keyframes`` in its map), the
instance that owns the camera (its fleet token) is SIGKILLed. Measured
from outside, in this process's clock: seconds from the kill to the next pose of the
other instance and to its next valid pose, whether that pose relocalised in the loaded
map or a new map started, and its distance to the owner's trajectory: both are mapped to
the ground truth's frame by the similarity fitted on the owner's poses before the kill
(Umeyama), and the distance is between the taker's first valid pose and the owner's
pose of the same frame, or its last pose (the camera stands still), in metres. From the
taker's log (wall clock, ms): when it began serving the camera and when its map was
loaded.
"""

from __future__ import annotations

import json
import re
import signal
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.service.client import PoseWatcher
from monoslam.service.config import ZenohSettings
from monoslam.service.image_publisher import ImagePublisher, PublishOptions
from monoslam.service.session import free_loopback_port, open_session
from monoslam.tools.bench.harness import ChildProcess, load_average, printer

CAMERA = "cam0"
_ZIDS = ("aaaa", "bbbb")
_TAKER_DELAY_S = 0.1
"""Poses arriving this long after the kill come from the other instance (the owner's
last poses in flight arrive within milliseconds; a claim alone waits 0.25 s)."""
_LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")
_LOG_EVENTS = {
    "serving": "serving camera " + CAMERA,
    "worker": f"camera {CAMERA}: worker process",
    "map_loaded": "keyframe map loaded from",
}


@dataclass(frozen=True)
class TakeoverOptions:
    """The sequence, the runs and their bounds (module docstring)."""

    runs: int = 5
    frames: int = 240
    min_keyframes: int = 4
    width: int = 320
    height: int = 240
    fps: float = 30.0
    motion: str = "smooth"
    seed: int = 3
    kill_after_s: tuple[float, float] = (0.5, 1.5)
    timeout_s: float = 20.0
    target_s: float = 2.0
    target_m: float = 0.05


@dataclass
class TakeoverRun:
    """One kill. Times in seconds from the kill (nan: never), distances in metres."""

    owner: str = ""
    taker: str = ""
    kill_after_motion_s: float = 0.0
    first_pose_s: float = float("nan")
    first_valid_s: float = float("nan")
    relocalised: bool = False
    state: str = ""
    to_owner_m: float = float("nan")
    owner_alignment_rms_m: float = float("nan")
    log_s: dict[str, float] = field(default_factory=dict)
    error: str = ""

    def meets(self, target_s: float, target_m: float) -> bool:
        """Relocalised, within ``target_s`` of the kill and ``target_m`` of the owner."""
        return (self.relocalised and self.first_valid_s <= target_s
                and self.to_owner_m <= target_m)


@dataclass
class TakeoverResult:
    options: dict[str, Any]
    runs: list[TakeoverRun] = field(default_factory=list)
    load_before: tuple[float, float, float] = (0.0, 0.0, 0.0)
    load_after: tuple[float, float, float] = (0.0, 0.0, 0.0)


class StillAfterEnd:
    """Publishes ``frames`` (stamp, image) at ``fps``, then the last image again and
    again (a camera standing still), timestamps always increasing, until closed."""

    def __init__(self, publisher: ImagePublisher, frames: list[tuple[float, np.ndarray]],
                 fps: float) -> None:
        self.publisher = publisher
        self._frames = frames
        self._dt = 1.0 / fps
        self.sent = 0
        self.motion_end_s = float("nan")  # monotonic time the last moving frame was sent
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="still-after-end", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            delay = t0 + self.sent * self._dt - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            _, gray = self._frames[min(self.sent, len(self._frames) - 1)]
            try:
                self.publisher.publish(gray, self.sent * self._dt)
            except Exception:  # the session closed under it (a failed run's clean-up)
                return
            self.sent += 1
            if self.sent == len(self._frames):
                self.motion_end_s = time.monotonic()

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(5.0)
        self.publisher.close()


def _owner(session: Any) -> str | None:
    replies = session.liveliness().get(f"monoslam/@fleet/owner/{CAMERA}/*", timeout=0.5)
    zids = [str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None]
    return zids[0] if len(zids) == 1 else None


def _instances(session: Any) -> set[str]:
    replies = session.liveliness().get("monoslam/@fleet/instance/*", timeout=0.5)
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}


def log_events(path: Path, since_wall_s: float) -> dict[str, float]:
    """Wall-clock seconds after ``since_wall_s`` of the first log line of each
    :data:`_LOG_EVENTS` event written after it (a ``monoslam serve`` log)."""
    out: dict[str, float] = {}
    for line in path.read_text(errors="replace").splitlines():
        m = _LOG_TIME.match(line)
        if m is None:
            continue
        t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
        if t < since_wall_s - 0.002:
            continue
        for name, text in _LOG_EVENTS.items():
            if name not in out and text in line:
                out[name] = round(t - since_wall_s, 3)
    return out


def frame_index(stamp_s: float, fps: float, n_frames: int) -> int:
    """The sequence frame shown at ``stamp_s`` (the last one once the camera stands)."""
    return min(round(stamp_s * fps), n_frames - 1)


def distance_to_owner(owner: list[dict[str, Any]], first: dict[str, Any],
                      truth_w: np.ndarray, fps: float) -> tuple[float, float]:
    """(distance in metres from ``first``'s position to the owner's pose of the same
    sequence frame, alignment RMS in metres): both mapped by the similarity that fits
    the owner's positions to the ground truth ``truth_w`` (N, 3) of their frames."""
    from monoslam.filters.sim3 import umeyama

    n = len(truth_w)
    idx = np.array([frame_index(m["stamp_s"], fps, n) for m in owner])
    p_owner = np.array([m["position_w"] for m in owner], dtype=np.float64)
    s = umeyama(p_owner, truth_w[idx])
    mapped = s.apply(p_owner)
    rms = float(np.sqrt(np.mean(np.sum((mapped - truth_w[idx]) ** 2, axis=1))))
    k = frame_index(first["stamp_s"], fps, n)
    same = np.flatnonzero(idx == k)
    ref = mapped[same[-1]] if same.size else truth_w[k]
    p = np.asarray(first["position_w"], dtype=np.float64)
    return float(np.linalg.norm(s.apply(p) - ref)), rms


def _serve(workdir: Path, zid: str, config: Path, port: int) -> ChildProcess:
    zconf = workdir / f"{zid}.json5"
    zconf.write_text(f'{{id: "{zid}"}}\n')
    return ChildProcess(workdir, f"serve-{zid}", "serve", "--config", str(config),
                        "--mode", "client", "-e", f"tcp/127.0.0.1:{port}", "--no-multicast",
                        "--zenoh-config", str(zconf))


def _one_run(o: TakeoverOptions, i: int, seq: Any, frames: list[tuple[float, np.ndarray]],
             port: int, workdir: Path, delay_s: float) -> TakeoverRun:
    run = TakeoverRun(kill_after_motion_s=round(delay_s, 3))
    rundir = workdir / f"run{i}"
    rundir.mkdir()
    config = rundir / "serve.yaml"
    config.write_text(f"service: {{map_dir: '{rundir / 'maps'}'}}\n")
    poses: list[tuple[float, dict[str, Any]]] = []
    lock = threading.Lock()

    def on_pose(message: dict[str, Any]) -> None:
        with lock:
            poses.append((time.monotonic(), message))

    procs = {z: _serve(rundir, z, config, port) for z in _ZIDS}
    settings = ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",),
                             multicast_scouting=False)
    camera: StillAfterEnd | None = None
    try:
        with open_session(settings) as session:
            watcher = PoseWatcher(session, CAMERA, on_pose=on_pose)
            deadline = time.monotonic() + 120.0
            while _instances(session) < set(_ZIDS):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the instances did not start (logs in {rundir})")
                time.sleep(0.2)
            publisher = ImagePublisher(session, PublishOptions(camera=CAMERA), seq.camera)
            if not publisher.wait_for_subscriber(10.0, threading.Event()):
                raise RuntimeError("no instance subscribed to the camera")
            camera = StillAfterEnd(publisher, frames, o.fps)
            deadline = time.monotonic() + len(frames) / o.fps + 60.0

            def keyframes() -> int:
                kmap = (watcher.status(CAMERA) or {}).get("keyframe_map") or {}
                return int(kmap.get("keyframes", 0))

            # the camera has moved through the whole sequence, its map holds keyframes
            while not (camera.sent > len(frames) and keyframes() >= o.min_keyframes
                       and time.monotonic() >= camera.motion_end_s + delay_s):
                if time.monotonic() > deadline:
                    raise RuntimeError("the sequence was not sent in time")
                time.sleep(0.01)
            owner = _owner(session)
            if owner is None:
                raise RuntimeError("no single owner of the camera")
            run.owner, run.taker = owner, next(z for z in _ZIDS if z != owner)
            killed_wall = time.time()
            killed = time.monotonic()
            procs[owner].proc.send_signal(signal.SIGKILL)
            deadline = killed + o.timeout_s
            first_valid: dict[str, Any] | None = None
            while first_valid is None and time.monotonic() < deadline:
                time.sleep(0.01)
                with lock:
                    after = [(t, m) for t, m in poses if t > killed + _TAKER_DELAY_S]
                if after and np.isnan(run.first_pose_s):
                    run.first_pose_s = round(after[0][0] - killed, 3)
                valid = [(t, m) for t, m in after if m.get("valid") and m.get("position_w")]
                if valid:
                    run.first_valid_s = round(valid[0][0] - killed, 3)
                    first_valid = valid[0][1]
            procs[owner].proc.wait(10)
            camera.close()
            watcher.close()
            with lock:
                before = [m for t, m in poses if t <= killed and m.get("valid")
                          and m.get("position_w") and None not in m["position_w"]]
            if first_valid is not None:
                run.relocalised = bool(first_valid.get("relocalised"))
                run.state = str(first_valid.get("state"))
                truth = np.array([seq.pose(k)[:3, 3] for k in range(len(frames))])
                run.to_owner_m, run.owner_alignment_rms_m = (
                    round(v, 4) for v in distance_to_owner(before, first_valid, truth, o.fps))
            run.log_s = log_events(procs[run.taker].log_path, killed_wall)
            with lock, (rundir / "poses.jsonl").open("w") as f:
                for t, m in poses:  # every pose, arrival seconds from the kill
                    f.write(json.dumps({"t_s": round(t - killed, 4), **m}) + "\n")
    except Exception as exc:  # one failed run is reported, the others still run
        run.error = f"{type(exc).__name__}: {exc}"
        if camera is not None:
            camera.close()
    finally:
        for proc in procs.values():
            proc.stop(20.0)
    return run


def run_takeover(options: TakeoverOptions, progress: bool = True) -> TakeoverResult:
    """The ``runs`` kills (module docstring)."""
    from monoslam.tools.io.synth import SynthOptions, generate

    say = printer(progress)
    result = TakeoverResult(options=asdict(options), load_before=load_average())
    seq = generate(SynthOptions(width=options.width, height=options.height,
                                frames=options.frames, fps=options.fps,
                                motion=options.motion, seed=options.seed))
    frames = list(seq.frames())
    rng = np.random.default_rng(options.seed)
    workdir = Path(tempfile.mkdtemp(prefix="monoslam-takeover-"))
    port = free_loopback_port()
    router = ZenohSettings(mode="router", listen=(f"tcp/127.0.0.1:{port}",),
                           multicast_scouting=False)
    with open_session(router):
        for i in range(options.runs):
            delay = float(rng.uniform(*options.kill_after_s))
            run = _one_run(options, i, seq, frames, port, workdir, delay)
            result.runs.append(run)
            say(format_run(i, run))
    result.load_after = load_average()
    return result


def format_run(i: int, r: TakeoverRun) -> str:
    if r.error:
        return f"  run {i + 1}: error: {r.error}"
    how = "relocalised" if r.relocalised else f"new map ({r.state})"
    logs = ", ".join(f"{k} {v:.2f} s" for k, v in r.log_s.items())
    return (f"  run {i + 1}: {r.owner} killed {r.kill_after_motion_s:.2f} s after the motion; "
            f"{r.taker}: first pose {r.first_pose_s:.2f} s, first valid pose "
            f"{r.first_valid_s:.2f} s, {how}, {100 * r.to_owner_m:.1f} cm from the owner's "
            f"trajectory (owner aligned to the truth: RMS {100 * r.owner_alignment_rms_m:.1f} "
            f"cm); taker's log: {logs}")


def format_takeover(result: TakeoverResult) -> str:
    o = result.options
    runs = result.runs
    lines = [f"monoslam bench service --takeover: {len(runs)} runs, owner SIGKILLed "
             f"{o['kill_after_s'][0]}-{o['kill_after_s'][1]} s after {o['frames']} frames of "
             f"{o['motion']} motion ({o['width']}x{o['height']} at {o['fps']:g} Hz); load "
             f"average {result.load_before[0]:.1f} before, {result.load_after[0]:.1f} after"]
    lines += [format_run(i, r) for i, r in enumerate(runs)]

    def stats(values: list[float], unit: str, scale: float = 1.0) -> str:
        v = np.array(values, dtype=np.float64) * scale
        if not v.size:
            return "none"
        worst = float(np.nan) if np.isnan(v).any() else float(np.max(v))
        return f"median {np.nanmedian(v):.2f} {unit}, worst {worst:.2f} {unit}"

    lines.append("  first pose after the kill: " + stats([r.first_pose_s for r in runs], "s"))
    lines.append("  first valid pose after the kill: "
                 + stats([r.first_valid_s for r in runs], "s"))
    lines.append("  distance to the owner's trajectory: "
                 + stats([r.to_owner_m for r in runs], "cm", 100.0))
    n_ok = sum(r.meets(o['target_s'], o['target_m']) for r in runs)
    lines.append(f"  relocalised in the owner's map: {sum(r.relocalised for r in runs)} of "
                 f"{len(runs)}; within {o['target_s']:g} s and {100 * o['target_m']:g} cm: "
                 f"{n_ok} of {len(runs)}")
    return "\n".join(lines)
