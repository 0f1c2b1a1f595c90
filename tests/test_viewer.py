"""The live Rerun viewer (``monoslam view``): message parsing, the client against a
loopback service with a short stream (recording read back with Rerun's reader: one pose
per processed frame, the map at its publish rate, the annotated images, a backend
snapshot with a loop closure), and ``--web`` serving on its port and exiting cleanly on
SIGINT."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")

from monoslam.service.client import PoseWatcher
from monoslam.service.image_publisher import ImagePublisher, PublishOptions
from monoslam.service.messages import map_message, mean_inlier_nis, pose_message
from monoslam.service.node import ServiceNode
from monoslam.tools.io.rerun_log.logger import RerunLogger
from monoslam.tools.io.rerun_log.sinks import Outputs, open_recording, rows_by_entity
from monoslam.tools.live.publisher import PacingOptions, publish_source
from monoslam.tools.live.viewer import ViewerClient, map_record, pose_record
from test_service_doubles import CAMERA, FakeFrontend, wait_until
from test_service_net import CONFIG, ListSource, Net, fake_factory, free_port, net  # noqa: F401

pytestmark = pytest.mark.timeout(60)


def test_messages_become_records() -> None:
    estimate = FakeFrontend(CAMERA).process(np.zeros((48, 64), np.uint8), 2.0, 7)
    pose = json.loads(json.dumps(pose_message("cam0", estimate, 7, {"frontend": 1.5,
                                                                      "total": 2.0}, 10**18)))
    record = pose_record(pose, received_ns=10**18 + 3_000_000)
    assert record.frame == 7 and record.stamp_s == 2.0 and record.state == "tracking"
    assert record.position_w == pytest.approx([0.02, 0.0, 0.0])
    assert record.cov_position_w == pytest.approx(np.eye(3) * 1e-6)
    assert record.latency_ms == pytest.approx({"frontend": 1.5, "total": 2.0,
                                               "end_to_end": 3.0})
    # the service's mean inlier NIS (service/messages.py), read by the viewer
    assert record.nis == pytest.approx(mean_inlier_nis(estimate)) and not record.relocalised
    pose.update(nis=2.5, relocalised=True, position_w=[None, 0.0, 0.0])
    later = pose_record(pose)
    assert later.nis == 2.5 and later.relocalised and not later.finite
    m = map_record(json.loads(json.dumps(map_message("cam0", estimate, 7))))
    assert list(m.ids) == [1] and list(m.status) == ["matched"]
    assert not m.inverse_depth[0] and m.cov_p_w[0] == pytest.approx(np.eye(3) * 1e-4)
    broken = map_record({"seq": 1, "features": [{"id": 2, "p_w": [1, 2]}, "junk"]})
    assert len(broken) == 0


def test_viewer_against_a_loopback_service(net: Net, tmp_path: Path) -> None:  # noqa: F811
    path = tmp_path / "live.rrd"
    recording = open_recording(Outputs(save=str(path)))
    logger = RerunLogger(recording.stream)
    maps: list[bytes] = []
    with ServiceNode(net.service, CONFIG, fake_factory()):
        viewer_session = net.extra_client()
        viewer = ViewerClient(viewer_session, logger, "*")
        watcher = PoseWatcher(net.client, "cam0")
        sub_m = net.client.declare_subscriber("monoslam/cam0/map",
                                              lambda s: maps.append(s.payload.to_bytes()))
        publisher = ImagePublisher(net.client, PublishOptions(camera="cam0"),
                                    CAMERA)
        assert publisher.wait_for_subscriber(5.0, threading.Event())
        # the calibration before the first map, so that every map is drawn in the image
        # (a first query that times out on a loaded machine is retried only after 5 s)
        assert wait_until(lambda: viewer.fetch_calibration("cam0", 2.0), 10.0)
        time.sleep(0.5)  # a new session's first samples can be lost (service/README.md)
        publish_source(publisher, ListSource(60, fps=30.0), PacingOptions(rate_hz=60.0))

        # poses travel with congestion control DROP: on a loaded machine zenoh may drop one
        # on its way to one subscriber and not the other, so each subscriber's drawing is
        # checked against what that subscriber received, once the counts stop changing
        counts_seen: list[tuple[int, int, int]] = []

        def settled() -> bool:
            st = watcher.status("cam0") or {}
            counts_seen.append((st.get("frames_processed", 0), watcher.pose_count("cam0"),
                                viewer.counts.logged["pose"]))
            return (counts_seen[-1][0] > 0 and len(counts_seen) > 5
                    and len(set(counts_seen[-5:])) == 1)

        assert wait_until(settled, 15.0, 0.2), counts_seen[-1:]
        processed, watched, drawn = counts_seen[-1]
        assert processed >= drawn >= 20 and processed >= watched >= 20, counts_seen[-1]
        snapshot = {"camera": "cam0", "kind": "isam2", "frame_indices": [0, 3, 6],
                    "stamps_s": [0.0, 0.1, 0.2],
                    "T_w_c": np.tile(np.eye(4), (3, 1, 1)).tolist(),
                    "landmark_ids": [1], "p_w": [[0.0, 0.0, 2.0]], "n_processed": 3,
                    "loop_closures": [[0, 6]], "error": None}
        net.client.put("monoslam/cam0/backend/trajectory", json.dumps(snapshot).encode())
        net.client.put("monoslam/cam0/pose", b"not json")
        assert wait_until(lambda: viewer.counts.logged["backend/trajectory"] == 1
                          and viewer.counts.bad == 1, 5.0)
        time.sleep(0.3)  # the last map / annotated samples
        viewer.close()
        publisher.close()
        watcher.close()
        sub_m.undeclare()
        viewer_session.close()
    recording.close()

    counts = viewer.counts
    assert counts.cameras == ["cam0"] and counts.dropped == 0
    # maps travel with congestion control DROP too: the viewer's drawing is checked
    # against what the viewer received, and both subscribers must have received some
    assert counts.logged["map"] > 0 and len(maps) > 0 and counts.logged["annotated"] > 0
    rows = rows_by_entity(path)
    assert rows["/world/cam0/camera"] == counts.logged["pose"] >= 20
    assert rows["/plots/cam0/latency_ms/end_to_end"] == counts.logged["pose"]
    assert rows["/world/cam0/map/xyz"] == counts.logged["map"]  # at its publish rate
    # each map drawn in the image at its frame's pose (calibration from the publisher);
    # a map whose pose this subscriber lost waits for it, undrawn
    assert 0 < rows["/world/cam0/camera/image/features/predicted"] <= counts.logged["map"]
    assert rows["/world/cam0/camera/image"] == counts.logged["annotated"]
    assert rows["/plots/cam0/rates/fps_in"] == counts.logged["status"] > 0
    assert rows["/world/cam0/backend/keyframes"] == 1
    assert rows["/world/cam0/backend/loop_closures"] == 1
    assert rows["/world/cam0/backend/ekf_keyframes"] == 1  # the EKF's poses of frames 0, 3, 6


@pytest.mark.timeout(60)
def test_web_viewer_serves_and_exits_on_sigint() -> None:
    web, grpc, zenoh_port = free_port(), free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "monoslam.tools.cli", "view", "--web", "--web-port", str(web),
         "--grpc-port", str(grpc), "-l", f"tcp/127.0.0.1:{zenoh_port}", "--no-multicast"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def serving() -> bool:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=1.0) as r:
                    return bool(r.status == 200)
            except OSError:
                return False

        assert wait_until(serving, 30.0, step_s=0.2), "the web viewer did not come up"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # it served and stopped cleanly; with no service it says so and exits 1
    # (tests/test_service_no_peer.py)
    assert proc.returncode == 1, err
    assert "monoslam view: error: nothing arrived" in err and "Traceback" not in err
    assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}" in out
    assert "viewer: subscribed to monoslam/*/pose" in out
    assert "viewer: done; cameras none" in out
