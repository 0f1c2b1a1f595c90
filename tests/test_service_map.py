"""The keyframe map in the live service: map files per camera, the status and message
fields, and a take-over (issue 9) that relocalises in the dead owner's saved map."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from monoslam.filters.estimate import Estimate, FeatureReport, TrackingState
from monoslam.service.client import PoseWatcher
from monoslam.service.config import CameraEntry, ServiceConfig
from monoslam.service.image_publisher import ImagePublisher, PublishOptions
from monoslam.service.messages import map_message, mean_inlier_nis, pose_message
from monoslam.tools.demo import stop_process
from monoslam.tools.io.synth import SynthOptions
from test_service_doubles import wait_until
from test_service_fleet import client, router
from test_service_net import free_port

from tests.renders import rendered


def test_map_file_per_camera() -> None:
    config = ServiceConfig(map_dir="maps", cameras=(CameraEntry("cam0", map_file="a.npz"),
                                                    CameraEntry("cam1")))
    assert config.map_file("cam0") == "a.npz"
    assert config.map_file("cam1") == str(Path("maps") / "cam1.npz")
    assert config.map_file("other") == str(Path("maps") / "other.npz")
    assert ServiceConfig().map_file("cam0") == ""


def _estimate(features: tuple[FeatureReport, ...]) -> Estimate:
    return Estimate(timestamp=1.0, frame_index=3, T_w_c=np.eye(4), pose_cov_w=np.eye(6),
                    v_w=np.zeros(3), omega_c=np.zeros(3), state=TrackingState.TRACKING,
                    features=features)


def test_pose_nis_and_map_searched() -> None:
    S = np.diag([4.0, 1.0])
    inlier = FeatureReport(1, np.zeros(3), np.eye(3), "xyz", uv_predicted=np.array([10.0, 10]),
                           S=S, uv_measured=np.array([12.0, 11]), matched=True)  # 1 + 1
    other = FeatureReport(2, np.zeros(3), np.eye(3), "xyz", uv_predicted=np.array([5.0, 5]),
                          S=S, uv_measured=np.array([5.0, 8]), matched=True)     # 0 + 9
    outlier = FeatureReport(3, np.zeros(3), np.eye(3), "xyz", uv_predicted=np.array([1.0, 1]),
                            S=S, uv_measured=np.array([50.0, 1]), matched=False)
    unsearched = FeatureReport(4, np.zeros(3), np.eye(3), "xyz",
                               uv_predicted=np.array([1.0, 1]), S=S, searched=False)
    out_of_view = FeatureReport(5, np.zeros(3), np.eye(3), "inverse_depth")
    est = _estimate((inlier, other, outlier, unsearched, out_of_view))
    assert mean_inlier_nis(est) == pytest.approx(5.5)  # (2 + 9) / 2: inliers only
    assert pose_message("cam0", est, 3, {}, 0)["nis"] == pytest.approx(5.5)
    assert pose_message("cam0", _estimate(()), 3, {}, 0)["nis"] is None
    searched = [f["searched"] for f in map_message("cam0", est, 3)["features"]]
    assert searched == [True, True, True, False, False]


def test_no_pose_while_the_front_end_has_no_filter() -> None:
    """The placeholder estimate of a front end without a filter (initialising after a
    start, a reset or a take-over) is sent as an invalid pose, not as the origin."""
    from dataclasses import replace

    placeholder = replace(_estimate(()), state=TrackingState.INITIALISING,
                          pose_cov_w=np.eye(6) * 1e6)
    m = pose_message("cam0", placeholder, 3, {}, 0)
    assert m["valid"] is False and m["position_w"] is None and m["q_wc_wxyz"] is None
    assert m["pose_cov_w"] is None and m["state"] == "initialising"
    feature = FeatureReport(1, np.zeros(3), np.eye(3), "xyz")
    lost_with_filter = replace(_estimate((feature,)), state=TrackingState.LOST)
    assert pose_message("cam0", lost_with_filter, 4, {}, 0)["valid"] is True
    tracking = pose_message("cam0", _estimate(()), 5, {}, 0)
    assert tracking["valid"] is True and tracking["position_w"] == [0.0, 0.0, 0.0]


# --------------------------------------------------------------------------- take-over
FRAMES = 90


@pytest.fixture(scope="module")
def room() -> Any:
    # rendered once per test process, shared with the other service files (tests/renders.py)
    return rendered(SynthOptions(width=320, height=240, frames=FRAMES, motion="smooth", seed=3))


def test_camera_map_is_saved_on_close_and_reloaded(room: Any, tmp_path: Path) -> None:
    """A bad map file is logged and replaced; close() saves the map and stops the map's
    worker process; the next front end of the camera loads it and relocalises at once."""
    from monoslam.backends.mapping.config import KeyframeMapConfig
    from monoslam.backends.mapping.files import load_map
    from monoslam.filters.config import FrontendConfig
    from monoslam.service.frontends import EkfFrontendSpec

    service = ServiceConfig(map_dir=str(tmp_path), map_save_period_s=0.0)
    spec = EkfFrontendSpec(FrontendConfig(), 0, KeyframeMapConfig()).for_camera("cam0",
                                                                                service)
    (tmp_path / "cam0.npz").write_bytes(b"not a map")
    frames = list(room.frames())
    first: Any = spec(room.camera)
    try:
        assert first.loaded is None
        for i, (t, gray) in enumerate(frames[:60]):
            first.process(gray, t, i)
    finally:
        first.close()
    assert not first.relocaliser._engine._process.is_alive()  # the map worker stopped
    assert len(load_map(tmp_path / "cam0.npz", room.camera)["kf_id"]) >= 2
    second: Any = spec(room.camera)
    try:
        t, gray = frames[59]
        # the answer comes from the map worker a few frames later (never waited for):
        # the same image again, 1 ms apart, until it has come (bounded)
        for k in range(400):
            estimate = second.process(gray, t + 1e-3 * k, k)
            if estimate.relocalised:
                break
            time.sleep(0.02)
        assert second.loaded == str(tmp_path / "cam0.npz")
        assert estimate.relocalised
        assert second.status_fields()["relocalisations"] == 1
        assert second.status_fields()["reanchors"] == 0  # relocalised in the loaded map, no new map
    finally:
        second.close()


def test_claim_relocalises_in_the_owners_last_save(room: Any, tmp_path: Path) -> None:
    """A standby holds the owner's map as it was when it was prepared; the owner then
    maps on and saves more keyframes. The claim loads that last save before it
    relocalises the camera's newest frame (in the older map the relocalised pose would
    be the owner's drift since away from its last pose)."""
    from monoslam.backends.mapping.config import KeyframeMapConfig
    from monoslam.backends.mapping.files import load_map
    from monoslam.filters.config import FrontendConfig
    from monoslam.service.codecs import DecodeLimits
    from monoslam.service.frontends import EkfFrontendSpec
    from monoslam.service.standby import Standby
    from test_service_standby import _sample

    frames = list(room.frames())

    def mapped(frames_n: int, name: str) -> Path:
        """The map file of an owner that tracked the first ``frames_n`` frames."""
        service = ServiceConfig(map_dir=str(tmp_path / name), map_save_period_s=0.0)
        owner: Any = EkfFrontendSpec(FrontendConfig(), 0, KeyframeMapConfig()).for_camera(
            "cam0", service)(room.camera)
        try:
            for i in range(frames_n):
                owner.process(frames[i][1], frames[i][0], i)
        finally:
            owner.close()  # saves its map
        return tmp_path / name / "cam0.npz"

    shared = tmp_path / "shared" / "cam0.npz"
    shared.parent.mkdir()
    mapped(40, "early").replace(shared)
    first_save = len(load_map(shared, room.camera)["kf_id"])
    spec = EkfFrontendSpec(FrontendConfig(), 0, KeyframeMapConfig()).for_camera(
        "cam0", ServiceConfig(map_dir=str(shared.parent)))
    standby = Standby("cam0", spec, room.camera, spec.map_file, refresh_s=1e6)
    try:
        mapped(FRAMES, "last").replace(shared)  # the owner's last save, renamed over
        last_save = len(load_map(shared, room.camera)["kf_id"])
        assert last_save > first_save  # the owner's last keyframes are in the file only
        loaded: Any = standby.frontend
        assert loaded.relocaliser.summary()["keyframes_loaded"] == first_save
        t, gray = frames[FRAMES - 1]
        standby.claimed(_sample(gray, t, FRAMES - 1), DecodeLimits(10_000_000, 10_000_000))
        assert loaded.relocaliser.summary()["keyframes_loaded"] == last_save
    finally:
        standby.close()


def _serve(port: int, workdir: Path, zid: str, config: Path) -> subprocess.Popen[bytes]:
    zconf = workdir / f"{zid}.json5"
    zconf.write_text(f'{{id: "{zid}"}}\n')
    return subprocess.Popen(
        [sys.executable, "-m", "monoslam.tools.cli", "serve", "--config", str(config),
         "--mode", "client", "-e", f"tcp/127.0.0.1:{port}", "--no-multicast",
         "--zenoh-config", str(zconf)],
        stdout=subprocess.DEVNULL, stderr=(workdir / f"{zid}.log").open("wb"))


class StillAfterEnd:
    """Publishes the sequence at ~30 Hz, then its last image again and again (a camera
    standing still), timestamps always increasing, until stopped."""

    def __init__(self, session: zenoh.Session, seq: Any) -> None:
        self._frames = list(seq.frames())
        self.publisher = ImagePublisher(session, PublishOptions(camera="cam0"), seq.camera)
        self._stop = threading.Event()
        self.sent = 0
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        dt = 1 / 30
        while not self._stop.wait(dt):
            _, gray = self._frames[min(self.sent, len(self._frames) - 1)]
            self.publisher.publish(gray, self.sent * dt)
            self.sent += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.publisher.close()


def _instances(session: zenoh.Session) -> set[str]:
    replies = session.liveliness().get("monoslam/@fleet/instance/*", timeout=1.0)
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}


@pytest.mark.timeout(180)
def test_taken_over_camera_relocalises_in_the_saved_map(room: Any, tmp_path: Path) -> None:
    port = free_port()
    maps = tmp_path / "maps"
    config = tmp_path / "serve.yaml"
    config.write_text(f"service: {{map_dir: '{maps}', map_save_period_s: 0.5, "
                      "status_period_s: 0.2, map_rate_hz: 0}\n")
    poses: list[tuple[float, dict[str, Any]]] = []

    def on_pose(message: dict[str, Any]) -> None:
        poses.append((time.monotonic(), message))

    with router(port) as hub:
        procs = {z: _serve(port, tmp_path, z, config) for z in ("aaaa", "bbbb")}
        session = client(port)
        camera = StillAfterEnd(session, room)
        try:
            watcher = PoseWatcher(session, "cam0", on_pose=on_pose)
            assert wait_until(lambda: _instances(session) >= {"aaaa", "bbbb"}, 90.0, 0.2)
            assert camera.publisher.wait_for_subscriber(10.0, threading.Event())
            camera.start()

            def saved() -> bool:  # the map as it is now is on disk
                kmap = (watcher.status("cam0") or {}).get("keyframe_map") or {}
                return (kmap.get("keyframes", 0) >= 4 and not kmap.get("queued", 1)
                        and kmap.get("saved_keyframes") == kmap.get("keyframes"))

            # the owner has tracked the whole sequence, stands still, and saved its map
            assert wait_until(lambda: camera.sent > FRAMES + 15 and saved(), 90.0, 0.1), \
                (watcher.status("cam0") or {}).get("keyframe_map")
            status = watcher.status("cam0") or {}
            victim = status["instance"]
            survivor = ({"aaaa", "bbbb"} - {victim}).pop()
            assert (maps / "cam0.npz").is_file()
            last = np.array(watcher.last_pose("cam0")["position_w"])  # type: ignore[index]
            path = watcher.trajectory("cam0").positions_w
            path_length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
            procs[victim].send_signal(signal.SIGKILL)
            procs[victim].wait(10)
            killed_at = time.monotonic()
            # the owner's last poses may be in flight for a few ms after its death; the
            # taker's cannot come before its claim (liveliness lost, claim settled)
            taker_from_s = killed_at + 0.1

            def taker_poses() -> list[tuple[float, dict[str, Any]]]:
                return [(t, m) for t, m in list(poses) if t >= taker_from_s]

            assert wait_until(lambda: sum(1 for _, m in taker_poses()
                                          if m["state"] == "tracking") >= 5, 60.0, 0.1)
            taker = [m for _, m in taker_poses()]
            first_reloc = next(i for i, m in enumerate(taker) if m["relocalised"])
            # relocalised (the map worker's answer comes a few frames after the request,
            # never waited for) before any pose of a new map
            assert all(m["state"] != "tracking" for m in taker[:first_reloc])
            p = np.array(taker[first_reloc]["position_w"])
            jump = float(np.linalg.norm(p - last))
            # in the owner's frame: far closer to its last pose than the path it walked
            # (a new map would start at the origin, a path length away)
            assert jump < 0.25 * path_length, (jump, path_length, last, p)
            took_s = next(t for t, m in taker_poses() if m["relocalised"]) - killed_at
            # a status taken just before the relocalised frame may arrive after its pose
            assert wait_until(lambda: (watcher.status("cam0") or {}).get("instance")
                              == survivor and (watcher.status("cam0") or {}).get(
                                  "relocalisations", 0) >= 1, 5.0), watcher.status("cam0")
            status = watcher.status("cam0") or {}
            assert status["keyframe_map"]["loaded_from"] == str(maps / "cam0.npz")
            print(f"take-over: relocalised pose {took_s:.2f} s after the SIGKILL, "
                  f"{jump:.4f} from the owner's last pose (path {path_length:.3f})")
            watcher.close()
        finally:
            camera.close()
            for proc in procs.values():
                stop_process(proc, 15.0)
            session.close()
        del hub


def test_synthetic_source_takes_the_relocalisation_demo_options() -> None:
    from monoslam.tools.live.sources import SourceError, open_source

    src: Any = open_source("synthetic:frames=10,width=160,height=120,kidnap=4:3,laps=1")
    assert src.options.kidnap == (4, 3) and src.options.laps == 1
    src = open_source("synthetic:frames=10,width=160,height=120,motion=disturbance,"
                      "jolt_deg=5,blackout=2:3")
    assert src.options.jolt_deg == 5.0 and src.options.blackout == (2, 3)
    with pytest.raises(SourceError, match="START:LEN"):
        open_source("synthetic:blackout=4")
