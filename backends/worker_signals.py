"""Signals in a worker process: the parent stops its workers, the terminal does not.

A terminal's Ctrl-C sends SIGINT to every process of the foreground process group, and
``kill -TERM -PGID`` does the same with SIGTERM. A spawned worker (a camera's front end,
the keyframe map, the GTSAM backend) that takes either signal the Python way dies with a
KeyboardInterrupt traceback in the middle of a call, and its parent sees a crash: it may
start another worker while it is shutting down, and the last map and trajectory, which it
fetches from its workers, are lost. So a worker ignores SIGINT (its parent, which gets
the same Ctrl-C, stops it) and takes SIGTERM as "stop soon": it keeps serving its parent
for ``grace_s`` (time enough for the parent's orderly stop, which sends "close"/"stop"),
then exits without clean-up. A SIGTERM sent to the worker alone therefore still ends it,
``grace_s`` later; SIGKILL ends it at once. A worker still starting (importing) when
the Ctrl-C comes has not installed that yet: :func:`start_shielded` starts it with SIGINT
blocked. (A worker's own workers are born with SIGINT ignored: that disposition, unlike
a handler, survives exec.)
"""

from __future__ import annotations

import os
import signal
import threading
from multiprocessing.process import BaseProcess
from types import FrameType

GRACE_S = 1.5
"""How long a worker serves on after a SIGTERM; the service's stop takes well under 2 s."""


def shield_from_group_signals(grace_s: float = GRACE_S) -> None:
    """Install the worker's signal handlers (module docstring). Call it from the worker
    process's main thread, first thing."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # a parent may start its workers with SIGINT blocked (start_shielded): a Ctrl-C that
    # came while this process was still importing is pending, and ignored now
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

    def on_term(_signum: int, _frame: FrameType | None) -> None:
        timer = threading.Timer(grace_s, os._exit, args=(0,))
        timer.daemon = True
        timer.start()
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one timer is enough

    signal.signal(signal.SIGTERM, on_term)


def start_shielded(process: BaseProcess) -> None:
    """``process.start()`` with SIGINT blocked in the calling thread, so that the spawned
    worker is born with it blocked (the signal mask survives fork and exec): a
    terminal's Ctrl-C that comes while the worker is still importing, before it calls
    :func:`shield_from_group_signals`, stays pending instead of raising
    KeyboardInterrupt with a traceback in the middle of its imports."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        process.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)

