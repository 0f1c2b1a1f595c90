"""Zenoh callbacks that cannot raise.

An exception escaping a zenoh callback ends up as a traceback in zenoh's log and, for a
query, as no reply at all: the client waits for its timeout. Every callback the service
hands to zenoh is wrapped by :func:`guarded`, which counts the failure, logs it (with
the traceback the first time of each kind, then throttled) and, for a query, replies
with an error so that the client learns at once what went wrong.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
from collections import Counter
from collections.abc import Callable
from typing import Any, TypeVar

from .status import ThrottledLog

log = logging.getLogger(__name__)

Arg = TypeVar("Arg")


class CallbackFailures:
    """Counts exceptions caught in callbacks, by callback name (thread-safe)."""

    def __init__(self, logger: logging.Logger | None = None, every_s: float = 5.0) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._logger = logger or log
        self._log = ThrottledLog(self._logger, every_s)

    def record(self, name: str, exc: BaseException) -> None:
        with self._lock:
            self._counts[name] += 1
            first = self._counts[name] == 1
        if first:
            self._logger.error("callback %s raised (further failures are counted)", name,
                               exc_info=exc)
        else:
            self._log.warning(f"callback-{name}", f"callback {name} raised "
                              f"{type(exc).__name__}: {exc}")

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


def guarded(name: str, failures: CallbackFailures,
            callback: Callable[[Arg], None]) -> Callable[[Arg], None]:
    """``callback`` that never raises: an exception is recorded in ``failures``; if the
    argument is a zenoh query it is answered with ``reply_err`` naming the error."""

    @functools.wraps(callback)
    def wrapper(arg: Arg) -> None:
        try:
            callback(arg)
        except Exception as exc:
            failures.record(name, exc)
            reply_err: Any = getattr(arg, "reply_err", None)
            if callable(reply_err):
                with contextlib.suppress(Exception):
                    reply_err(f"monoslam: {type(exc).__name__}: {exc}".encode())

    return wrapper
