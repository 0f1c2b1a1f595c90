"""The service as an integrator meets it: a client written from ``service/README.md``
alone (raw zenoh, a frame header packed from the documented table, JSON parsed by hand,
none of ``monoslam.service``'s client code) against ``monoslam serve`` as a process.

Pins what the document promises: the example header bytes, frames in two encodings
becoming one pose each with the documented fields, bad frames counted under their
documented drop reasons while the stream goes on, the trajectory (TUM text) and
configuration (YAML) queries, and a reset that needs the exact key."""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
import zenoh
from test_service_net import free_port

README = Path(__file__).resolve().parents[1] / "service" / "README.md"
# "Frame header": little-endian magic, version, encoding, name length, sequence number,
# capture ns, publish wall-clock ns, width, height, then the name
HEADER = struct.Struct("<4sBBHQqqII")
MONO8, PNG = 1, 5
WIDTH, HEIGHT = 64, 48
POSE_FIELDS = {"schema", "camera", "seq", "stamp_s", "valid", "position_w", "q_wc_wxyz",
               "pose_cov_w", "v_w", "omega_c", "state", "n_features", "n_matched",
               "reinitialised", "multiview_start", "relocalised", "nis", "latency_ms",
               "sent_ns"}


def header(encoding: int, seq: int, stamp_ns: int, width: int = WIDTH, height: int = HEIGHT,
           camera: str = "cam0", sent_ns: int | None = None) -> bytes:
    name = camera.encode()
    sent = time.time_ns() if sent_ns is None else sent_ns
    return HEADER.pack(b"MSLF", 1, encoding, len(name), seq, stamp_ns, sent, width,
                       height) + name


def test_the_documented_example_header_is_the_table_packed() -> None:
    text = README.read_text()
    example = text[text.index("Example: frame 45"):]
    hex_bytes = re.findall(r"\b[0-9a-f]{2}\b", example[example.index("\n\n"):
                                                       example.index("The publish time")])
    documented = bytes(int(h, 16) for h in hex_bytes)
    assert documented == header(MONO8, 45, 1_500_000_000, 320, 240,
                                sent_ns=1_797_068_000_123_456_789)


def _session(port: int) -> zenoh.Session:
    # "Everything here works peer to peer with no router": connect, no multicast scouting
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _until(predicate: Any, timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return bool(predicate())


def _image(i: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.integers(0, 255, (HEIGHT, WIDTH), dtype=np.uint8)


@pytest.fixture()
def service(tmp_path: Path) -> Iterator[int]:
    port = free_port()
    calibration = tmp_path / "cam0.yaml"  # README "Your own camera"
    calibration.write_text(f"width: {WIDTH}\nheight: {HEIGHT}\nfx: 50.0\nfy: 50.0\n"
                           "cx: 31.5\ncy: 23.5\ndistortion_model: none\ndistortion: []\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "monoslam.tools.cli", "serve", "--frontend", "none",
         "-l", f"tcp/127.0.0.1:{port}", "--no-multicast", "--camera", f"cam0={calibration}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@pytest.mark.timeout(90)
def test_a_client_written_from_the_readme(service: int) -> None:
    session = _session(service)
    poses: list[dict[str, Any]] = []
    statuses: list[dict[str, Any]] = []
    lock = threading.Lock()

    def keep(into: list[dict[str, Any]]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                into.append(json.loads(sample.payload.to_bytes()))
        return on_sample

    subscribers = [session.declare_subscriber("monoslam/cam0/pose", keep(poses)),
                   session.declare_subscriber("monoslam/cam0/status", keep(statuses))]
    publisher = session.declare_publisher("monoslam/cam0/image")
    try:
        # the service answers queries once it is up: the configuration, YAML
        config: list[str] = []

        def config_answered() -> bool:
            replies = session.get("monoslam/cam0/config", timeout=1.0)
            config.extend(r.ok.payload.to_bytes().decode() for r in replies if r.ok)
            return bool(config)

        assert _until(config_answered, 30.0, 0.2), "no answer to monoslam/cam0/config"
        assert isinstance(yaml.safe_load(config[0]), dict)
        assert _until(lambda: publisher.matching_status.matching, 10.0)

        good: list[tuple[int, int]] = []  # (seq, stamp ns) of the frames sent well-formed
        stamp_ns = 1_000_000_000
        for i in range(12):
            stamp_ns += 50_000_000
            if i % 4 == 3:  # a complete PNG file
                ok, png = cv2.imencode(".png", _image(i))
                assert ok
                publisher.put(png.tobytes(), attachment=header(PNG, i, stamp_ns))
            else:  # raw rows without padding
                publisher.put(_image(i).tobytes(), attachment=header(MONO8, i, stamp_ns))
            good.append((i, stamp_ns))
            time.sleep(0.05)
        bad = {  # documented drop reason -> a frame that has it, each after the last good one
            "size_mismatch": (_image(0).tobytes()[:-1], header(MONO8, 12, stamp_ns + 1)),
            "bad_header": (_image(0).tobytes(), b"XXXX" + header(MONO8, 13, stamp_ns + 2)[4:]),
            "calibration_mismatch": (np.zeros((HEIGHT, WIDTH + 2), np.uint8).tobytes(),
                                     header(MONO8, 14, stamp_ns + 3, WIDTH + 2)),
            "out_of_order": (_image(0).tobytes(), header(MONO8, 15, stamp_ns - 10_000_000)),
        }
        for payload, attachment in bad.values():
            publisher.put(payload, attachment=attachment)
            time.sleep(0.05)
        # and the stream goes on
        stamp_ns += 50_000_000
        publisher.put(_image(16).tobytes(), attachment=header(MONO8, 16, stamp_ns))
        good.append((16, stamp_ns))

        def last_status() -> dict[str, Any]:
            with lock:
                return statuses[-1] if statuses else {}

        def settled() -> bool:
            st = last_status()
            dropped = st.get("dropped", {})
            return (st.get("frames_processed", 0) + dropped.get("busy", 0) >= len(good)
                    and all(dropped.get(reason) for reason in bad))

        assert _until(settled, 20.0), last_status()
        status = last_status()
        assert status["schema"] == "monoslam/status/1" and status["camera"] == "cam0"
        # every sequence number arrived (loopback; the bad-header frame has none)
        assert status["frames_received"] == len(good) + len(bad)
        assert status["sequence_gaps"] <= 1
        assert {r: status["dropped"][r] for r in bad} == {r: 1 for r in bad}
        assert _until(lambda: len(poses) >= status["frames_processed"], 5.0)
        with lock:
            received = list(poses)
        # one pose per processed frame, in the documented form, for the frames sent well
        assert len(received) == status["frames_processed"] >= len(good) - 3
        sent = dict(good)
        for pose in received:
            assert set(pose) >= POSE_FIELDS, POSE_FIELDS - set(pose)
            assert pose["schema"] == "monoslam/pose/1" and pose["camera"] == "cam0"
            assert pose["stamp_s"] == pytest.approx(sent[pose["seq"]] * 1e-9)
            assert pose["latency_ms"]["total"] >= pose["latency_ms"]["frontend"] >= 0.0
            if pose["valid"]:
                assert len(pose["position_w"]) == 3 and len(pose["pose_cov_w"]) == 36
            else:  # "never a made-up pose at the origin"
                assert pose["position_w"] is None and pose["q_wc_wxyz"] is None

        # the trajectory: TUM text of the valid poses
        replies = list(session.get("monoslam/cam0/trajectory", timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
        rows = [line.split() for line in replies[0].ok.payload.to_bytes().decode().splitlines()
                if line.strip() and not line.startswith("#")]
        assert len(rows) == sum(1 for p in received if p["valid"])
        assert all(len(r) == 8 for r in rows)

        # a reset needs the exact key: a wildcard selector gets an error reply per camera
        refused = list(session.get("monoslam/*/reset", timeout=5.0))
        assert refused and all(r.ok is None for r in refused)
        errors = [json.loads(r.err.payload.to_bytes()) for r in refused if r.err is not None]
        assert errors == [{"key": "monoslam/cam0/reset",
                           "error": "a reset query needs the exact key"}]
        done = [json.loads(r.ok.payload.to_bytes())
                for r in session.get("monoslam/cam0/reset", timeout=5.0) if r.ok]
        assert done == [{"camera": "cam0", "reset": True}]
    finally:
        for sub in subscribers:
            sub.undeclare()
        publisher.undeclare()
        session.close()
