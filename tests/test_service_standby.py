"""A spare worker's standby front end (service/standby.py): handed to the camera it was
prepared for, with the map file as the dying owner last saved it, relocalising from the
frame sent at the claim; discarded for another camera or calibration. And the claims'
view of which cameras to prepare for."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from monoslam.filters.camera import CameraModel
from monoslam.service.codecs import DecodeLimits
from monoslam.service.frames import SAMPLE_MONOSLAM, RawSample
from monoslam.service.standby import Standby
from monoslam.service.wire import FrameHeader, pack_header
from monoslam.tools.io.synth import SynthOptions
from test_service_doubles import CAMERA, FakeFrontend

from tests.renders import rendered

pytestmark = pytest.mark.timeout(120)


class Made:
    """A front-end factory that records what it built."""

    def __init__(self) -> None:
        self.built: list[FakeFrontend] = []

    def __call__(self, camera: CameraModel) -> FakeFrontend:
        frontend = FakeFrontend(camera)
        self.built.append(frontend)
        return frontend


def test_the_prepared_front_end_goes_to_its_camera_once() -> None:
    made = Made()
    standby = Standby("cam0", made, CAMERA)
    assert len(made.built) == 1
    fallback = Made()
    factory = standby.factory_for("cam0", fallback)
    assert factory(CAMERA) is made.built[0]  # prepared, not built again
    assert factory(CAMERA) is fallback.built[0]  # a second front end: built then
    assert len(made.built) == 1


def test_another_calibration_or_camera_gets_a_new_front_end() -> None:
    other = CameraModel(CAMERA.width, CAMERA.height, 2 * CAMERA.fx, 2 * CAMERA.fy,
                        CAMERA.cx, CAMERA.cy)
    made, fallback = Made(), Made()
    factory = Standby("cam0", made, CAMERA).factory_for("cam0", fallback)
    assert factory(other) is fallback.built[0]
    made, fallback = Made(), Made()
    standby = Standby("cam0", made, CAMERA)
    assert standby.factory_for("cam1", fallback) is fallback
    assert standby.frontend is None  # discarded


FRAMES = 90


@pytest.fixture(scope="module")
def room() -> Any:
    # rendered once per test process, shared with the other service files (tests/renders.py)
    return rendered(SynthOptions(width=320, height=240, frames=FRAMES, motion="smooth", seed=3))


def _sample(gray: Any, stamp_s: float, seq: int) -> RawSample:
    header = FrameHeader(seq=seq, stamp_ns=round(stamp_s * 1e9), width=gray.shape[1],
                         height=gray.shape[0], encoding="mono8", camera="cam0",
                         sent_ns=time.time_ns())
    return RawSample("cam0", SAMPLE_MONOSLAM, gray.tobytes(), pack_header(header),
                     time.monotonic_ns())


def test_standby_loads_the_owners_newest_map_and_relocalises_at_once(
        room: Any, tmp_path: Path) -> None:
    """Prepared before the owner saved anything; the owner's map appears; at the claim
    the map is loaded and the newest frame relocalised, and the taker's first frames get
    that answer: relocalised, not a new map."""
    from monoslam.backends.mapping.config import KeyframeMapConfig
    from monoslam.filters.config import FrontendConfig
    from monoslam.service.config import ServiceConfig
    from monoslam.service.frontends import EkfFrontendSpec

    service = ServiceConfig(map_dir=str(tmp_path), map_save_period_s=0.0)
    spec = EkfFrontendSpec(FrontendConfig(), 0, KeyframeMapConfig()).for_camera("cam0",
                                                                                service)
    frames = list(room.frames())
    standby = Standby("cam0", spec, room.camera, spec.map_file)
    taker: Any = None
    try:
        assert standby.frontend is not None
        assert standby.frontend.relocaliser.can_relocalise() is False  # no map yet
        owner: Any = spec(room.camera)
        try:
            for i, (t, gray) in enumerate(frames[:60]):
                owner.process(gray, t, i)
        finally:
            owner.close()  # saves the map
        assert (tmp_path / "cam0.npz").is_file()
        t, gray = frames[59]
        # the claim: the newest map (none was loaded: first), the newest frame
        standby.claimed(_sample(gray, t, 59), DecodeLimits(10_000_000, 10_000_000))
        taker = standby.factory_for("cam0", spec)(room.camera)
        assert taker.loaded == str(tmp_path / "cam0.npz")
        for k in range(400):  # the answer to the claim's request comes (never waited for)
            estimate = taker.process(gray, t + 1e-3 * (k + 1), 60 + k)
            if estimate.relocalised or estimate.reinitialised:
                break
            time.sleep(0.02)
        assert estimate.relocalised
        assert taker.status_fields()["reanchors"] == 0
    finally:
        standby.close()
        if taker is not None:
            taker.close()
