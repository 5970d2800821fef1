"""CDR (de)serialisation of the ROS 2 messages the bridge maps, with ``rosbags``' typestore.

Only ``rosbags.typesys`` does the encoding: message classes from the ROS 2 Humble store, and
``serialize_cdr`` / ``deserialize_cdr`` (little-endian, with the 4-byte encapsulation header
that DDS, and so zenoh-bridge-ros2dds, carries).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)

JOINT_STATE = "sensor_msgs/msg/JointState"
IMAGE = "sensor_msgs/msg/Image"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"

#: ROS image encodings taken as is; cv_bridge's names for the same layouts map onto them.
IMAGE_ENCODINGS = {"rgb8": ("rgb8", 3), "bgr8": ("bgr8", 3), "mono8": ("mono8", 1),
                   "8UC3": ("bgr8", 3), "8UC1": ("mono8", 1)}


class CdrError(ValueError):
    pass


@dataclass
class RosJointState:
    stamp: float  # header stamp in seconds; 0.0 when the driver left it unset
    names: list[str]
    positions: np.ndarray
    velocities: np.ndarray  # may be empty: velocity is optional in sensor_msgs/JointState


@dataclass
class RosImage:
    stamp: float
    width: int
    height: int
    encoding: str  # covgs encoding: rgb8 | bgr8 | mono8
    data: np.ndarray  # HxWx3 or HxW, padding of ``step`` removed


def _deserialize(payload: bytes | memoryview, typename: str) -> Any:
    try:
        return TYPESTORE.deserialize_cdr(payload, typename)
    except Exception as e:  # rosbags raises struct, index and its own errors on bad bytes
        raise CdrError(f"not a CDR {typename}: {type(e).__name__}: {e}") from e


def _stamp(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def decode_joint_state(payload: bytes | memoryview) -> RosJointState:
    msg = _deserialize(payload, JOINT_STATE)
    pos = np.asarray(msg.position, dtype=np.float64)
    vel = np.asarray(msg.velocity, dtype=np.float64)
    names = list(msg.name)
    if pos.shape != (len(names),):
        raise CdrError(f"{len(names)} names but {pos.shape[0]} positions")
    if vel.size and vel.shape != (len(names),):
        raise CdrError(f"{len(names)} names but {vel.shape[0]} velocities")
    return RosJointState(stamp=_stamp(msg.header), names=names, positions=pos, velocities=vel)


def decode_image(payload: bytes | memoryview) -> RosImage:
    msg = _deserialize(payload, IMAGE)
    if msg.encoding not in IMAGE_ENCODINGS:
        raise CdrError(f"image encoding {msg.encoding!r} is not one of {sorted(IMAGE_ENCODINGS)}")
    encoding, channels = IMAGE_ENCODINGS[msg.encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.asarray(msg.data, dtype=np.uint8)
    if step < w * channels or raw.size < h * step:
        raise CdrError(f"{raw.size} bytes for {h} rows of step {step} ({w}x{channels})")
    rows = raw[: h * step].reshape(h, step)[:, : w * channels]
    data = rows.reshape(h, w) if channels == 1 else rows.reshape(h, w, channels)
    return RosImage(stamp=_stamp(msg.header), width=w, height=h, encoding=encoding,
                    data=np.ascontiguousarray(data))


def encode_float64_multi_array(values: np.ndarray) -> bytes:
    """A ``std_msgs/msg/Float64MultiArray`` with no layout, as velocity controllers take."""
    cls = TYPESTORE.types[FLOAT64_MULTI_ARRAY]
    layout = TYPESTORE.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    msg = cls(layout=layout, data=np.asarray(values, dtype=np.float64).reshape(-1))
    return bytes(TYPESTORE.serialize_cdr(msg, FLOAT64_MULTI_ARRAY))
