"""Access control with zenoh's own configuration: the service opened with
``service/configs/acl_example.json5`` (user/password authentication, ACL rules) over
loopback, the others zenoh clients of it. A camera feeds only its camera; a viewer reads
poses and the trajectory but puts nothing (no fake poses, no frames, no made-up cameras);
neither resets nor reads the configuration, by any key expression; the operator may;
without credentials a session cannot even connect. One test per case."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from monoslam.service.client import PoseWatcher, query
from monoslam.service.config import ZenohSettings
from monoslam.service.image_publisher import ImagePublisher, PublishOptions
from monoslam.service.node import ServiceNode
from monoslam.service.session import zenoh_config
from test_service_doubles import CAMERA, frame_image, wait_until
from test_service_net import CONFIG, fake_factory, free_port

pytestmark = pytest.mark.timeout(60)

CONFIGS = Path(__file__).resolve().parents[1] / "service" / "configs"


def open_as(port: int, user: str | None, password: str | None = None,
            listen: bool = False) -> zenoh.Session:
    endpoint = (f"tcp/127.0.0.1:{port}",)
    if listen:  # the service: the example file, its dictionary path made absolute
        conf = zenoh_config(ZenohSettings(mode="peer", listen=endpoint, multicast_scouting=False,
                                          config_file=str(CONFIGS / "acl_example.json5")))
        conf.insert_json5("transport/auth/usrpwd/dictionary_file",
                          json.dumps(str(CONFIGS / "acl_example_credentials.txt")))
    else:
        conf = zenoh_config(ZenohSettings(mode="client", connect=endpoint,
                                          multicast_scouting=False))
        if user is not None:
            conf.insert_json5("transport/auth/usrpwd",
                              json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


@pytest.fixture
def port() -> Iterator[int]:
    yield free_port()


def test_viewer_cannot_reset_operator_can_stranger_cannot_connect(port: int) -> None:
    made: list = []
    config = replace(CONFIG, annotated_rate_hz=0.0)
    with open_as(port, None, listen=True) as service, \
            ServiceNode(service, config, fake_factory(made=made),
                        effective_config="secret: yes\n"):
        camera = open_as(port, "cam0", "cam0-secret")
        viewer = open_as(port, "viewer", "viewer-secret")
        operator = open_as(port, "operator", "operator-secret")
        for user, password in ((None, None), ("operator", "guessed")):
            # without (valid) credentials: no connection (a client cannot even open)
            with pytest.raises(zenoh.ZError):
                open_as(port, user, password).close()
        try:
            _connected(camera, viewer, operator)
            watcher = PoseWatcher(viewer, "cam0")
            publisher = ImagePublisher(camera, PublishOptions(camera="cam0"), CAMERA)
            assert publisher.wait_for_subscriber(10.0, threading.Event())
            for i in range(5):
                publisher.publish(frame_image(i), 1.0 + 0.1 * i)
                assert wait_until(lambda i=i: watcher.pose_count("cam0") == i + 1, 10.0)
            assert len(query(viewer, "monoslam/cam0/trajectory")) == 1  # allowed
            # refused: no reply at all, and the filter is not reset
            assert query(viewer, "monoslam/cam0/reset", timeout_s=1.0) == []
            assert query(viewer, "monoslam/cam0/config", timeout_s=1.0) == []
            viewer.put("monoslam/cam0/reset", b"")
            camera.put("monoslam/cam0/reset", b"")
            time.sleep(0.3)
            publisher.publish(frame_image(5), 2.0)
            assert wait_until(lambda: watcher.pose_count("cam0") == 6, 10.0)
            assert made[0].resets == 0
            # the operator may
            assert query(operator, "monoslam/cam0/config")[0][1] == b"secret: yes\n"
            assert json.loads(query(operator, "monoslam/cam0/reset")[0][1])["reset"] is True
            publisher.publish(frame_image(6), 2.1)
            assert wait_until(lambda: made[0].resets == 1, 10.0)
            publisher.close()
            watcher.close()
        finally:
            for s in (camera, viewer, operator):
                s.close()


CAMERAS = {"cam0": CAMERA, "cam1": CAMERA, "bogus": CAMERA}


def _connected(*sessions: zenoh.Session) -> None:
    for s in sessions:
        assert wait_until(lambda s=s: len(list(s.info.peers_zid()))
                          + len(list(s.info.routers_zid())) > 0, 10.0)


def _feed(publisher: ImagePublisher, watcher: PoseWatcher, camera: str, n: int,
          t0: float) -> None:
    """``n`` frames from ``t0``, each waited for as a pose (bounded)."""
    for i in range(n):
        before = watcher.pose_count(camera)
        publisher.publish(frame_image(i), t0 + 0.1 * i)
        assert wait_until(lambda b=before: watcher.pose_count(camera) > b, 10.0)


def test_a_viewer_cannot_read_the_configuration_by_any_key_expression(port: int) -> None:
    config = replace(CONFIG, annotated_rate_hz=0.0, map_rate_hz=0.0)
    with open_as(port, None, listen=True) as service, \
            ServiceNode(service, config, fake_factory(), effective_config="secret: yes\n",
                        calibrations=CAMERAS):
        camera = open_as(port, "cam0", "cam0-secret")
        viewer = open_as(port, "viewer", "viewer-secret")
        operator = open_as(port, "operator", "operator-secret")
        try:
            _connected(camera, viewer, operator)
            watcher = PoseWatcher(viewer, "cam0")
            publisher = ImagePublisher(camera, PublishOptions(camera="cam0"), CAMERA)
            assert publisher.wait_for_subscriber(10.0, threading.Event())
            _feed(publisher, watcher, "cam0", 2, 1.0)
            for who in (viewer, camera):
                for selector in ("monoslam/cam0/config", "monoslam/*/config", "monoslam/**",
                                 "**", "monoslam/cam0/*", "monoslam/cam0/conf$*",
                                 "monoslam/c$*/config"):
                    leaked = [k for k, v in query(who, selector, timeout_s=1.0)
                              if b"secret" in v]
                    assert leaked == [], selector
            assert query(operator, "monoslam/cam0/config")[0][1] == b"secret: yes\n"
            publisher.close()
            watcher.close()
        finally:
            for s in (camera, viewer, operator):
                s.close()


def test_no_subscriber_receives_a_pose_the_service_did_not_publish(port: int) -> None:
    config = replace(CONFIG, annotated_rate_hz=0.0, map_rate_hz=0.0)
    with open_as(port, None, listen=True) as service, \
            ServiceNode(service, config, fake_factory(), calibrations=CAMERAS):
        camera = open_as(port, "cam0", "cam0-secret")
        viewer = open_as(port, "viewer", "viewer-secret")
        listener = open_as(port, "viewer", "viewer-secret")
        try:
            _connected(camera, viewer, listener)
            received: list[bytes] = []
            sub = listener.declare_subscriber("monoslam/*/pose",
                                              lambda s: received.append(s.payload.to_bytes()))
            optimised: list[bytes] = []
            sub_opt = listener.declare_subscriber(
                "monoslam/*/pose_optimised", lambda s: optimised.append(s.payload.to_bytes()))
            watcher = PoseWatcher(listener, "cam0")
            publisher = ImagePublisher(camera, PublishOptions(camera="cam0"), CAMERA)
            assert publisher.wait_for_subscriber(10.0, threading.Event())
            fake = json.dumps({"camera": "cam0", "position_w": [99, 99, 99]}).encode()
            for k in range(3):
                for who in (viewer, camera):  # a viewer's and a camera's fake poses
                    who.put("monoslam/cam0/pose", fake)
                    who.put("monoslam/cam1/pose", fake)
                    who.put("monoslam/cam0/pose_optimised", fake)
                    who.put("0/monoslam/cam0/pose/geometry_msgs::msg::dds_::PoseStamped_/x",
                            fake)
                _feed(publisher, watcher, "cam0", 1, 1.0 + k)  # the service's own
            assert len(received) >= 3 and fake not in received
            assert fake not in optimised
            sub_opt.undeclare()
            sub.undeclare()
            publisher.close()
            watcher.close()
        finally:
            for s in (camera, viewer, listener):
                s.close()


def test_a_camera_feeds_only_its_camera(port: int) -> None:
    config = replace(CONFIG, annotated_rate_hz=0.0, map_rate_hz=0.0)
    with open_as(port, None, listen=True) as service, \
            ServiceNode(service, config, fake_factory(), calibrations=CAMERAS) as node:
        camera = open_as(port, "cam0", "cam0-secret")
        viewer = open_as(port, "viewer", "viewer-secret")
        try:
            _connected(camera, viewer)
            watcher = PoseWatcher(viewer, "*")
            other = ImagePublisher(camera, PublishOptions(camera="cam1"), CAMERA)
            own = ImagePublisher(camera, PublishOptions(camera="cam0"), CAMERA)
            for p in (other, own):
                assert p.wait_for_subscriber(10.0, threading.Event())
            for i in range(3):
                other.publish(frame_image(i), 1.0 + 0.1 * i)  # dropped on entry
                camera.put("monoslam/*/image", b"x")  # a wildcard key is no camera
                _feed(own, watcher, "cam0", 1, 1.0 + 0.1 * i)
            assert node.cameras == ["cam0"] and watcher.pose_count("cam1") == 0
            for p in (other, own):
                p.close()
            watcher.close()
        finally:
            for s in (camera, viewer):
                s.close()


def test_a_viewer_cannot_occupy_a_camera_slot_nor_restart_a_stream(port: int) -> None:
    made: list = []
    config = replace(CONFIG, annotated_rate_hz=0.0, map_rate_hz=0.0, max_cameras=1)
    with open_as(port, None, listen=True) as service, \
            ServiceNode(service, config, fake_factory(made=made),
                        calibrations=CAMERAS) as node:
        camera = open_as(port, "cam0", "cam0-secret")
        viewer = open_as(port, "viewer", "viewer-secret")
        try:
            _connected(camera, viewer)
            watcher = PoseWatcher(viewer, "*")
            squatter = ImagePublisher(viewer, PublishOptions(camera="bogus"), CAMERA)
            intruder = ImagePublisher(viewer, PublishOptions(camera="cam0"), CAMERA)
            own = ImagePublisher(camera, PublishOptions(camera="cam0"), CAMERA)
            for p in (squatter, intruder, own):
                assert p.wait_for_subscriber(10.0, threading.Event())
            for i in range(3):
                squatter.publish(frame_image(i), 1.0 + 0.1 * i)
            _feed(own, watcher, "cam0", 3, 5.0)  # the one slot is cam0's
            for i in range(3):  # timestamps back on cam0: would restart its stream
                intruder.publish(frame_image(i), 0.1 * i)
            _feed(own, watcher, "cam0", 2, 6.0)
            assert node.cameras == ["cam0"]
            status = node.pipeline("cam0").status()
            assert status["stream_restarts"] == 0 and made[0].resets == 0
            assert status["frames_received"] == 5
            for p in (squatter, intruder, own):
                p.close()
            watcher.close()
        finally:
            for s in (camera, viewer):
                s.close()
