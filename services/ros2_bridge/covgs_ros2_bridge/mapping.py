"""ROS 2 names -> Zenoh keys, the way ``zenoh-bridge-ros2dds`` routes them.

The bridge publishes a ROS topic on the Zenoh key that is the topic's fully qualified name
without its leading ``/`` (``/joint_states`` -> ``joint_states``), prefixed by the bridge's own
``namespace`` setting when it has one (``namespace: "/bot1"`` -> ``bot1/joint_states``; this
applies to absolute names too). Payloads are the DDS serialized data: CDR with its 4-byte
encapsulation header. Only topics are mapped here (no services or actions).
"""

from __future__ import annotations

import re

# ROS 2 name rules (REP / design article "Topic and Service name mapping"): tokens of
# alphanumerics and underscores, not starting with a digit, separated by single slashes.
_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _tokens(name: str, what: str) -> list[str]:
    stripped = name.strip("/") if what == "namespace" else name.lstrip("/")
    if not stripped:
        return []
    parts = stripped.split("/")
    for part in parts:
        if not _TOKEN.match(part):
            raise ValueError(f"ROS {what} {name!r}: {part!r} is not a valid name token "
                             "(letters, digits, underscores; no '~', '{}', '//' or trailing '/')")
    return parts


def ros_topic_to_key(topic: str, namespace: str = "") -> str:
    """The Zenoh key of a ROS topic as routed by zenoh-bridge-ros2dds with ``namespace``.

    ``topic`` is a fully qualified name (``/joint_states``); a relative one is taken as relative
    to ``/``, which is what it resolves to for a node in the root namespace.
    """
    parts = _tokens(namespace, "namespace") + _tokens(topic, "topic")
    if not _tokens(topic, "topic"):
        raise ValueError(f"ROS topic {topic!r} is empty")
    return "/".join(parts)


def parse_image_topic(spec: str) -> tuple[str, str]:
    """``/camera/image_raw:cam`` -> (ROS topic, covgs camera name)."""
    topic, sep, camera = spec.rpartition(":")
    if not sep or not topic or not camera:
        raise ValueError(f"image topic {spec!r} must look like /ros/topic:camera_name")
    return topic, camera
