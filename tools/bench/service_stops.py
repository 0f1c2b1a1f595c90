"""``monoslam bench service --stops N``: a terminal's Ctrl-C, ``N`` times.

Per stop, on loopback: ``monoslam serve`` (the EKF with its keyframe map, a map
directory shared by the stops, ``--out``) started in a process group of its own
(``setsid``), a looping synthetic publisher (one for all the stops, in another group),
and ``wait_s`` (a range: each stop a delay of its own) after the service began serving
the camera, SIGINT to the whole group (``kill -INT -PGID``, what a terminal sends).
Measured from outside: seconds until no process of the group is left (the service, its
camera and spare workers, their map workers), the service's exit code, whether its log
shows a traceback or a worker restart, the poses of the saved trajectory, and how many
map workers were killed in the stop (rather than ending after their last save).
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from monoslam.service.session import free_loopback_port
from monoslam.tools.bench.harness import cli, load_average, printer

_BAD_LOG = ("Traceback", "ended unexpectedly", "KeyboardInterrupt")
_MAP_KILLED = "map worker did not stop"
"""``backends/mapping/worker.MapWorker.close``'s line: killed, maybe before its last save."""


@dataclass(frozen=True)
class StopsOptions:
    stops: int = 10
    wait_s: tuple[float, float] = (3.0, 5.0)
    target_s: float = 2.0
    timeout_s: float = 15.0


@dataclass
class Stop:
    processes: int = 0
    gone_s: float = float("nan")
    exit_code: int | None = None
    left: int = 0
    bad_log: list[str] = field(default_factory=list)
    poses_saved: int = -1
    map_workers_killed: int = 0


@dataclass
class StopsResult:
    options: dict[str, Any]
    stops: list[Stop] = field(default_factory=list)
    load_before: tuple[float, float, float] = (0.0, 0.0, 0.0)
    load_after: tuple[float, float, float] = (0.0, 0.0, 0.0)


def group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid`` (Linux /proc)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(stat[2]) == pgid and stat[0] not in ("Z", "X"):
            pids.append(int(entry))
    return pids


def _poses(path: Path) -> int:
    if not path.is_file():
        return -1
    return sum(1 for line in path.read_text().splitlines()
               if line.strip() and not line.startswith("#"))


def _one_stop(o: StopsOptions, i: int, port: int, workdir: Path, config: Path,
              wait_s: float) -> Stop:
    stop = Stop()
    log = workdir / f"serve{i}.log"
    out = workdir / f"trajectory{i}.txt"
    with log.open("wb") as f:
        proc = subprocess.Popen(cli("serve", "--config", str(config), "-l",
                                    f"tcp/127.0.0.1:{port}", "--no-multicast", "--out",
                                    str(out)),
                                stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    pgid = proc.pid
    try:
        deadline = time.monotonic() + 120.0
        while b"serving camera cam0" not in log.read_bytes():
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError(f"the service did not serve the camera (see {log})")
            time.sleep(0.1)
        time.sleep(wait_s)
        stop.processes = len(group_members(pgid))
        t0 = time.monotonic()
        os.killpg(pgid, signal.SIGINT)
        while group_members(pgid) and time.monotonic() - t0 < o.timeout_s:
            time.sleep(0.01)
        stop.gone_s = round(time.monotonic() - t0, 3)
        stop.exit_code = proc.wait(5.0)
    finally:
        left = group_members(pgid)
        stop.left = len(left)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.wait(5.0)
    text = log.read_text(errors="replace")
    stop.bad_log = [k for k in _BAD_LOG if k in text]
    stop.poses_saved = _poses(out)
    stop.map_workers_killed = text.count(_MAP_KILLED)
    return stop


def run_stops(options: StopsOptions, progress: bool = True) -> StopsResult:
    """The ``stops`` group signals (module docstring)."""
    import numpy as np

    say = printer(progress)
    result = StopsResult(options=asdict(options), load_before=load_average())
    workdir = Path(tempfile.mkdtemp(prefix="monoslam-stops-"))
    port = free_loopback_port()
    retry = workdir / "publisher.json5"
    retry.write_text("{connect: {retry: {period_init_ms: 100, period_max_ms: 100}}}\n")
    config = workdir / "serve.yaml"
    config.write_text(f"service: {{map_dir: '{workdir / 'maps'}'}}\n")
    publisher = subprocess.Popen(
        cli("publish", "synthetic:frames=150,width=320,height=240", "--loop", "-e",
            f"tcp/127.0.0.1:{port}", "--no-multicast", "--zenoh-config", str(retry),
            "--camera", "cam0"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    rng = np.random.default_rng(0)
    try:
        for i in range(options.stops):
            stop = _one_stop(options, i, port, workdir, config,
                             float(rng.uniform(*options.wait_s)))
            result.stops.append(stop)
            say(format_stop(i, stop))
    finally:
        os.killpg(publisher.pid, signal.SIGKILL)
        publisher.wait(5.0)
    result.load_after = load_average()
    return result


def format_stop(i: int, s: Stop) -> str:
    return (f"  stop {i + 1}: {s.processes} processes, all gone {s.gone_s:.2f} s after the "
            f"SIGINT, exit code {s.exit_code}, {s.left} left, log "
            f"{', '.join(s.bad_log) or 'clean'}, {s.poses_saved} poses saved, "
            f"{s.map_workers_killed} map workers killed in the stop")


def format_stops(r: StopsResult) -> str:
    o = r.options
    gone = [s.gone_s for s in r.stops]
    ok = sum(s.gone_s <= o["target_s"] and not s.bad_log and s.left == 0 and s.exit_code == 0
             for s in r.stops)
    lines = [f"monoslam bench service --stops: SIGINT to serve's process group, "
             f"{len(r.stops)} stops; load average {r.load_before[0]:.1f} before, "
             f"{r.load_after[0]:.1f} after"]
    lines += [format_stop(i, s) for i, s in enumerate(r.stops)]
    if gone:
        lines.append(f"  all processes gone: median {sorted(gone)[len(gone) // 2]:.2f} s, "
                     f"worst {max(gone):.2f} s; within {o['target_s']:g} s, exit 0, no "
                     f"traceback: {ok} of {len(r.stops)}; a map worker killed in the "
                     f"stop (its last save cut): {sum(s.map_workers_killed > 0 for s in r.stops)}"
                     f" of {len(r.stops)}")
    return "\n".join(lines)
