"""``covgs ros2-bridge``: drive a ROS 2 robot from covgs, through zenoh-bridge-ros2dds."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

from covgs_shared.bus import SessionArgs, add_session_args
from covgs_shared.procs import StopSignal

from covgs_ros2_bridge.bridge import Ros2Bridge, Topics
from covgs_ros2_bridge.mapping import parse_image_topic
from covgs_ros2_bridge.robot_file import RobotFileError, load_robot_file


def main(argv: list[str], prog: str = "covgs ros2-bridge") -> int:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Map ROS 2 joint states, images and velocity commands, as "
                    "zenoh-bridge-ros2dds routes them on Zenoh (key = ROS name, CDR payload), "
                    "to and from covgs keys. No ROS 2 installation needed here.")
    p.add_argument("--robot-file", required=True,
                   help="YAML: joints with limits and speed limits, rates, cameras")
    p.add_argument("--joint-states-topic", default="/joint_states",
                   help="sensor_msgs/msg/JointState topic (default /joint_states)")
    p.add_argument("--image-topic", action="append", default=[], metavar="TOPIC:CAMERA",
                   help="sensor_msgs/msg/Image topic and its covgs camera name, e.g. "
                        "/camera/image_raw:front (repeatable)")
    p.add_argument("--command-topic", default="/forward_velocity_controller/commands",
                   help="std_msgs/msg/Float64MultiArray topic of a velocity controller")
    p.add_argument("--ros-namespace", default="",
                   help="the 'namespace' zenoh-bridge-ros2dds is configured with (default: none)")
    p.add_argument("--instance", default=None, help="liveliness instance id (default: random)")
    add_session_args(p)
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        spec = load_robot_file(ns.robot_file)
        images = dict(reversed(parse_image_topic(s)) for s in ns.image_topic)
        topics = Topics(joint_states=ns.joint_states_topic, command=ns.command_topic,
                        images=images, namespace=ns.ros_namespace)
        bridge = Ros2Bridge(SessionArgs.from_namespace(ns), spec, topics, instance=ns.instance)
    except (RobotFileError, ValueError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    logging.getLogger("covgs.ros2_bridge").info(
        "ROS keys: %s", ", ".join(f"{k}={v}" for k, v in bridge.ros_keys.items()))
    stop = threading.Event()
    StopSignal(stop.set)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        bridge.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
