"""A worker process ends when its parent is SIGKILLed (backends/orphan_guard.py): the
keyframe map's MapWorker and the BackendWorker."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from monoslam.backends import orphan_guard
from monoslam.backends.orphan_guard import next_message, parent_alive, parent_sentinel
from procfs import kill_parent_and_wait_for_worker, reap, running

# The parent: starts one worker, waits until it answers, prints its pid, then sleeps
# (bounded, so a failed test leaves nothing running for long).
_PARENT = """
import sys, time
from monoslam.filters.camera import CameraModel
camera = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)
if sys.argv[1] == "map":
    from monoslam.backends.mapping.config import KeyframeMapConfig
    from monoslam.backends.mapping.worker import MapWorker
    worker = MapWorker(camera, KeyframeMapConfig())
    worker.summary()
    pid = worker.pid
else:
    from monoslam.backends.smoother.config import BackendConfig
    from monoslam.backends.smoother.worker import BackendWorker
    worker = BackendWorker(camera, BackendConfig(kind="isam2", worker="process"))
    worker.wait_ready()
    pid = worker.pid
print(pid, flush=True)
time.sleep(60)
"""


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
@pytest.mark.parametrize("kind", ["map", "backend"])
def test_worker_exits_when_its_parent_is_killed(kind: str) -> None:
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, kind], stdout=subprocess.PIPE,
                              text=True)
    worker_pid = None
    try:
        assert parent.stdout is not None
        worker_pid = int(parent.stdout.readline())
        assert running(worker_pid)
        # it polls every 0.5 s
        assert kill_parent_and_wait_for_worker(parent, worker_pid, 15.0, 0.1), \
            f"{kind} worker {worker_pid} outlived its parent"
    finally:
        reap(parent, worker_pid)


class _FakeParent:
    def __init__(self, sentinel: int) -> None:
        self.sentinel = sentinel


def test_next_message_gives_none_once_the_parent_is_gone(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import queue

    q: queue.Queue[int] = queue.Queue()
    q.put(3)
    assert next_message(q, True, "test", poll_s=0.01) == 3  # pytest: no mp parent to watch
    read_fd, write_fd = os.pipe()  # a parent's sentinel: EOF once its write end closes
    try:
        monkeypatch.setattr(orphan_guard.mp, "parent_process", lambda: _FakeParent(read_fd))
        q.put(4)
        assert next_message(q, True, "test", poll_s=0.01) == 4  # the parent lives
        assert parent_alive(parent_sentinel(True))
        q.put(5)
        assert next_message(q, False, "test", poll_s=0.01) == 5  # a thread: not watched
        assert parent_sentinel(False) is None and parent_alive(None)
        os.close(write_fd)  # the parent dies
        write_fd = -1
        assert not parent_alive(parent_sentinel(True))
        q.put(6)  # waiting, but the parent is gone
        assert next_message(q, True, "test", poll_s=0.01) is None
    finally:
        os.close(read_fd)
        if write_fd >= 0:
            os.close(write_fd)


def _child_waits(inbox: object, outbox: object) -> None:
    """A worker's loop in a child process: the next message, or "gone" when the guard
    gives up on its parent."""
    item = next_message(inbox, True, "test child", poll_s=0.05)
    outbox.put("gone" if item is None else item)  # type: ignore[attr-defined]


@pytest.mark.parametrize("method", ["forkserver", "spawn"])
def test_a_healthy_worker_waits_for_its_message_under_any_start_method(method: str) -> None:
    """Under forkserver the child's parent pid is the fork server's, not the process that
    started it: a guard on ``os.getppid()`` would end a healthy worker at once."""
    import multiprocessing as mp

    ctx = mp.get_context(method)
    inbox, outbox = ctx.Queue(), ctx.Queue()
    child = ctx.Process(target=_child_waits, args=(inbox, outbox), daemon=True)
    child.start()
    try:
        time.sleep(0.5)  # several of the child's poll slices
        inbox.put("hello")
        assert outbox.get(timeout=30) == "hello"
    finally:
        child.join(timeout=10)
        if child.is_alive():
            child.kill()


@pytest.mark.timeout(60)
def test_a_call_to_a_dead_worker_with_a_full_queue_fails_at_once() -> None:
    """The status thread's call must not wait its whole timeout for room in the queue of a
    worker that is gone: it would hold the status (and a stop) for two minutes."""
    import signal

    from monoslam.backends.mapping.config import KeyframeMapConfig
    from monoslam.backends.mapping.worker import MapWorker, MapWorkerError
    from test_service_doubles import CAMERA

    worker = MapWorker(CAMERA, KeyframeMapConfig(queue_size=1))
    try:
        assert worker.pid is not None
        os.kill(worker.pid, signal.SIGKILL)
        worker._process.join(10.0)
        worker._inbox.put_nowait(("summary", -1))  # the queue is full now
        started = time.monotonic()
        with pytest.raises(MapWorkerError, match="gone"):
            worker.summary(timeout_s=30.0)
        assert time.monotonic() - started < 5.0
    finally:
        worker.close(timeout_s=0.5, drain=False)
