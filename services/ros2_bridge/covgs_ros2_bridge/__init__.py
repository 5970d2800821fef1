"""The ROS 2 bridge: covgs keys <-> ROS 2 topics as zenoh-bridge-ros2dds routes them. See README.md."""
