"""A camera worker process ends soon after its parent (the service) is SIGKILLed, also
while it is still warming up (backends/orphan_guard.exit_with_parent), not only once it
reads its pipe's end."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from procfs import cpu_s, kill_parent_and_wait_for_worker, reap, running

# The parent: starts one camera worker with a long warm-up, prints its pid, sleeps
# (bounded, so a failed test leaves nothing running for long).
_PARENT = """
import multiprocessing as mp, sys, time
from monoslam.service.workers import WorkerHandle
handle = WorkerHandle(mp.get_context("spawn"), warmup_frames=1000)
print(handle.pid, flush=True)
time.sleep(60)
"""


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_a_warming_up_worker_ends_with_its_killed_parent() -> None:
    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdout=subprocess.PIPE,
                              text=True)
    worker_pid = None
    try:
        assert parent.stdout is not None
        worker_pid = int(parent.stdout.readline())
        deadline = time.monotonic() + 60.0
        # past its imports (about 1 s of CPU), into the warm-up (far more than 10 s of
        # CPU for 1000 frames)
        while cpu_s(worker_pid) < 2.0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert running(worker_pid)
        assert kill_parent_and_wait_for_worker(parent, worker_pid, 5.0, 0.05), \
            f"worker {worker_pid} outlived its parent"
    finally:
        reap(parent, worker_pid)
