"""``monoslam serve`` as a library function: open the session, run a
:class:`~monoslam.service.node.ServiceNode` until asked to stop, save trajectories."""

from __future__ import annotations

import gc
import logging
import threading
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
    slower spread over threads.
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
        with node:
            freeze_startup_objects()
            stop.wait()
            log.info("stopping")
        trajectories = dict(node.final_trajectories)
    if save_trajectory:
        for camera, traj in trajectories.items():
            path = trajectory_path(save_trajectory, camera, len(trajectories))
            write_tum(path, traj)
            log.info("camera %s: %d poses saved to %s", camera, len(traj), path)
    return trajectories
