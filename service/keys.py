"""Zenoh key expressions of the service, in one place.

monoslam keys are ``<prefix>/<camera>/<topic>`` (prefix ``monoslam`` by default):

========================  ==========  ==================================================
key                       kind        content
========================  ==========  ==================================================
``.../image``             put         camera frames (header attachment + pixels/JPEG)
``.../calibration``       queryable   the publisher's camera model (JSON)
``.../pose``              put         one JSON pose per processed frame
``.../pose_optimised``    put         its optimised pose (keyframe map on): source, age
``.../map``               put, query  the map (JSON), at a bounded rate
``.../status``            put         JSON status once a period
``.../annotated``         put         JPEG of the annotated frame (rate-limited, optional)
``.../trajectory``        queryable   TUM text of the run so far
``.../config``            queryable   effective configuration (YAML text)
``.../reset``             put, query  resets that camera's filter
========================  ==========  ==================================================

ROS 2 (rmw_zenoh) data keys are ``<domain>/<topic without leading '/'>/<type>/<hash>``.
"""

from __future__ import annotations

TOPICS = ("image", "calibration", "pose", "pose_optimised", "map", "status", "annotated",
          "trajectory", "config", "reset", "backend/trajectory")

ROS2_IMAGE_TYPE = "sensor_msgs::msg::dds_::Image_"
ROS2_COMPRESSED_TYPE = "sensor_msgs::msg::dds_::CompressedImage_"
ROS2_POSE_TYPE = "geometry_msgs::msg::dds_::PoseStamped_"


def camera_key(prefix: str, camera: str, topic: str) -> str:
    """``<prefix>/<camera>/<topic>``; ``camera`` may be ``*`` for a subscription."""
    if topic not in TOPICS:
        raise ValueError(f"unknown topic {topic!r}; known {list(TOPICS)}")
    return f"{prefix}/{camera}/{topic}"


def camera_from_key(prefix: str, key: str, topic: str) -> str | None:
    """The camera name of a concrete key ``<prefix>/<camera>/<topic>``, or None."""
    head = f"{prefix}/"
    tail = f"/{topic}"
    if not (key.startswith(head) and key.endswith(tail)):
        return None
    name = key[len(head): len(key) - len(tail)]
    if not name or "/" in name or "*" in name or "$" in name:  # a wildcard is no camera
        return None
    return name


def ros2_key(domain: int, topic: str, type_name: str, type_hash: str) -> str:
    """An rmw_zenoh data key: ``0/camera/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_..``
    (``type_hash`` may be ``*`` to subscribe to every hash)."""
    chunks = topic.strip("/")
    if not chunks:
        raise ValueError(f"empty ROS 2 topic {topic!r}")
    return f"{domain}/{chunks}/{type_name}/{type_hash}"
