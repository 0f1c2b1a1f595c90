"""The live front end never waits for its keyframe map (service/map_link.py).

The map worker process is stopped (SIGSTOP: a worker as slow as can be) while the front
end keeps processing frames, tracking (keyframes queued or dropped) and then lost after a
reset (relocalisation requested): if any per-frame call waited for the worker, the loop
would never end. Once the worker runs again, the answer it gives is applied on a later
frame, in the map's frame.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from monoslam.service.config import ServiceConfig
from monoslam.tools.io.synth import SynthOptions

from tests.renders import rendered

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="SIGSTOP")

FRAMES = 90


@pytest.fixture(scope="module")
def room() -> Any:
    # rendered once per test process, shared with the other service files (tests/renders.py)
    return rendered(SynthOptions(width=320, height=240, frames=FRAMES, motion="smooth", seed=3))


def _mapped_frontend(tmp_path: Path, camera: Any) -> Any:
    from monoslam.backends.mapping.config import KeyframeMapConfig
    from monoslam.filters.config import FrontendConfig
    from monoslam.service.frontends import EkfFrontendSpec

    service = ServiceConfig(map_dir=str(tmp_path), map_save_period_s=0.5)
    spec = EkfFrontendSpec(FrontendConfig(), 0, KeyframeMapConfig()).for_camera("cam0",
                                                                                service)
    return spec(camera)


@pytest.mark.timeout(120)
def test_a_stalled_map_worker_does_not_stall_the_front_end(room: Any, tmp_path: Path) -> None:
    frames = list(room.frames())
    fe = _mapped_frontend(tmp_path, room.camera)
    pid = fe.relocaliser._engine.pid
    try:
        for i, (t, gray) in enumerate(frames[:45]):
            fe.process(gray, t, i)
        # the map has keyframes (a blocking round trip: the test's thread, not the loop)
        for _ in range(200):
            if fe.refresh().get("keyframes", 0) >= 2:
                break
            time.sleep(0.05)
        assert fe.relocaliser.can_relocalise()

        os.kill(pid, signal.SIGSTOP)
        tracked = [fe.process(gray, t, i) for i, (t, gray) in enumerate(frames[45:], 45)]
        assert all(e.state == "tracking" for e in tracked[-10:])  # keyframes go on queuing
        fe.reset()
        t_lost = frames[-1][0]
        lost = []
        for k, (_, gray) in enumerate(frames[-30:]):
            lost.append(fe.process(gray, t_lost + (k + 1) / 30, FRAMES + k))
        # every frame got its estimate while the worker could answer nothing
        assert len(lost) == 30 and not any(e.relocalised for e in lost)
        busy = fe.status_fields()["keyframe_map"]
        assert busy["busy"] and busy["relocalisation_wait_s"] > 0.0, busy

        os.kill(pid, signal.SIGCONT)
        gray = frames[-1][1]
        relocalised = None
        for k in range(400):  # the answer is applied on the frame where it has come
            e = fe.process(gray, t_lost + 1.01 + 1e-3 * k, FRAMES + 30 + k)
            if e.relocalised:
                relocalised = e
                break
            time.sleep(0.02)
        assert relocalised is not None
        # in the map's frame: where the camera was on that image before the reset
        before = tracked[-1].T_w_c[:3, 3]
        assert np.linalg.norm(relocalised.T_w_c[:3, 3] - before) < 0.05
    finally:
        os.kill(pid, signal.SIGCONT)
        fe.close()
