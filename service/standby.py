"""A spare worker's front end built in advance for a camera another instance serves:
:class:`Standby`.

Taking a camera over is slow when the new owner builds the camera's front end only then:
with a keyframe map that is a process start (the map's worker: Python, numpy, OpenCV and
the map's modules imported, at nice 10), the map file loaded into it, and the first,
cold relocalisation query in it; on a loaded machine several seconds, during which the
frames pile up and the start-up relocalisation window (frame time) runs out. So while
another instance owns a camera this instance could take over, its spare worker process
builds that camera's front end (``service/node.py`` asks for it, the camera's
calibration known): the map's worker started, the map file as it is loaded, and one
relocalisation query run on a throw-away image; the map file is loaded into the running
map worker again every ``service.standby_refresh_s`` while it changes (the owner saves
it at most ``map_save_period_s`` after each change). When this instance claims the
camera (its owner vanished), the map file is loaded again if it changed since (the
owner's last save), then the newest frame it received of the camera is sent to the map
for relocalisation, while the claim settles; meanwhile the map's worker runs at the
front end's priority instead of its usual nice 10 (the take-over's first pose waits on
it). Once this instance owns the camera, the pipeline gets the prepared front end
instead of building one, after the map's answer to that request has come (at most
``CLAIM_ANSWER_WAIT_S``; the frames wait in order meanwhile), and its first frame takes
that answer (carried forward to it).

The claim's relocalisation must see the owner's last map: in a map up to
``standby_refresh_s`` older, the camera's view is matched to older keyframes, whose
points the owner's filter has drifted away from since, and the relocalised pose lands
that drift (centimetres) away from the owner's last pose; in the last map it is matched
to the keyframes the owner made where the camera is now.

A standby front end has processed no frame: handing it over is the same as building it
then, minus the wait. A standby that is not used (another camera, another calibration,
the worker stopping) is closed; its map worker saves nothing (its map never changed).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any

from monoslam.filters.camera import CameraModel

from .codecs import DecodeLimits, decode_gray
from .errors import InputError
from .frames import SAMPLE_MONOSLAM, FrontendFactory, FrontendLike, RawSample
from .wire import unpack_header

log = logging.getLogger(__name__)

_CLOSE_TIMEOUT_S = 0.5
CLAIM_ANSWER_WAIT_S = 1.6
"""How long a taken-over camera's front end waits for the map's answer to the claim's
relocalisation request before it starts anyway: with the start-up backlog's 30 frames
(1 s at 30 Hz) its first frame is then at most ~0.6 s newer than the request's, within
``MAX_ANSWER_AGE_S`` (1 s)."""


def _file_signature(path: str) -> tuple[int, int] | None:
    """(modification time ns, size) of ``path``, None when it does not exist."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size


def _close_in_background(frontend: Any) -> None:
    """Close an unused front end without holding up the caller (a map worker's stop)."""
    from .map_link import close_frontend

    threading.Thread(target=close_frontend, args=(frontend, _CLOSE_TIMEOUT_S),
                     name="standby-close", daemon=True).start()


def reload_map(frontend: Any, path: str, camera: CameraModel) -> bool:
    """Load the map file ``path`` into a prepared :class:`~monoslam.service.map_link.
    MappedFrontend`'s running map worker (it replaces the map it holds). True when
    loaded; False (logged) for a file that cannot be, the front end then keeps the map it
    had."""
    from monoslam.backends.mapping.files import load_map

    t0 = time.perf_counter()
    try:
        arrays = load_map(path, camera)
        frontend.reload_map(arrays, path)
    except Exception as exc:  # a bad or half-replaced file: keep the prepared map
        log.error("standby: keyframe map %s not reloaded: %s: %s", path,
                  type(exc).__name__, exc)
        return False
    log.info("standby: keyframe map reloaded from %s (%d keyframes, %.0f ms)", path,
             len(arrays["kf_id"]), (time.perf_counter() - t0) * 1e3)
    return True


def warm_relocalisation(frontend: Any) -> None:
    """One relocalisation query in the prepared map on a throw-away image (the map
    worker's first query pays one-time costs); nothing when it holds no map."""
    relocaliser = getattr(frontend, "relocaliser", None)
    if relocaliser is None or not relocaliser.can_relocalise():
        return
    from .warmup import warmup_frames

    gray = warmup_frames(1)[0]
    try:
        relocaliser.relocalise(gray, 0.0)
    except Exception as exc:  # an optimisation only
        log.debug("standby: warm-up relocalisation failed: %s", exc)


class Standby:
    """The front end prepared for ``camera`` (module docstring).

    Args:
        camera: the camera's name.
        factory: the camera's front-end factory (``bind_camera``'s).
        model: its calibration.
        map_file: its keyframe map file ("" : none).
        refresh_s: how often the worker holding it calls :meth:`refresh` while idle, s.
    """

    def __init__(self, camera: str, factory: FrontendFactory, model: CameraModel,
                 map_file: str = "", refresh_s: float = 2.0) -> None:
        self.camera = camera
        self.refresh_s = refresh_s
        self.model = model
        self._factory = factory
        self._map_file = map_file
        self._signature = _file_signature(map_file) if map_file else None
        self._claim_sent = False  # a relocalisation request of the claim is pending
        self.frontend: FrontendLike | None = factory(model)
        warm_relocalisation(self.frontend)
        log.info("camera %s: front end prepared for a take-over (map %s)", camera,
                 getattr(self.frontend, "loaded", None) or "none")

    def refresh(self) -> None:
        """Load the map file again if it changed since it was last loaded (the owner
        saves it as its map grows)."""
        if self.frontend is None or not self._map_file:
            return
        now = _file_signature(self._map_file)
        if now is not None and now != self._signature:
            self._signature = now
            reload_map(self.frontend, self._map_file, self.model)

    def claimed(self, newest: RawSample | None, limits: DecodeLimits) -> None:
        """This instance claimed the camera: load the map file again if the owner saved
        it since it was last loaded (module docstring: the relocalisation must see the
        owner's last keyframes), then relocalise ``newest`` (its newest frame received
        here) in it. In that order: the map worker answers a relocalisation request
        before the calls of its queue, so a load sent after the request would come too
        late for it. The map worker runs at the front end's priority until the camera's
        pipeline takes the front end (:meth:`factory_for`, after the claim's answer)."""
        self._prioritise_map(True)
        self.refresh()
        if newest is not None:
            self.relocalise(newest, limits)

    def relocalise(self, sample: RawSample, limits: DecodeLimits) -> bool:
        """Send the camera's newest frame (received while another instance served it)
        to the prepared map's relocalisation channel; never waits. Its answer is taken
        by the front end's first frames (``LiveRelocaliser``: carried forward to them,
        if it is recent enough), so the relocalisation runs while the claim settles.
        monoslam frames only (a ROS 2 input's frames are not sent here). True when
        sent."""
        live = getattr(getattr(self.frontend, "frontend", None), "relocaliser", None)
        if live is None or sample.kind != SAMPLE_MONOSLAM or not live.can_relocalise():
            return False
        try:
            header = unpack_header(sample.attachment)
            gray = decode_gray(sample.payload, header.encoding, header.width,
                               header.height, limits)
        except InputError:
            return False
        if gray.shape != (self.model.height, self.model.width):
            return False
        live.relocalise(gray, header.stamp_ns * 1e-9)
        self._claim_sent = True
        return True

    def factory_for(self, camera: str, fallback: FrontendFactory) -> FrontendFactory:
        """The factory the camera's pipeline gets: the prepared front end for its first
        calibration when that is this one's (the map file loaded first if none was),
        else ``fallback``'s. For another camera, ``fallback`` (the standby is closed)."""
        if camera != self.camera:
            self.close()
            return fallback
        if not self._has_map():
            self.refresh()
        if self._claim_sent:
            self._await_claim_answer()
        self._prioritise_map(False)  # the live map: nice 10 again (module docstring)
        return _Prepared(self, fallback)

    def _await_claim_answer(self) -> None:
        """Wait (at most ``CLAIM_ANSWER_WAIT_S``) until the map worker has answered the
        claim's relocalisation request: a round trip through its queue, which it reads
        only after its relocalisation channel (twice). Meanwhile the camera's frames wait in
        order (the start-up backlog), so the front end's first frame is about as old
        as the request's and takes the answer (an answer about a frame more than
        ``MAX_ANSWER_AGE_S`` older than the front end's is dropped: with the front end
        running meanwhile on a busy machine, it would be)."""
        refresh = getattr(self.frontend, "refresh", None)
        if refresh is None:
            return
        t0 = time.perf_counter()
        try:
            # twice: the worker may have taken the first call from its queue before the
            # request from its channel; it reads the channel again before the second
            refresh(timeout_s=CLAIM_ANSWER_WAIT_S)
            refresh(timeout_s=max(0.05, CLAIM_ANSWER_WAIT_S - (time.perf_counter() - t0)))
        except Exception as exc:  # a slow or failed map: start without waiting more
            log.info("camera %s: the claim's relocalisation did not come in time (%s)",
                     self.camera, exc)
            return
        log.info("camera %s: the claim's relocalisation answered %.0f ms into the "
                 "take-over", self.camera, (time.perf_counter() - t0) * 1e3)

    def _prioritise_map(self, urgent: bool) -> None:
        """The prepared map worker at the front end's priority (``urgent``) or back at
        its live niceness (``MappedFrontend.prioritise_map``); nothing without one."""
        prioritise = getattr(self.frontend, "prioritise_map", None)
        if prioritise is not None:
            prioritise(urgent)

    def _has_map(self) -> bool:
        relocaliser = getattr(self.frontend, "relocaliser", None)
        return bool(relocaliser is not None and relocaliser.can_relocalise())

    def take(self, model: CameraModel) -> FrontendLike | None:
        """The prepared front end if ``model`` is its calibration (once), else None (it
        is closed)."""
        frontend, self.frontend = self.frontend, None
        if frontend is not None and model != self.model:
            _close_in_background(frontend)
            return None
        return frontend

    def close(self) -> None:
        frontend, self.frontend = self.frontend, None
        if frontend is not None:
            _close_in_background(frontend)


class _Prepared:
    """A front-end factory that hands out the standby's front end first."""

    def __init__(self, standby: Standby, fallback: FrontendFactory) -> None:
        self._standby = standby
        self._fallback = fallback

    def __call__(self, camera: CameraModel) -> FrontendLike:
        prepared = self._standby.take(camera)
        return prepared if prepared is not None else self._fallback(camera)


def map_file_of(factory: FrontendFactory) -> str:
    """The keyframe map file a bound front-end factory loads ("" : none)."""
    return str(getattr(factory, "map_file", "") or "")
