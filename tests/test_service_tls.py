"""TLS endpoints pass through the service's configuration to zenoh unchanged: a
``service.zenoh`` section with a ``tls/`` listen endpoint and a zenoh JSON5 file holding
the certificates (``transport/link/tls``) gives a session that a client trusting the CA
reaches and one without the CA does not. Certificates are made here with openssl
(a throw-away CA and a server certificate for localhost / 127.0.0.1); loopback only."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
from monoslam.service.config import ZenohSettings
from monoslam.service.session import (
    add_session_arguments,
    free_loopback_port,
    link_summary,
    open_session,
    settings_from_args,
    zenoh_config,
)
from monoslam.tools.config import load_config

pytestmark = [pytest.mark.timeout(60),
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")]


def _certificates(d: Path) -> None:
    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=30)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj",
        "/CN=monoslam test CA", "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign")
    run("req", *ec, "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                               "basicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "ext.cnf")


def _delivered(server: ZenohSettings, client: ZenohSettings,
               wait_s: float) -> tuple[str, list[bytes]]:
    got: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample: object) -> None:
        got.append(sample.payload.to_bytes())  # type: ignore[attr-defined]
        arrived.set()

    with open_session(server) as service:
        sub = service.declare_subscriber("monoslam/cam0/image", on_sample)
        with open_session(client) as camera:
            deadline = time.monotonic() + wait_s
            while (not list(camera.info.peers_zid()) and time.monotonic() < deadline):
                time.sleep(0.05)
            link = link_summary(camera)
            camera.put("monoslam/cam0/image", b"frame")
            arrived.wait(min(wait_s, 2.0))
        sub.undeclare()
    return link, got


def test_tls_endpoint_and_certificates_pass_through_the_service_config(
        tmp_path: Path) -> None:
    _certificates(tmp_path)
    endpoint = f"tls/localhost:{free_loopback_port()}"
    server_json5 = tmp_path / "service_tls.json5"
    server_json5.write_text(json.dumps({"transport": {"link": {"tls": {
        "listen_private_key": str(tmp_path / "server.key"),
        "listen_certificate": str(tmp_path / "server.pem")}}}}))
    service_yaml = tmp_path / "monoslam.yaml"
    service_yaml.write_text(f"service:\n  zenoh:\n    listen: [{endpoint}]\n"
                            f"    multicast_scouting: false\n    config_file: {server_json5}\n")
    # what `monoslam serve --config monoslam.yaml` does with no session flags
    parser = argparse.ArgumentParser()
    add_session_arguments(parser)
    server = settings_from_args(parser.parse_args([]), load_config(service_yaml).service.zenoh)
    conf = zenoh_config(server)
    assert json.loads(conf.get_json("listen/endpoints")) == [endpoint]
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["listen_certificate"] == str(tmp_path / "server.pem")

    trusting = tmp_path / "client_tls.json5"
    trusting.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(tmp_path / "ca.pem")}}}}))
    client = settings_from_args(parser.parse_args(
        ["-e", endpoint, "--no-multicast", "--zenoh-config", str(trusting)]))
    link, got = _delivered(server, client, 5.0)
    assert got == [b"frame"], link
    assert link.startswith("connected to 1 zenoh peer")

    # without the CA (zenoh then trusts the public web roots only) the handshake fails
    untrusting = settings_from_args(parser.parse_args(["-e", endpoint, "--no-multicast"]))
    link, got = _delivered(server, untrusting, 1.0)
    assert got == [] and link.startswith("no zenoh peer"), link
