"""End to end with the real EKF front end, and the command-line programs as processes:
synthetic frames -> publisher -> service -> client, compared with ground truth and with
the same front end run offline; clean exit of ``monoslam serve`` on SIGINT/SIGTERM; the
demo."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from monoslam.service.client import PoseWatcher
from monoslam.service.config import ServiceConfig
from monoslam.service.image_publisher import ImagePublisher, PublishOptions
from monoslam.service.node import ServiceNode
from monoslam.service.session import loopback_settings, open_session
from monoslam.service.trajectory import Trajectory, read_tum
from test_service_doubles import frame_image, wait_until
from test_service_net import free_port

frontend_module = pytest.importorskip("monoslam.filters.frontend")


@pytest.mark.timeout(90)
def test_streamed_trajectory_matches_offline_and_ground_truth() -> None:
    from monoslam.filters.config import FrontendConfig
    from monoslam.tools.io.evaluation import evaluate
    from monoslam.tools.io.synth import SynthOptions, generate
    from threadpoolctl import threadpool_limits

    seq = generate(SynthOptions(width=320, height=240, frames=120, seed=1, supersample=1))
    frames = list(seq.frames())
    from monoslam.service.frontends import EkfFrontendSpec

    config = FrontendConfig()
    factory = EkfFrontendSpec(config, seed=0)  # in the camera's worker process

    port = free_port()
    with threadpool_limits(limits=1), \
            open_session(loopback_settings(port, listen=True)) as service, \
            open_session(loopback_settings(port, listen=False)) as client:
        assert wait_until(lambda: len(list(client.info.peers_zid())) > 0, 10.0)
        with ServiceNode(service, ServiceConfig(), factory):
            watcher = PoseWatcher(client, "cam0")
            publisher = ImagePublisher(client, PublishOptions(camera="cam0"), seq.camera)
            assert publisher.wait_for_subscriber(5.0, threading.Event())
            for i, (stamp_s, gray) in enumerate(frames):  # lock step: no frame dropped
                publisher.publish(gray, stamp_s)
                assert wait_until(lambda i=i: watcher.pose_count("cam0") == i + 1, 5.0)
            streamed = watcher.trajectory("cam0")
            publisher.close()
            watcher.close()
        # the same front end offline gives the same poses (the service changes nothing)
        offline = frontend_module.Frontend(seq.camera, config, seed=0)
        poses = [offline.process(g, t, i).T_w_c for i, (t, g) in enumerate(frames)]
    reference = Trajectory.from_poses(np.array([t for t, _ in frames]), np.array(poses))
    assert streamed.stamps_s == pytest.approx(reference.stamps_s)
    assert np.abs(streamed.positions_w - reference.positions_w).max() < 1e-6
    result = evaluate(seq.groundtruth, streamed, align="sim3")
    # measured 6.4 % of the 0.73 m path at this commit (320x240, 120 frames, seed 1);
    # the bound is 2x that
    assert result.ate_rmse < 0.13 * seq.groundtruth.path_length()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "monoslam.tools.cli", *args]


@pytest.mark.timeout(60)
def test_serve_exits_cleanly_on_signal_and_saves_the_trajectory(tmp_path: Path) -> None:
    """SIGTERM (SIGINT and a whole process group: tests/test_service_stop.py)."""
    from test_service_doubles import CAMERA

    port = free_port()
    traj = tmp_path / "traj.txt"
    proc = subprocess.Popen(
        _cli("serve", "--frontend", "none", "-l", f"tcp/127.0.0.1:{port}", "--no-multicast",
             "--out", str(traj)),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        with open_session(loopback_settings(port, listen=False)) as client:
            assert wait_until(lambda: len(list(client.info.peers_zid())) > 0, 20.0)
            watcher = PoseWatcher(client, "cam0")
            publisher = ImagePublisher(client, PublishOptions(camera="cam0"), CAMERA)
            assert publisher.wait_for_subscriber(20.0, threading.Event())
            for i in range(10):
                publisher.publish(frame_image(i), 1.0 + 0.05 * i)
                time.sleep(0.05)
            # every frame that arrived is a pose or a counted drop (the first ones may be
            # superseded while the camera's pipeline starts on a loaded machine). Frames and
            # poses travel with congestion control DROP, so on a loaded machine zenoh may
            # drop one on the way: the file is compared with the service's own count.
            counts: list[tuple[int, int, int]] = []

            def settled() -> bool:
                st = watcher.status("cam0") or {}
                if not st.get("frames_received"):
                    return False
                counts.append((st["frames_received"], st["frames_processed"], st["frames_dropped"]))
                return (st["frames_processed"] + st["frames_dropped"] == st["frames_received"]
                        and len(counts) > 5 and len(set(counts[-5:])) == 1)

            assert wait_until(settled, 15.0, 0.2), (
                f"status {watcher.status('cam0')}, poses {watcher.pose_count('cam0')}")
            frames_received, frames_processed, _ = counts[-1]
            assert frames_received >= 8 and frames_processed >= 5, counts[-1]
            assert watcher.pose_count("cam0") <= frames_processed
            publisher.close()
            watcher.close()
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, output.decode()
    assert len(read_tum(traj)) == frames_processed


@pytest.mark.timeout(120)
def test_demo_command(tmp_path: Path) -> None:
    proc = subprocess.run(
        # 20 Hz: the service keeps up on a loaded machine too (newest frame wins, so at
        # 30 Hz a busy machine streams fewer poses)
        _cli("demo", "--frames", "40", "--fps", "20", "--width", "320", "--height", "240",
             "--supersample", "1", "--out", str(tmp_path)),
        capture_output=True, timeout=110)
    text = proc.stdout.decode()
    assert proc.returncode == 0, text + proc.stderr.decode()
    assert "ATE (Sim(3) aligned)" in text and "frames out (poses)" in text
    assert len(read_tum(tmp_path / "streamed.txt")) > 20
