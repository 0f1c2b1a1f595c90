"""``monoslam watch --optimised`` over loopback: the optimised pose stream is printed with
its source and keyframe age and recorded beside the poses."""

from __future__ import annotations

import io
import json
import threading
from pathlib import Path

import numpy as np
import pytest
from monoslam.service.session import loopback_settings, open_session
from monoslam.service.trajectory import read_tum
from monoslam.tools.live.watch import WatchResult, format_optimised, watch
from test_service_net import free_port

POSES = 5


def _pose(i: int, x: float) -> dict[str, object]:
    return {"camera": "cam0", "seq": i, "stamp_s": 1.0 + 0.1 * i, "state": "tracking",
            "valid": True, "position_w": [x, 0.0, 0.0], "q_wc_wxyz": [1.0, 0.0, 0.0, 0.0],
            "n_features": 10, "n_matched": 8}


@pytest.mark.timeout(60)
def test_watch_records_the_optimised_stream_beside_the_poses(tmp_path: Path) -> None:
    port = free_port()
    results: list[WatchResult] = []
    stop = threading.Event()
    tum = tmp_path / "live.txt"
    out = io.StringIO()
    with open_session(loopback_settings(port, listen=True)) as service:
        thread = threading.Thread(target=lambda: results.append(watch(
            loopback_settings(port, listen=False), stop, record=str(tum), max_poses=POSES,
            duration_s=30.0, out=out, optimised=True)))
        thread.start()
        sent = 0
        while thread.is_alive() and sent < 300:  # bounded: until the watcher has POSES
            optimised = {**_pose(sent, 0.1 * sent + 0.01), "source": "local_ba",
                         "keyframe_age_s": 0.1, "schema": "monoslam/pose_optimised/1"}
            service.put("monoslam/cam0/pose_optimised", json.dumps(optimised))
            service.put("monoslam/cam0/pose", json.dumps(_pose(sent, 0.1 * sent)))
            service.put("monoslam/cam0/status", json.dumps(
                {"camera": "cam0", "fps_in": 10.0, "fps_out": 10.0}))
            sent += 1
            thread.join(0.1)
        stop.set()
        thread.join(10.0)
    assert results and results[0].optimised_poses >= 1
    optimised_tum = tmp_path / "live_optimised.txt"
    assert set(results[0].written) == {tum, optimised_tum}
    poses, opt = read_tum(tum), read_tum(optimised_tum)
    common = np.intersect1d(poses.stamps_s, opt.stamps_s)
    assert common.size
    x_pose = poses.positions_w[np.isin(poses.stamps_s, common), 0]
    x_opt = opt.positions_w[np.isin(opt.stamps_s, common), 0]
    assert np.allclose(x_opt - x_pose, 0.01)
    assert "from local_ba, keyframe 0.10 s old" in out.getvalue()


def test_the_optimised_part_of_a_line() -> None:
    assert format_optimised(None) == "optimised: none yet"
    assert format_optimised({"valid": False, "source": "ekf"}) == "optimised: no pose (ekf)"
    assert format_optimised({"valid": True, "position_w": [1, 2, 3], "source": "ekf",
                             "keyframe_age_s": None}) == \
        "optimised (+1.000, +2.000, +3.000) from ekf"
