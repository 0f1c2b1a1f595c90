"""Where a recording goes: an ``.rrd`` file, a spawned native viewer, and/or Rerun's web
viewer served on a local port (for a headless machine), plus reading recordings back.

The web viewer is two servers of the rerun-sdk: a gRPC server holding the log data
(``GrpcServerSink``, bound to ``bind`` and ``grpc_port``) and the viewer's static files
over HTTP (``serve_web_viewer`` on ``web_port``); the browser opens :attr:`Recording.url`.
Both live as long as this process.
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

from .logger import import_rerun

log = logging.getLogger(__name__)
APPLICATION_ID = "monoslam"


@dataclass(frozen=True)
class Outputs:
    """Sinks of one recording (any combination; none at all is an error).

    Attributes:
        save: an ``.rrd`` path to write.
        spawn: start the native viewer (``rerun`` on the PATH) and stream to it.
        web: serve the web viewer on ``bind:web_port`` with the data on ``grpc_port``.
    """

    save: str | None = None
    spawn: bool = False
    web: bool = False
    web_port: int = 9090
    grpc_port: int = 9876
    bind: str = "127.0.0.1"
    memory_limit: str = "1GiB"

    def validate(self) -> None:
        if not (self.save or self.spawn or self.web):
            raise ValueError("no Rerun output: give --save FILE.rrd, --web or the native viewer")
        for name, port in (("web port", self.web_port), ("gRPC port", self.grpc_port)):
            if not 0 <= port <= 65535:
                raise ValueError(f"{name} {port} is out of range [0, 65535]")
        if self.web and self.web_port != 0 and self.web_port == self.grpc_port:
            raise ValueError(f"web port and gRPC port are both {self.web_port}")
        if self.spawn and sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise RuntimeError("no display for the native Rerun viewer (DISPLAY unset): "
                               "use --web (and open the printed URL) or --save FILE.rrd")
        if self.save and not Path(self.save).parent.resolve().is_dir():
            raise ValueError(f"{self.save}: the folder does not exist")


@dataclass
class Recording:
    """An open ``rerun.RecordingStream`` with its sinks; :meth:`close` flushes them."""

    stream: Any
    url: str | None = None
    grpc_uri: str | None = None
    outputs: Outputs = field(default_factory=Outputs)

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()


def open_recording(outputs: Outputs, application_id: str = APPLICATION_ID,
                   recording_id: str | None = None) -> Recording:
    """A recording streaming to every requested output (see :class:`Outputs`)."""
    outputs.validate()
    rr = import_rerun()
    stream = rr.RecordingStream(application_id, recording_id=recording_id)
    sinks: list[Any] = []
    url = grpc_uri = None
    if outputs.save:
        sinks.append(rr.FileSink(str(outputs.save)))
    if outputs.web:
        server = rr.GrpcServerSink(bind_ip=outputs.bind, port=outputs.grpc_port,
                                   server_memory_limit=outputs.memory_limit)
        sinks.append(server)
        grpc_uri = server.uri
    if outputs.spawn:
        # Start the native viewer listening on a free port, then stream to it.
        port = _free_port()
        rr.spawn(port=port, connect=False, memory_limit="75%")
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
    stream.set_sinks(*sinks)
    if outputs.web:
        assert grpc_uri is not None
        rr.serve_web_viewer(web_port=outputs.web_port, open_browser=False, connect_to=grpc_uri)
        url = f"http://{outputs.bind}:{outputs.web_port}/?url={quote(grpc_uri, safe='')}"
        log.info("Rerun web viewer: %s", url)
    return Recording(stream, url, grpc_uri, outputs)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def read_recording(path: str | Path) -> Any:
    """The first recording of an ``.rrd`` file as a ``rerun.chunk`` store (its
    ``stream()`` iterates chunks with ``entity_path``, ``num_rows``, ``is_static``)."""
    import_rerun()
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such recording")
    return RrdReader(str(path)).store()


def rows_by_entity(path: str | Path) -> dict[str, int]:
    """Non-static rows per entity path of a recording (what a test or a user checks)."""
    counts: dict[str, int] = {}
    for chunk in read_recording(path).stream():
        if not chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def cameras_in(path: str | Path) -> list[str]:
    """Camera names of a monoslam recording (entities ``/world/<cam>/camera``)."""
    names = set()
    for chunk in read_recording(path).stream():
        parts = chunk.entity_path.strip("/").split("/")
        if len(parts) >= 2 and parts[0] in ("world", "plots"):
            names.add(parts[1])
    return sorted(names)


def replay(path: str | Path, recording: Recording) -> None:
    """Send a saved recording's chunks (and the default layout) into ``recording``."""
    from .logger import blueprint

    recording.stream.send_blueprint(blueprint(cameras_in(path)), make_active=True,
                                    make_default=True)
    recording.stream.send_chunks(read_recording(path).stream())
