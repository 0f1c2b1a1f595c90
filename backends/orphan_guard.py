"""A worker process that ends when the process that started it is gone.

A spawned worker (the keyframe map's ``MapWorker``, the ``BackendWorker``) is a daemon of
its parent: it is terminated when the parent exits normally, but a SIGKILLed (or crashed)
parent runs no clean-up, and a worker blocked on its queue would run on forever, orphaned.
So the worker waits for its next message in short slices and checks between them whether
its parent is still alive, on the parent's sentinel (``multiprocessing.parent_process()
.sentinel``: the read end of a pipe whose write end only the parent holds, so it becomes
readable, at EOF, when the parent dies, however it dies). This works with every start
method: comparing ``os.getppid()`` with the parent's pid would not, since under
``forkserver`` the child's parent is the fork server. It notices within ``poll_s`` while
idle, and after the call in progress while busy. :func:`exit_with_parent` instead
watches from a thread of its own and ends the process at once, busy or not (a camera
worker process: ``service/workers.py``).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import threading
import time
from multiprocessing.connection import wait
from typing import Any

log = logging.getLogger(__name__)

POLL_S = 0.2


def parent_sentinel(watch_parent: bool) -> int | None:
    """The sentinel of this process's multiprocessing parent; None when not watched
    (``watch_parent`` False, e.g. a worker thread) or when this process was not started by
    :mod:`multiprocessing` (nothing to watch)."""
    parent = mp.parent_process() if watch_parent else None
    return None if parent is None else int(parent.sentinel)


def parent_alive(sentinel: int | None) -> bool:
    """True while the parent whose ``sentinel`` (from :func:`parent_sentinel`; None: not
    watched) is given lives: its sentinel is not yet readable."""
    return sentinel is None or not wait([sentinel], timeout=0)


def next_message(inbox: Any, watch_parent: bool, who: str, *others: Any,
                 poll_s: float = POLL_S) -> Any:
    """The next item of ``inbox`` (a multiprocessing or ``queue`` Queue), waiting as long
    as it takes while the parent lives (watched only when ``watch_parent``). None when the
    parent is gone: then it is logged as ``who``'s exit, and ``inbox`` and the ``others``
    queues are abandoned (not flushed at exit: their reader is dead, and joining a feeder
    thread on a full pipe would hang). The workers' messages are never None."""
    sentinel = parent_sentinel(watch_parent)
    while parent_alive(sentinel):
        try:
            return inbox.get(timeout=poll_s)
        except queue.Empty:
            continue
    abandon_queues(who, inbox, *others)
    return None


def exit_with_parent(who: str, delay_s: float = 0.0) -> threading.Thread | None:
    """End this process ``delay_s`` after its multiprocessing parent is gone, whatever
    it is doing then (importing, warming up, blocked in a call): a daemon thread blocks
    on the parent's sentinel (no polling), logs ``who``'s exit and calls ``os._exit``.
    The thread, or None when this process has no multiprocessing parent. A worker with
    an orderly stop of its own for that case (a pipe that closes) gets ``delay_s`` for
    it."""
    parent = mp.parent_process()
    if parent is None:
        return None
    sentinel = parent.sentinel

    def watch() -> None:
        wait([sentinel])
        log.warning("%s: its parent process is gone; exiting", who)
        time.sleep(delay_s)
        os._exit(0)

    thread = threading.Thread(target=watch, name="orphan-guard", daemon=True)
    thread.start()
    return thread


def abandon_queues(who: str, *queues: Any) -> None:
    """The parent is gone: log ``who``'s exit and abandon its ``queues`` (None entries
    skipped): not flushed at exit, since their reader is dead and joining a feeder thread
    on a full pipe would hang."""
    log.warning("%s: its parent process is gone; exiting", who)
    for q in queues:
        cancel = getattr(q, "cancel_join_thread", None)
        if cancel is not None:
            cancel()
