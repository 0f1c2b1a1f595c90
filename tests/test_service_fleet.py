"""Several service instances on one zenoh network (clients of a router, loopback only)
divide the cameras with liveliness tokens: each camera served by exactly one instance, up
to max_cameras each; an instance that stops or is SIGKILLed has its cameras taken over.
Also the fleet-token grammar and the rule that a lower zenoh id wins a tie."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from monoslam.service.claims import parse_fleet_key, zid_rank
from monoslam.service.client import PoseWatcher
from monoslam.service.config import ServiceConfig, ZenohSettings
from monoslam.service.image_publisher import ImagePublisher, PublishOptions
from monoslam.service.node import ServiceNode
from monoslam.service.session import open_session
from monoslam.tools.demo import stop_process
from test_service_doubles import CAMERA, FakeFrontend, frame_image, wait_until
from test_service_net import free_port

pytestmark = pytest.mark.timeout(120)

FLEET = ServiceConfig(status_period_s=0.2, map_rate_hz=0.0, workers="thread", max_cameras=2,
                      claim_settle_s=0.25)


def router(port: int) -> zenoh.Session:
    return open_session(ZenohSettings(mode="router", listen=(f"tcp/127.0.0.1:{port}",),
                                      multicast_scouting=False))


def client(port: int) -> zenoh.Session:
    return open_session(ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",),
                                      multicast_scouting=False))


class Cameras:
    """Publishes frames of several cameras at ~30 Hz on a thread until stopped."""

    def __init__(self, session: zenoh.Session, names: list[str]) -> None:
        self.publishers = [ImagePublisher(session, PublishOptions(camera=n), CAMERA)
                           for n in names]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        i = 0
        while not self._stop.wait(1 / 30):
            for p in self.publishers:
                p.publish(frame_image(i % 50), i / 30)
            i += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for p in self.publishers:
            p.close()


@pytest.fixture
def port() -> Iterator[int]:
    yield free_port()


def test_fleet_token_keys() -> None:
    assert parse_fleet_key("monoslam", "monoslam/@fleet/owner/cam0/ab12") == ("owner", "cam0",
                                                                             "ab12")
    assert parse_fleet_key("monoslam", "monoslam/@fleet/instance/ab12") == ("instance", None,
                                                                           "ab12")
    assert parse_fleet_key("monoslam", "monoslam/cam0/pose") is None
    assert parse_fleet_key("monoslam", "monoslam/@fleet/owner/cam0") is None
    assert zid_rank("0a") < zid_rank("b") and zid_rank("not hex") > zid_rank("f" * 32)


def test_instances_divide_cameras_and_take_over_when_one_stops(port: int) -> None:
    names = ["cam0", "cam1", "cam2", "cam3"]
    with router(port) as hub:
        sessions = [client(port) for _ in range(3)]
        nodes = [ServiceNode(s, FLEET, FakeFrontend, calibrations=dict.fromkeys(names, CAMERA))
                 for s in sessions]
        watcher_session = client(port)
        pub_session = client(port)
        try:
            for node in nodes:
                node.start()
            watcher = PoseWatcher(watcher_session, "*")
            cams = Cameras(pub_session, names)

            def served() -> dict[str, list[str]]:
                out: dict[str, list[str]] = {n: [] for n in names}
                for node in nodes:
                    for c in node.cameras:
                        out[c].append(node.zid)
                return out

            def each_once() -> bool:
                return all(len(v) == 1 for v in served().values())

            assert wait_until(each_once, 20.0), served()
            assert all(len(node.cameras) <= 2 for node in nodes)
            # stays so: no camera changes hands or is served twice while all run
            for _ in range(10):
                time.sleep(0.1)
                assert each_once(), served()
            assert wait_until(lambda: all(watcher.pose_count(n) > 5 for n in names), 10.0)
            # the status says which instance serves the camera
            owners = served()
            assert all((watcher.status(n) or {}).get("instance") in (owners[n][0], None)
                       for n in names)

            # the instance with the most cameras stops: the others take them over
            victim = max(nodes, key=lambda n: len(n.cameras))
            orphaned = victim.cameras
            victim.close()
            nodes.remove(victim)
            counts = {c: watcher.pose_count(c) for c in orphaned}
            assert wait_until(each_once, 20.0), served()
            assert wait_until(lambda: all(watcher.pose_count(c) > counts[c] + 5
                                          for c in orphaned), 20.0)
            cams.close()
            watcher.close()
        finally:
            for node in nodes:
                node.close()
            for s in [*sessions, watcher_session, pub_session]:
                s.close()
        del hub


def _serve(port: int, tmp_path: Path, zid: str) -> subprocess.Popen[bytes]:
    conf = tmp_path / f"{zid}.json5"
    conf.write_text(f'{{id: "{zid}"}}\n')  # a known zenoh id for this instance
    # no EKF warm-up in the spare workers: these instances run no EKF
    service = tmp_path / "serve.yaml"
    service.write_text("service: {worker_warmup_frames: 0, status_period_s: 0.2}\n")
    return subprocess.Popen(
        [sys.executable, "-m", "monoslam.tools.cli", "serve", "--frontend", "none",
         "--config", str(service), "--mode", "client", "-e", f"tcp/127.0.0.1:{port}",
         "--no-multicast", "--zenoh-config", str(conf)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_sigkilled_instance_cameras_are_taken_over(port: int, tmp_path: Path) -> None:
    names = ["cam0", "cam1"]
    with router(port) as hub:
        procs = {zid: _serve(port, tmp_path, zid) for zid in ("aaaa", "bbbb")}
        watcher_session = client(port)
        pub_session = client(port)
        try:
            watcher = PoseWatcher(watcher_session, "*")
            cams = Cameras(pub_session, names)

            def owners() -> dict[str, str | None]:
                return {n: (watcher.status(n) or {}).get("instance") for n in names}

            assert wait_until(lambda: all(watcher.pose_count(n) > 10 for n in names)
                              and all(owners().values()), 60.0), owners()
            victim = owners()["cam0"]
            assert victim in procs
            procs[victim].send_signal(signal.SIGKILL)
            procs[victim].wait(10)
            survivor = ({"aaaa", "bbbb"} - {victim}).pop()
            counts = {n: watcher.pose_count(n) for n in names}
            assert wait_until(lambda: all(watcher.pose_count(n) > counts[n] + 10
                                          for n in names), 20.0)
            assert wait_until(lambda: set(owners().values()) == {survivor}, 5.0), owners()
            assert procs[survivor].poll() is None
            cams.close()
            watcher.close()
        finally:
            for proc in procs.values():
                stop_process(proc, 15.0)
            watcher_session.close()
            pub_session.close()
        del hub


def test_settle_waits_only_when_other_instances_exist(port: int) -> None:
    """Alone, an instance serves a new camera from its first frame; with another instance
    alive it waits claim_settle_s first (so that two never serve one camera)."""
    config = replace(FLEET, claim_settle_s=5.0)
    with router(port) as hub:
        a, b, c = client(port), client(port), client(port)
        try:
            with ServiceNode(a, config, FakeFrontend, calibrations={"cam0": CAMERA}) as first:
                pub = ImagePublisher(c, PublishOptions(camera="cam0"), CAMERA)
                assert pub.wait_for_subscriber(5.0, threading.Event())
                pub.publish(frame_image(0), 0.0)
                assert wait_until(lambda: first.cameras == ["cam0"], 5.0)
                with ServiceNode(b, config, FakeFrontend,
                                 calibrations={"cam1": CAMERA}) as second:
                    assert wait_until(lambda: first.claims is not None
                                      and first.claims.others_alive(), 5.0)
                    pub1 = ImagePublisher(c, PublishOptions(camera="cam1"), CAMERA)
                    assert pub1.wait_for_subscriber(5.0, threading.Event())
                    pub1.publish(frame_image(0), 0.0)
                    time.sleep(0.5)
                    # both instances claimed cam1; nobody serves it before the settle time
                    assert "cam1" not in first.cameras + second.cameras
                    pub1.close()
                pub.close()
        finally:
            for s in (a, b, c):
                s.close()
        del hub
