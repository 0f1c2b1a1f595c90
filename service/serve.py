"""``monoslam serve`` as a library function: open the session, run a
:class:`~monoslam.service.node.ServiceNode` until asked to stop, save trajectories."""

from __future__ import annotations

import faulthandler
import gc
import logging
import multiprocessing as mp
import os
import sys
import threading
import time
from collections.abc import Mapping, Sequence

from monoslam.backends.smoother.config import BackendConfig
from monoslam.filters.camera import CameraModel
from threadpoolctl import threadpool_limits

from .camera_io import load_camera
from .config import ServiceConfig, ZenohSettings
from .frames import FrontendFactory
from .node import ServiceNode, SinkFactory
from .session import open_session
from .trajectory import Trajectory, trajectory_path, write_tum

log = logging.getLogger(__name__)

STOP_DEADLINE_S = 10.0
"""A stop (every camera's worker and map saved and ended, the zenoh session closed)
takes well under 2 s; a ``serve`` still stopping this long after the stop began is
stuck: it prints every thread's stack, kills its worker processes and exits with code
1 (:class:`StopDeadline`) rather than hang."""
_REAP_S = 1.0


class StopDeadline:
    """Exits the process (code 1) if the stop has not finished ``deadline_s`` after
    :meth:`start`: logs it, prints the stack of every thread (``faulthandler``: what the
    stop waits on) and kills the worker processes still running, so that none
    outlives the service. :meth:`cancel` once the stop has finished."""

    def __init__(self, deadline_s: float = STOP_DEADLINE_S) -> None:
        self.deadline_s = deadline_s
        self._timer = threading.Timer(deadline_s, self._expire)
        self._timer.daemon = True

    def start(self) -> None:
        self._timer.start()

    def cancel(self) -> None:
        self._timer.cancel()

    def _expire(self) -> None:
        log.error("the stop did not finish within %.0f s; the stacks of its threads "
                  "follow; killing the worker processes and exiting", self.deadline_s)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        for child in mp.active_children():
            child.kill()
        sys.stderr.flush()
        os._exit(1)


def reap_children(timeout_s: float = _REAP_S) -> list[int]:
    """Wait at most ``timeout_s`` for the worker processes still running, then kill
    them; their pids. multiprocessing joins every non-daemon child at exit, without a
    bound: a worker left running (stopped by nobody) would hold the exit for ever."""
    deadline = time.monotonic() + timeout_s
    left = mp.active_children()
    for child in left:
        child.join(max(0.0, deadline - time.monotonic()))
    killed = [int(c.pid) for c in left if c.is_alive() and c.pid is not None]
    for child in left:
        if child.is_alive():
            log.warning("%s %s still running after the stop; killing it", child.name,
                        child.pid)
            child.kill()
            child.join(0.5)
    return killed


def freeze_startup_objects() -> None:
    """Move every object alive after start-up out of the cyclic garbage collector's reach
    (``gc.freeze``): the libraries loaded here hold ~35,000 objects and a full collection
    over them takes ~20 ms, which otherwise lands as a latency spike in the live loop."""
    gc.collect()
    gc.freeze()


def route(settings: ZenohSettings, stop: threading.Event) -> None:
    """Only a zenoh session (``--mode router``: a router) until ``stop``: the meeting
    point of a small deployment, without cameras of its own."""
    with open_session(settings) as session:
        log.info("zenoh %s %s on %s", settings.mode, session.zid(), list(settings.listen))
        stop.wait()


def serve(
    config: ServiceConfig,
    frontend: FrontendFactory,
    stop: threading.Event,
    *,
    session_settings: ZenohSettings | None = None,
    effective_config: str = "",
    save_trajectory: str | None = None,
    sink_factories: Sequence[SinkFactory] = (),
    calibrations: Mapping[str, CameraModel] | None = None,
    backend: BackendConfig | None = None,
) -> dict[str, Trajectory]:
    """Serve until ``stop`` is set; returns (and optionally saves) each camera's trajectory.

    BLAS is pinned to one thread for the front ends: EKF-sized products are several times
    slower spread over threads. It runs the process's ``monoslam serve``: once stopping,
    it ends within :data:`STOP_DEADLINE_S` (:class:`StopDeadline`), and at its end it
    kills every multiprocessing child of the process still running
    (:func:`reap_children`).
    """
    settings = session_settings or config.zenoh
    preloaded = {c.name: load_camera(c.calibration) for c in config.cameras
                 if c.calibration}  # a bad file fails before the session opens
    preloaded.update(calibrations or {})
    calibrations = preloaded
    if effective_config:
        # at DEBUG (-v): the whole YAML drowns the start-up lines; --print-config shows it
        log.debug("effective configuration:\n%s", effective_config.rstrip())
    with threadpool_limits(limits=1), open_session(settings) as session:
        log.info("zenoh session %s: mode %s, listen %s, connect %s, multicast %s",
                 session.zid(), settings.mode, list(settings.listen), list(settings.connect),
                 settings.multicast_scouting)
        node = ServiceNode(session, config, frontend, effective_config=effective_config,
                           sink_factories=sink_factories, calibrations=calibrations,
                           backend=backend)
        deadline = StopDeadline()
        with node:
            freeze_startup_objects()
            # one wait, no timeout: the CLI's signal handler sets ``stop`` in this thread,
            # and Event.set would deadlock on the Event's lock if the handler ran while
            # this thread held it (as it does briefly on every entry and return of a
            # wait): blocked here, it does not
            stop.wait()
            log.info("stopping")
            deadline.start()
        trajectories = dict(node.final_trajectories)
        if save_trajectory:  # before the session closes: saved even if that hangs
            save_trajectories(save_trajectory, trajectories)
    reap_children()
    deadline.cancel()
    return trajectories


def save_trajectories(pattern: str, trajectories: Mapping[str, Trajectory]) -> None:
    """Write each camera's trajectory (TUM) to ``trajectory_path(pattern, camera, n)``."""
    for camera, traj in trajectories.items():
        path = trajectory_path(pattern, camera, len(trajectories))
        write_tum(path, traj)
        log.info("camera %s: %d poses saved to %s", camera, len(traj), path)
