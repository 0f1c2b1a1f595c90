"""Clean stops of ``monoslam serve`` (issue 23): SIGINT or SIGTERM to its whole process
group (a terminal's Ctrl-C) or to ``serve`` alone, while a camera with a keyframe map is
served: every process of the group ends, with exit code 0, no traceback and no worker
restarted, and the last trajectory and map are saved.

One service over loopback per case; the stop's duration is printed (the 2 s target is
measured by repeating this, not asserted: the machine may be loaded).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from monoslam.service.client import PoseWatcher
from monoslam.tools.io.synth import SynthOptions
from procfs import running
from test_service_doubles import wait_until
from test_service_fleet import client, router
from test_service_map import StillAfterEnd
from test_service_net import free_port

from tests.renders import rendered

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="process groups")


@pytest.fixture(scope="module")
def room() -> Any:
    # rendered once per test process, shared with the other service files (tests/renders.py)
    return rendered(SynthOptions(width=320, height=240, frames=90, motion="smooth", seed=3))


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.timeout(240)
@pytest.mark.parametrize(("sig", "whole_group"), [(signal.SIGINT, True),
                                                   (signal.SIGTERM, False)])
def test_serve_stops_cleanly_and_saves(room: Any, tmp_path: Path, sig: int,
                                       whole_group: bool) -> None:
    port = free_port()
    maps = tmp_path / "maps"
    config = tmp_path / "serve.yaml"
    config.write_text(f"service: {{map_dir: '{maps}', map_save_period_s: 0.5, "
                      "status_period_s: 0.2, map_rate_hz: 0}\n")
    traj = tmp_path / "traj.tum"
    log_path = tmp_path / "serve.log"
    with router(port) as hub:
        proc = subprocess.Popen(
            [sys.executable, "-m", "monoslam.tools.cli", "serve", "--config", str(config),
             "--mode", "client", "-e", f"tcp/127.0.0.1:{port}", "--no-multicast",
             "--out", str(traj)],
            stdout=subprocess.DEVNULL, stderr=log_path.open("wb"),
            start_new_session=True)  # its own process group, as a terminal's job
        session = client(port)
        camera = StillAfterEnd(session, room)
        try:
            watcher = PoseWatcher(session, "cam0")
            assert camera.publisher.wait_for_subscriber(60.0, threading.Event())
            camera.start()

            def mapped() -> bool:
                kmap = (watcher.status("cam0") or {}).get("keyframe_map") or {}
                return int(kmap.get("saves", 0)) >= 1 and watcher.pose_count("cam0") > 30

            assert wait_until(mapped, 120.0, 0.1), watcher.status("cam0")
            t0 = time.monotonic()
            if whole_group:
                os.killpg(proc.pid, sig)
            else:
                proc.send_signal(sig)
            code = proc.wait(30.0)
            took_s = time.monotonic() - t0
            assert wait_until(lambda: not _group_alive(proc.pid), 10.0, 0.05)
            print(f"stop ({signal.Signals(sig).name}, "
                  f"{'group' if whole_group else 'serve alone'}): {took_s:.2f} s")
            watcher.close()
        finally:
            camera.close()
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5.0)
            session.close()
        del hub
    log = log_path.read_text(errors="replace")
    assert code == 0, log[-3000:]
    assert "Traceback" not in log and "KeyboardInterrupt" not in log, log[-3000:]
    assert "starting another" not in log, log[-3000:]
    rows = [r for r in traj.read_text().splitlines() if r and not r.startswith("#")]
    assert len(rows) > 30
    assert (maps / "cam0.npz").is_file()


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (started from any of its threads)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


@pytest.mark.timeout(240)
def test_workers_of_a_sigkilled_service_exit(room: Any, tmp_path: Path) -> None:
    """serve SIGKILLed: its camera worker and that worker's keyframe-map worker end by
    themselves (their parent's pipe closes / sentinel fires); the time is printed."""
    port = free_port()
    config = tmp_path / "serve.yaml"
    config.write_text(f"service: {{map_dir: '{tmp_path / 'maps'}', status_period_s: 0.2, "
                      "map_rate_hz: 0}\n")
    with router(port) as hub:
        proc = subprocess.Popen(
            [sys.executable, "-m", "monoslam.tools.cli", "serve", "--config", str(config),
             "--mode", "client", "-e", f"tcp/127.0.0.1:{port}", "--no-multicast"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        session = client(port)
        camera = StillAfterEnd(session, room)
        workers: list[int] = []
        try:
            watcher = PoseWatcher(session, "cam0")
            assert camera.publisher.wait_for_subscriber(60.0, threading.Event())
            camera.start()

            def mapped() -> bool:
                kmap = (watcher.status("cam0") or {}).get("keyframe_map") or {}
                return int(kmap.get("keyframes", 0)) >= 1

            assert wait_until(mapped, 120.0, 0.1), watcher.status("cam0")
            worker = int((watcher.status("cam0") or {})["worker"]["pid"])
            workers = [worker, *_children(worker)]
            assert len(workers) >= 2  # the camera worker and its map worker at least
            proc.kill()
            proc.wait(10.0)
            t0 = time.monotonic()
            assert wait_until(lambda: not any(running(p) for p in workers), 20.0), \
                [p for p in workers if running(p)]
            print(f"workers of the SIGKILLed service gone after {time.monotonic() - t0:.2f} s")
            watcher.close()
        finally:
            camera.close()
            for pid in workers:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            session.close()
        del hub


# --------------------------------------------------------------------------- bounded stop
def test_pool_closed_while_it_starts_a_worker_for_a_camera_stops_that_worker() -> None:
    """No spare ready: take() starts a worker for the camera; the pool closes before
    that worker is ready. The worker is stopped (no process left for multiprocessing to
    join at exit, for ever) and take() fails instead of handing it out."""
    import multiprocessing as mp

    from monoslam.service.workers import WorkerPool

    before = {p.pid for p in mp.active_children()}
    pool = WorkerPool(spare=0)
    outcome: list[object] = []

    def take() -> None:
        try:
            outcome.append(pool.take("cam0"))
        except RuntimeError as exc:
            outcome.append(exc)

    taker = threading.Thread(target=take, daemon=True)
    taker.start()
    assert wait_until(lambda: {p.pid for p in mp.active_children()} - before, 30.0, 0.01)
    started = [p for p in mp.active_children() if p.pid not in before]
    pool.close()
    taker.join(30.0)
    assert not taker.is_alive()
    assert len(outcome) == 1 and isinstance(outcome[0], RuntimeError), outcome
    assert wait_until(lambda: not any(running(int(p.pid or 0)) for p in started), 10.0)


_STUCK_STOP = """
import multiprocessing as mp, threading, time
from monoslam.service.serve import StopDeadline

def sleep_for_ever():
    threading.Event().wait()

if __name__ == "__main__":
    child = mp.get_context("spawn").Process(target=sleep_for_ever, daemon=False)
    child.start()
    print(child.pid, flush=True)
    StopDeadline(1.0).start()
    threading.Event().wait()  # a stop stuck for ever
"""


@pytest.mark.timeout(60)
def test_a_stuck_stop_ends_the_process_and_its_workers(tmp_path: Path) -> None:
    """A stop that cannot finish (here: the main thread waits for ever and a worker
    process nobody stops is running) ends after StopDeadline's deadline: exit code 1,
    the threads' stacks printed, the worker killed."""
    script = tmp_path / "stuck.py"
    script.write_text(_STUCK_STOP)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, timeout=50)
    err = proc.stderr.decode(errors="replace")
    assert proc.returncode == 1, err
    assert "the stop did not finish within 1 s" in err
    assert "Thread 0x" in err and "stuck.py" in err  # faulthandler's stacks
    child = int(proc.stdout.split()[0])
    assert wait_until(lambda: not running(child), 10.0)


def test_reap_children_kills_a_worker_left_running() -> None:
    """serve's last step: a worker process still running after the stop is killed
    (multiprocessing would join it at exit without a bound)."""
    import multiprocessing as mp

    from monoslam.service.serve import reap_children

    child = mp.get_context("spawn").Process(target=_sleep_for_ever, daemon=False)
    child.start()
    try:
        assert child.pid in reap_children(0.2)
        assert not child.is_alive()
    finally:
        if child.is_alive():
            child.kill()


def _sleep_for_ever() -> None:
    threading.Event().wait()
