"""Process state read from ``/proc`` for the tests that watch worker processes end
(Linux only: those tests skip without ``/proc``)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path


def running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie or dead (an exited orphan waits for
    pid 1 to reap it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def cpu_s(pid: int) -> float:
    """User + system CPU time of ``pid`` so far, s (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def kill_parent_and_wait_for_worker(parent: subprocess.Popen[bytes], worker_pid: int,
                                    timeout_s: float, step_s: float) -> bool:
    """SIGKILL ``parent`` and wait up to ``timeout_s`` for ``worker_pid`` to end (polled
    every ``step_s``). True when it ended."""
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=10)
    deadline = time.monotonic() + timeout_s
    while running(worker_pid) and time.monotonic() < deadline:
        time.sleep(step_s)
    return not running(worker_pid)


def reap(parent: subprocess.Popen[bytes], worker_pid: int | None) -> None:
    """Kill whatever a test's parent and worker left running."""
    if parent.poll() is None:
        parent.kill()
        parent.wait(timeout=10)
    if worker_pid is not None and running(worker_pid):
        os.kill(worker_pid, signal.SIGKILL)
