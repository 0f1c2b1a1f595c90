"""A worker process that ends when the process that started it is gone.

A spawned worker (the keyframe map's ``MapWorker``, the ``BackendWorker``) is a daemon of
its parent: it is terminated when the parent exits normally, but a SIGKILLed (or crashed)
parent runs no clean-up, and a worker blocked on its queue would run on forever, orphaned.
So the worker waits for its next message in short slices and checks between them that its
parent is still the one that started it (``os.getppid()``: an orphan is re-parented to
init or a sub-reaper, so the parent pid changes). It notices within ``poll_s`` while idle,
and after the call in progress while busy.
"""

from __future__ import annotations

import logging
import os
import queue
from typing import Any

log = logging.getLogger(__name__)

POLL_S = 0.5


def parent_alive(parent_pid: int | None) -> bool:
    """True while ``parent_pid`` (None: not watched, e.g. a worker thread) is this
    process's parent."""
    return parent_pid is None or os.getppid() == parent_pid


def next_message(inbox: Any, parent_pid: int | None, who: str, *others: Any,
                 poll_s: float = POLL_S) -> Any:
    """The next item of ``inbox`` (a multiprocessing or ``queue`` Queue), waiting as long
    as it takes while the parent lives. None when the parent is gone: then it is logged
    as ``who``'s exit, and ``inbox`` and the ``others`` queues are abandoned (not flushed
    at exit: their reader is dead, and joining a feeder thread on a full pipe would
    hang). The workers' messages are never None."""
    while parent_alive(parent_pid):
        try:
            return inbox.get(timeout=poll_s)
        except queue.Empty:
            continue
    log.warning("%s: parent process %s is gone; exiting", who, parent_pid)
    for q in (inbox, *others):
        cancel = getattr(q, "cancel_join_thread", None)
        if cancel is not None:
            cancel()
    return None
