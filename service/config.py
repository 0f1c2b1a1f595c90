"""Configuration of the live service (the ``service:`` section). Imports no zenoh.

    service:
      key_prefix: monoslam            # keys are <key_prefix>/<camera>/<topic>
      cameras:                        # empty: serve every camera seen on <prefix>/*/image
        - {name: cam0, calibration: calib/cam0.yaml}   # calibration "" -> ask the publisher
      map_dir: maps                   # keyframe maps <map_dir>/<camera>.npz, loaded at start
      map_save_period_s: 0.5          # saved this soon after each change, and at the stop
      ros2_inputs:
        - {topic: /camera/image_raw, camera: cam0}
      zenoh: {mode: peer, listen: [tcp/127.0.0.1:7447], connect: [], multicast_scouting: false}

Every value is validated on load (``monoslam.filters.configuration``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from monoslam.filters.configuration import ConfigError, setting


@dataclass(frozen=True)
class CameraEntry:
    """One camera the service serves: its name (the ``<camera>`` in every key) and an
    optional calibration file (monoslam ``camera.yaml`` or OpenCV YAML); empty means the
    calibration is queried from the publisher on ``<prefix>/<camera>/calibration``."""

    name: str = setting("cam0", doc="camera name, one key chunk")
    calibration: str = setting("", doc="calibration file path, or empty")
    map_file: str = setting(
        "", doc="keyframe map file of this camera (loaded at start, saved periodically and "
                "on stop); empty: <service.map_dir>/<name>.npz, or none without map_dir")

    def validate(self) -> None:
        check_key_chunk(self.name, "name")


@dataclass(frozen=True)
class Ros2Input:
    """A ROS 2 image topic (``sensor_msgs/msg/Image`` or ``CompressedImage`` on rmw_zenoh)
    fed into the front end of camera ``camera``."""

    topic: str = setting("/camera/image_raw", doc="ROS 2 topic name")
    camera: str = setting("cam0", doc="camera name it feeds")

    def validate(self) -> None:
        check_key_chunk(self.camera, "camera")
        if not self.topic.strip("/"):
            raise ConfigError(f"topic: {self.topic!r} is empty")


@dataclass(frozen=True)
class ZenohSettings:
    """How the zenoh session connects (mirrors zenoh's own flags)."""

    mode: str = setting("peer", choices=("peer", "client", "router"), doc="zenoh mode")
    connect: tuple[str, ...] = setting((), doc="endpoints to connect to, e.g. tcp/host:7447")
    listen: tuple[str, ...] = setting((), doc="endpoints to listen on")
    multicast_scouting: bool = setting(True, doc="multicast discovery of peers")
    config_file: str = setting("", doc="a zenoh JSON5 config file applied first")
    tx_queue_batches: int = setting(
        0, low=0, high=256,
        doc="zenoh's transmission queue of the data priority, batches (transport/link/tx/"
            "queue/size/data, over the config file; 0: zenoh's own, 2): an express message "
            "(a pose) takes one, and one put with congestion control DROP finding it full "
            "is dropped after 1 ms (wait_before_drop)")


def check_key_chunk(name: str, what: str) -> None:
    """A camera name must be one non-empty zenoh key chunk without wildcards."""
    bad = set("/*$?#") & set(name)
    if not name or bad or name.strip() != name:
        raise ConfigError(
            f"{what}: {name!r} is not a valid camera name (non-empty, no '/', '*', '$', "
            "'?', '#', no surrounding spaces)"
        )


@dataclass(frozen=True)
class ServiceConfig:
    """Service parameters. Units in the names."""

    max_payload_bytes: int = setting(
        64 * 1024 * 1024, low=1024, doc="largest accepted image sample, bytes"
    )
    max_image_pixels: int = setting(
        4096 * 4096, low=1, doc="largest accepted width*height (the declared size)"
    )
    key_prefix: str = setting("monoslam", doc="first chunk(s) of every key")
    cameras: tuple[CameraEntry, ...] = setting((), doc="served cameras; empty: any camera")
    max_cameras: int = setting(8, low=1, high=64, doc="front ends created at most")
    camera_idle_s: float = setting(
        30.0, low=0.0, high=86400.0,
        doc="a camera not in `cameras` that sent no frame for this long is released (its "
            "slot freed, logged), s (0: never)")
    ros2_inputs: tuple[Ros2Input, ...] = setting((), doc="ROS 2 image topics to accept")
    ros2_domain: int = setting(0, low=0, high=232, doc="ROS_DOMAIN_ID of rmw_zenoh keys")
    ros2_distro: str = setting(
        "jazzy", choices=("jazzy", "humble"),
        doc="the ROS 2 distribution of the rmw_zenoh peers: its type hashes in keys and "
            "graph tokens (jazzy: RIHS01_<sha256>, humble: TypeHashNotSupported)")
    publish_ros2_pose: bool = setting(
        False, doc="also publish geometry_msgs/PoseStamped CDR on an rmw_zenoh key"
    )
    map_rate_hz: float = setting(2.0, low=0.0, high=100.0, doc="map messages at most, Hz")
    status_period_s: float = setting(1.0, low=0.05, high=60.0, doc="status period, s")
    annotated_rate_hz: float = setting(
        0.0, low=0.0, high=60.0, doc="annotated JPEG rate, Hz (0: off)"
    )
    latency_window: int = setting(1000, low=10, high=100000, doc="frames in latency stats")
    publisher_timeout_s: float = setting(
        2.0, low=0.1, high=3600.0, doc="silence after which a stream counts as restarted"
    )
    restart_backjump_s: float = setting(
        1.0, low=0.0, high=3600.0,
        doc="a timestamp this far back is off the stream's timeline (smaller: out of order)",
    )
    max_timestamp_jump_s: float = setting(
        5.0, low=0.01, high=86400.0,
        doc="a timestamp this much later than the last frame's is off the stream's timeline",
    )
    restart_confirm_frames: int = setting(
        3, low=1, high=1000,
        doc="consecutive frames on a new timeline that restart the stream (before that "
            "they are bad input, timestamp_jump: one stray frame cannot reset the filter)",
    )
    trajectory_max_poses: int = setting(
        36_000, low=10, high=10_000_000,
        doc="poses kept per camera for the trajectory query (the newest; 64 bytes each)",
    )
    frontend_queue_frames: int = setting(
        1, low=1, high=64,
        doc="decoded frames waiting for each front end at most (1: the newest frame wins; "
            "N: a backlog of N in order, the oldest dropped when full)",
    )
    startup_backlog_frames: int = setting(
        30, low=0, high=600,
        doc="at a camera's start (and after a reset) keep up to this many frames in order "
            "until its front end has caught up once, then the newest frame wins (0: off)",
    )
    startup_backlog_s: float = setting(
        2.0, low=0.0, high=60.0,
        doc="the start-up backlog ends this long after its first frame was taken, at the latest, s",
    )
    sink_queue_frames: int = setting(
        8, low=1, high=1024, doc="bounded queue of each estimate sink (map, backend)"
    )
    log_every_s: float = setting(5.0, low=0.0, high=3600.0, doc="repeat a bad-input log")
    frontend_seed: int = setting(0, low=0, doc="seed of each camera's front end")
    workers: str = setting(
        "process", choices=("process", "thread"),
        doc="where each camera's front end runs: its own worker process, or a thread",
    )
    spare_workers: int = setting(
        1, low=0, high=8, doc="worker processes started in advance (fast take-over)"
    )
    worker_warmup_frames: int = setting(
        8, low=0, high=300,
        doc="frames of a throw-away EKF front end each worker process runs before it is "
            "ready (its one-time costs paid before a camera arrives; 0: none)",
    )
    standby_refresh_s: float = setting(
        4.0, low=0.5, high=3600.0,
        doc="a spare worker's standby of a camera another instance serves (its front end "
            "and map built in advance for a take-over) loads the camera's map file again "
            "this often while the file changes, s (each load costs ~0.2 s of CPU)")
    claim_settle_s: float = setting(
        0.25, low=0.0, high=10.0,
        doc="wait after claiming a camera before serving it, while other instances exist",
    )
    ros2_graph: bool = setting(
        True, doc="declare rmw_zenoh liveliness tokens (ros2 node/topic list see the node)"
    )
    ros2_node_name: str = setting("monoslam", doc="ROS 2 node name of the service")
    map_dir: str = setting(
        "", doc="directory of the cameras' keyframe maps (<camera>.npz; shared by the "
                "instances of a fleet so that a taken-over camera relocalises in its map); "
                "empty: no map files (the map lives only while the camera is served)")
    map_save_period_s: float = setting(
        0.5, low=0.0, high=86400.0,
        doc="save each camera's keyframe map at most this long after it changed (a "
            "keyframe added, a loop closed), s, so that an instance taking the camera over "
            "finds it (0: only when the camera stops)")
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)

    def map_file(self, camera: str) -> str:
        """The keyframe map file of ``camera`` ("" for none): its entry's ``map_file``,
        else ``<map_dir>/<camera>.npz`` when ``map_dir`` is set."""
        for entry in self.cameras:
            if entry.name == camera and entry.map_file:
                return entry.map_file
        return str(Path(self.map_dir) / f"{camera}.npz") if self.map_dir else ""

    def validate(self) -> None:
        for chunk in self.key_prefix.split("/"):
            check_key_chunk(chunk, "key_prefix")
        names = [c.name for c in self.cameras]
        if len(names) != len(set(names)):
            raise ConfigError("cameras: a camera name appears twice")
