"""The ROS 2 bridge service: ROS topics (via zenoh-bridge-ros2dds) <-> covgs keys."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh
from covgs_camera_bridge.calibration import opencv_to_covgs_K
from covgs_shared.bus import Node, SessionArgs
from covgs_shared.messages import EmergencyStop, Image, JointCommand, JointState

from covgs_ros2_bridge import cdr
from covgs_ros2_bridge.gate import CommandGate, CommandRejected
from covgs_ros2_bridge.mapping import ros_topic_to_key
from covgs_ros2_bridge.robot_file import RobotSpec

log = logging.getLogger("covgs.ros2_bridge")


@dataclass
class Topics:
    joint_states: str = "/joint_states"
    command: str = "/forward_velocity_controller/commands"
    images: dict[str, str] = field(default_factory=dict)  # covgs camera -> ROS topic
    namespace: str = ""  # zenoh-bridge-ros2dds' ``namespace`` setting


class Ros2Bridge:
    #: how often expiry is checked; bounds how late the zeros can be
    WATCHDOG_PERIOD = 0.01

    def __init__(self, args: SessionArgs, spec: RobotSpec, topics: Topics,
                 instance: str | None = None) -> None:
        for cam in topics.images:
            if cam not in spec.cameras:
                raise ValueError(f"camera {cam!r} has an image topic but no entry (with its "
                                 "calibration) in the robot file")
        self.spec = spec
        self.topics = topics
        self.node = Node("ros2_bridge", args, instance=instance)
        self.keys = self.node.keys
        self.counters = self.node.counters
        self.ros_keys = {
            "joint_states": ros_topic_to_key(topics.joint_states, topics.namespace),
            "command": ros_topic_to_key(topics.command, topics.namespace),
            **{f"image:{cam}": ros_topic_to_key(t, topics.namespace)
               for cam, t in topics.images.items()},
        }
        self.description = spec.description(self.keys.robot)
        self.gate = CommandGate(spec.joint_names, spec.command_joints, spec.max_velocity,
                                spec.lower, spec.upper, spec.command_ttl_max)
        self._cmd_lock = threading.Lock()
        self._stop = threading.Event()
        self._prev: tuple[float, np.ndarray] | None = None
        self._index_cache: dict[tuple[str, ...], np.ndarray | None] = {}
        self._K_cache: dict[tuple[str, int, int], np.ndarray] = {}
        s = self.node.session
        self._js_pub = self.node.publisher(self.keys.joint_state, JointState)
        self._img_pubs = {cam: self.node.publisher(self.keys.image(cam), Image)
                          for cam in topics.images}
        # zeros must arrive: block rather than drop under congestion
        self._ros_cmd_pub = s.declare_publisher(
            self.ros_keys["command"], congestion_control=zenoh.CongestionControl.BLOCK)
        self._zsubs = [s.declare_subscriber(self.ros_keys["joint_states"], self._on_ros_js)]
        for cam in topics.images:
            self._zsubs.append(s.declare_subscriber(
                self.ros_keys[f"image:{cam}"], lambda sample, cam=cam: self._on_ros_image(cam, sample)))
        self.node.subscribe(self.keys.cmd_joint_velocity, JointCommand, self._on_command)
        self.node.subscribe(self.keys.estop, EmergencyStop, self._on_estop)
        self.node.queryable(self.keys.describe, self._on_describe)
        self._zsubs.append(s.liveliness().declare_subscriber(
            self.keys.alive_all("controller"), self._on_controller_token))
        self._watchdog = threading.Thread(target=self._watchdog_loop, daemon=True,
                                          name="ttl-watchdog")
        self._watchdog.start()
        self.node.detail = f"waiting for ROS joint states on {self.ros_keys['joint_states']}"

    # ------------------------------------------------------------------ ROS -> covgs

    def _joint_index(self, names: list[str]) -> np.ndarray | None:
        key = tuple(names)
        if key not in self._index_cache:
            pos = {n: i for i, n in enumerate(names)}
            missing = [n for n in self.spec.joint_names if n not in pos]
            if missing:
                log.warning("ROS joint states lack joints %s; dropping them", missing)
            self._index_cache[key] = None if missing else np.array(
                [pos[n] for n in self.spec.joint_names])
        return self._index_cache[key]

    def _on_ros_js(self, sample: zenoh.Sample) -> None:
        now = time.time()
        try:
            msg = cdr.decode_joint_state(sample.payload.to_bytes())
        except cdr.CdrError as e:
            self.counters.inc("ros.malformed")
            log.debug("%s", e)
            return
        idx = self._joint_index(msg.names)
        if idx is None:
            self.counters.inc("ros.joint_state.incomplete")
            return
        stamp = msg.stamp or now
        q = msg.positions[idx]
        if msg.velocities.size:
            v = msg.velocities[idx]
        else:
            # velocity is optional in sensor_msgs/JointState; covgs needs it, so differentiate
            v = np.zeros_like(q)
            if self._prev is not None and stamp > self._prev[0]:
                v = (q - self._prev[1]) / (stamp - self._prev[0])
        self._prev = (stamp, q)
        self.gate.positions = q
        self._js_pub.put(JointState(names=list(self.spec.joint_names), positions=q,
                                    velocities=v, stamp=stamp))
        self.counters.inc("ros.joint_state")
        if self.node.state != "ready":
            self.node.ready(f"{self.ros_keys['joint_states']} -> {self.keys.joint_state}")

    def _camera_K(self, cam: str, width: int, height: int) -> np.ndarray:
        key = (cam, width, height)
        if key not in self._K_cache:
            calib = self.spec.cameras[cam].calibration.for_size(width, height)
            self._K_cache[key] = opencv_to_covgs_K(calib.K)
        return self._K_cache[key]

    def _on_ros_image(self, cam: str, sample: zenoh.Sample) -> None:
        now = time.time()
        try:
            img = cdr.decode_image(sample.payload.to_bytes())
            K = self._camera_K(cam, img.width, img.height)
        except ValueError as e:  # CdrError, or a size the calibration cannot be scaled to
            self.counters.inc("ros.malformed")
            log.debug("%s", e)
            return
        spec = self.spec.cameras[cam]
        # ROS images are raw: their distortion travels with them
        self._img_pubs[cam].put(Image(camera=cam, width=img.width, height=img.height,
                                      encoding=img.encoding, data=img.data, K=K,
                                      stamp=img.stamp or now, dist=spec.calibration.image_dist(),
                                      T_world_cam=spec.T_world_cam))
        self.counters.inc(f"ros.image.{cam}")

    def _on_describe(self, query: zenoh.Query) -> None:
        query.reply(self.keys.describe, self.description.encode())

    # ------------------------------------------------------------------ covgs -> ROS

    def _send(self, velocities: np.ndarray | None, why: str) -> None:
        if velocities is None:
            return
        self._ros_cmd_pub.put(cdr.encode_float64_multi_array(velocities))
        self.counters.inc(f"cmd.{why}")

    def _on_command(self, cmd: JointCommand, key: str) -> None:
        with self._cmd_lock:
            try:
                self._send(self.gate.command(cmd, time.time()), "forwarded")
            except CommandRejected as e:
                self.counters.inc("cmd.rejected")
                log.debug("command rejected: %s", e)

    def _on_controller_token(self, sample: zenoh.Sample) -> None:
        _, instance = self.keys.parse_alive(str(sample.key_expr))
        if sample.kind != zenoh.SampleKind.DELETE:
            self.gate.controller_seen(instance)
            return
        with self._cmd_lock:
            self._send(self.gate.controller_lost(instance), "stop.controller_lost")

    def _on_estop(self, msg: EmergencyStop, key: str) -> None:
        with self._cmd_lock:
            self._send(self.gate.estop(msg.engaged), "stop.estop")
        log.warning("e-stop %s: %s", "engaged" if msg.engaged else "cleared", msg.reason)

    def _watchdog_loop(self) -> None:
        while not self._stop.wait(self.WATCHDOG_PERIOD):
            with self._cmd_lock:
                try:
                    self._send(self.gate.tick(time.time()), "stop.expired")
                except zenoh.ZError:
                    if not self._stop.is_set():
                        log.exception("cannot send the stop command")

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        self._stop.set()
        self._watchdog.join(timeout=1.0)
        with self._cmd_lock:
            self._send(self.gate.shutdown(), "stop.shutdown")
        for s in self._zsubs:
            s.undeclare()
        self._ros_cmd_pub.undeclare()
        self.node.close()
