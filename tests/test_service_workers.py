"""The service with each camera in its own worker process (the default), over loopback
zenoh: poses, merged status, queryables, reset, a worker killed mid-run; and wildcard
queries (``monoslam/**`` and friends) answered without a callback raising."""

from __future__ import annotations

import os
import signal
import threading
from dataclasses import replace

import numpy as np
import pytest
from monoslam.service.client import PoseWatcher, query
from monoslam.service.image_publisher import ImagePublisher, PublishOptions
from monoslam.service.messages import from_json
from monoslam.service.node import ServiceNode
from monoslam.tools.live.publisher import PacingOptions, publish_source
from test_service_doubles import CAMERA, FakeFrontend, frame_image, wait_until
from test_service_net import CONFIG, ListSource, Net, fake_factory, net  # noqa: F401

pytestmark = pytest.mark.timeout(90)

PROCESS = replace(CONFIG, workers="process", annotated_rate_hz=0.0)


def test_worker_process_serves_poses_status_and_queries(net: Net) -> None:  # noqa: F811
    with ServiceNode(net.service, PROCESS, FakeFrontend, effective_config="x: 1\n") as node:
        watcher = PoseWatcher(net.client, "cam0")
        publisher = ImagePublisher(net.client, PublishOptions(camera="cam0"),
                                    CAMERA)  # answers the calibration query
        assert publisher.wait_for_subscriber(5.0, threading.Event())
        # the first frame alone: the camera's worker starts on it (under a heavy load
        # that can outlast the start-up backlog, whose frames are then dropped as busy)
        publisher.publish(frame_image(0), 0.0)
        assert wait_until(lambda: watcher.pose_count("cam0") >= 1, 30.0)
        publish_source(publisher, ListSource(19, fps=30.0, start_s=1 / 30),
                       PacingOptions(rate_hz=50.0))

        def settled() -> bool:  # every frame accounted for, every pose received
            st = watcher.status("cam0") or {}
            return (st.get("frames_received") == 20 and st["frames_processed"]
                    + st["frames_dropped"] == 20 and st["frames_processed"]
                    == watcher.pose_count("cam0"))

        assert wait_until(settled, 30.0), watcher.status("cam0")
        status = watcher.status("cam0")
        assert status is not None
        assert status["frames_processed"] >= 2  # newest frame wins: some, not all
        assert status["worker"]["pid"] != os.getpid() and status["worker"]["restarts"] == 0
        assert set(status["dropped"]) <= {"busy"}
        traj = watcher.trajectory("cam0")
        assert traj.positions_w[:, 0] == pytest.approx(0.01 * traj.stamps_s)
        lines = [ln for ln in query(net.client, "monoslam/cam0/trajectory")[0][1]
                 .decode().splitlines() if not ln.startswith("#")]
        assert len(lines) == status["frames_processed"]
        assert from_json(query(net.client, "monoslam/cam0/map")[0][1])["features"][0]["id"] == 1
        assert from_json(query(net.client, "monoslam/cam0/reset")[0][1])["reset"] is True

        # the worker dies: another one takes over the camera, frames keep becoming poses
        pipeline = node.pipeline("cam0")
        os.kill(status["worker"]["pid"], signal.SIGKILL)
        assert wait_until(lambda: pipeline.worker_restarts == 1, 10.0)
        before = watcher.pose_count("cam0")
        for i in range(200):
            publisher.publish(frame_image(i), 10.0 + i / 30.0)
            if watcher.pose_count("cam0") >= before + 5:
                break
            threading.Event().wait(0.03)
        assert watcher.pose_count("cam0") >= before + 5
        assert node.failures.counts() == {}
        publisher.close()
        watcher.close()


@pytest.mark.parametrize("workers", ["thread", "process"])
def test_wildcard_queries_are_answered(net: Net, workers: str) -> None:  # noqa: F811
    config = replace(CONFIG, workers=workers, annotated_rate_hz=0.0)
    factory = fake_factory() if workers == "thread" else FakeFrontend
    made_resets = []
    with ServiceNode(net.service, config, factory, effective_config="x: 1\n",
                     calibrations={"cam0": CAMERA, "cam1": CAMERA}) as node:
        watcher = PoseWatcher(net.client, "*")
        pubs = [ImagePublisher(net.client, PublishOptions(camera=c)) for c in ("cam0", "cam1")]
        for p in pubs:
            assert p.wait_for_subscriber(5.0, threading.Event())
        for i in range(3):
            for p in pubs:
                p.publish(frame_image(i), 1.0 + i)
        assert wait_until(lambda: watcher.pose_count("cam0") >= 1
                          and watcher.pose_count("cam1") >= 1, 30.0)
        everything = query(net.client, "monoslam/**")
        keys = sorted(k for k, _ in everything)
        # config and reset answer only their exact keys: a wildcard gets error replies
        assert keys == sorted(f"monoslam/{c}/{t}" for c in ("cam0", "cam1")
                              for t in ("map", "trajectory"))
        refusals = [from_json(r.err.payload.to_bytes())
                    for r in net.client.get("monoslam/cam0/*", timeout=2.0)
                    if r.err is not None]
        assert sorted(r["key"] for r in refusals) == ["monoslam/cam0/config",
                                                      "monoslam/cam0/reset"]
        assert {k for k, _ in query(net.client, "monoslam/cam0/*")} == {
            f"monoslam/cam0/{t}" for t in ("map", "trajectory")}
        assert query(net.client, "monoslam/cam0/conf$*") == []
        assert query(net.client, "monoslam/cam0/config")[0][1] == b"x: 1\n"
        assert len(query(net.client, "**")) == 4
        assert len(query(net.client, "monoslam/*/tra$*")) == 2
        assert len(query(net.client, "monoslam/$*0/map")) == 1
        assert query(net.client, "monoslam/nocam/map") == []
        assert query(net.client, "monoslam/cam0/map?x=1;y") != []
        assert node.failures.counts() == {}
        made_resets.append(True)
        for p in pubs:
            p.close()
        watcher.close()
    assert np.asarray(made_resets).all()


def test_first_frame_after_the_match_becomes_a_pose(net: Net) -> None:  # noqa: F811
    """The publisher exists before the service: ``wait_for_subscriber`` returns once the
    service's subscriber has matched, and the very first frame, sent alone right then,
    is received and becomes a pose (no pause after the match)."""
    publisher = ImagePublisher(net.client, PublishOptions(camera="cam0"), CAMERA)
    watcher = PoseWatcher(net.client, "cam0")
    assert not publisher.has_subscriber()
    with ServiceNode(net.service, PROCESS, FakeFrontend):
        assert publisher.wait_for_subscriber(30.0, threading.Event())
        publisher.publish(frame_image(0), 0.0)
        assert wait_until(lambda: watcher.pose_count("cam0") == 1, 20.0)
        assert watcher.last_pose("cam0")["seq"] == 0  # type: ignore[index]
    publisher.close()
    watcher.close()
