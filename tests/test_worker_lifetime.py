"""A worker process ends when its parent is SIGKILLed (backends/orphan_guard.py): the
keyframe map's MapWorker and the BackendWorker."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from monoslam.backends.orphan_guard import next_message, parent_alive

# The parent: starts one worker, waits until it answers, prints its pid, then sleeps
# (bounded, so a failed test leaves nothing running for long).
_PARENT = """
import sys, time
from monoslam.filters.camera import CameraModel
camera = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)
if sys.argv[1] == "map":
    from monoslam.backends.map_config import KeyframeMapConfig
    from monoslam.backends.map_worker import MapWorker
    worker = MapWorker(camera, KeyframeMapConfig())
    worker.summary()
    pid = worker.pid
else:
    from monoslam.backends.config import BackendConfig
    from monoslam.backends.worker import BackendWorker
    worker = BackendWorker(camera, BackendConfig(kind="isam2", worker="process"))
    worker.wait_ready()
    pid = worker._runner.pid
print(pid, flush=True)
time.sleep(60)
"""


def _running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie (an orphan's reaper may be slow)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
@pytest.mark.parametrize("kind", ["map", "backend"])
def test_worker_exits_when_its_parent_is_killed(kind: str) -> None:
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, kind], stdout=subprocess.PIPE,
                              text=True)
    worker_pid = None
    try:
        assert parent.stdout is not None
        worker_pid = int(parent.stdout.readline())
        assert _running(worker_pid)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 15.0  # it polls every 0.5 s
        while _running(worker_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _running(worker_pid), f"{kind} worker {worker_pid} outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(timeout=10)
        if worker_pid is not None and _running(worker_pid):
            os.kill(worker_pid, signal.SIGKILL)


def test_next_message_gives_none_once_the_parent_is_not_ours() -> None:
    import queue

    q: queue.Queue[int] = queue.Queue()
    q.put(3)
    assert next_message(q, os.getppid(), "test", poll_s=0.01) == 3
    q.put(4)
    assert next_message(q, None, "test", poll_s=0.01) == 4  # a thread's worker: not watched
    assert parent_alive(None) and parent_alive(os.getppid())
    q.put(5)  # waiting, but the parent is not the one given: gone
    assert next_message(q, os.getppid() + 10_000_000, "test", poll_s=0.01) is None
