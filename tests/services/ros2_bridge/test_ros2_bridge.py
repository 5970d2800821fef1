"""ROS 2 bridge: CDR with rosbags' own serializer, the zenoh-bridge-ros2dds key convention, the
command gate, and real Zenoh sessions where the test plays the ROS side (what
zenoh-bridge-ros2dds would put on Zenoh for a ROS driver and a velocity controller)."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from covgs_ros2_bridge import cdr
from covgs_ros2_bridge.gate import CommandGate, CommandRejected
from covgs_ros2_bridge.mapping import parse_image_topic, ros_topic_to_key
from covgs_ros2_bridge.robot_file import RobotFileError, load_robot_file
from covgs_shared.bus import SessionArgs, alive, open_session, query, wait_alive
from covgs_shared.conformance import CheckOptions, run_checks
from covgs_shared.messages import Image, JointCommand, JointState, RobotDescription
from covgs_shared.wire import decode_as
from rosbags.typesys import Stores, get_typestore

from tests.conftest import RouterHandle, covgs_cmd, wait_until

TS = get_typestore(Stores.ROS2_HUMBLE)  # the test's own, independent of the bridge's
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
RosJointState = TS.types["sensor_msgs/msg/JointState"]
RosImage = TS.types["sensor_msgs/msg/Image"]
F64Array = TS.types["std_msgs/msg/Float64MultiArray"]
Layout = TS.types["std_msgs/msg/MultiArrayLayout"]

JOINTS = ["a", "b", "c"]
COMMAND_JOINTS = ["c", "a", "b"]  # the velocity controller's order differs on purpose
ROS_JOINTS = ["gripper", "c", "b", "a"]  # and so does the driver's, with an extra joint
K_CV = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])
IW, IH = 32, 24


def header(stamp: float) -> object:
    sec = int(stamp)
    return Header(stamp=Time(sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id="base")


def ros_joint_state(stamp: float, pos: dict[str, float], vel: dict[str, float] | None) -> bytes:
    msg = RosJointState(
        header=header(stamp), name=list(ROS_JOINTS),
        position=np.array([pos[n] for n in ROS_JOINTS]),
        velocity=np.array([vel[n] for n in ROS_JOINTS]) if vel is not None else np.zeros(0),
        effort=np.zeros(0))
    return bytes(TS.serialize_cdr(msg, RosJointState.__msgtype__))


def ros_image(stamp: float, pixels: np.ndarray, encoding: str, pad: int = 0) -> bytes:
    h, w = pixels.shape[:2]
    row = pixels.reshape(h, -1)
    step = row.shape[1] + pad
    data = np.zeros((h, step), np.uint8)
    data[:, : row.shape[1]] = row
    msg = RosImage(header=header(stamp), height=h, width=w, encoding=encoding, is_bigendian=0,
                   step=step, data=data.reshape(-1))
    return bytes(TS.serialize_cdr(msg, RosImage.__msgtype__))


def write_robot_file(tmp_path: Path, ttl_max: float = 2.0) -> Path:
    fs = cv2.FileStorage(str(tmp_path / "front.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", IW)
    fs.write("image_height", IH)
    fs.write("camera_matrix", K_CV)
    fs.write("distortion_coefficients", np.array([[0.1, -0.05, 0.0, 0.0, 0.01]]))
    fs.release()
    robot = {
        "joints": [{"name": n, "lower": -2.0, "upper": 2.0, "max_velocity": 1.0} for n in JOINTS],
        "joint_state_rate_hz": 100, "command_ttl_max": ttl_max,
        "command_joints": COMMAND_JOINTS,
        "cameras": [{"name": "front", "calibration": "front.yaml", "rate_hz": 10}],
    }
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(robot))
    return path


# ---------------------------------------------------------------------------- key mapping


@pytest.mark.parametrize(("topic", "namespace", "key"), [
    ("/joint_states", "", "joint_states"),
    ("joint_states", "", "joint_states"),
    ("/camera/image_raw", "", "camera/image_raw"),
    ("/forward_velocity_controller/commands", "", "forward_velocity_controller/commands"),
    ("/joint_states", "bot1", "bot1/joint_states"),
    ("/joint_states", "/bot1", "bot1/joint_states"),
    ("/joint_states", "/bot1/", "bot1/joint_states"),
    ("/ur/joint_states", "/fleet/bot1", "fleet/bot1/ur/joint_states"),
])
def test_key_mapping_follows_zenoh_bridge_ros2dds(topic: str, namespace: str, key: str) -> None:
    assert ros_topic_to_key(topic, namespace) == key


@pytest.mark.parametrize("topic", ["/", "", "/a//b", "~/private", "/trailing/", "/has space",
                                   "/9starts_with_digit", "/a/*"])
def test_names_that_are_not_ros_names_are_refused(topic: str) -> None:
    with pytest.raises(ValueError):
        ros_topic_to_key(topic)


def test_image_topic_spec() -> None:
    assert parse_image_topic("/camera/image_raw:front") == ("/camera/image_raw", "front")
    with pytest.raises(ValueError):
        parse_image_topic("/camera/image_raw")


# ---------------------------------------------------------------------------- CDR


def test_joint_state_from_rosbags_cdr() -> None:
    pos = {"gripper": 0.01, "a": 0.1, "b": -0.2, "c": 0.3}
    vel = {"gripper": 0.0, "a": 1.0, "b": 2.0, "c": 3.0}
    msg = cdr.decode_joint_state(ros_joint_state(12.25, pos, vel))
    assert msg.names == ROS_JOINTS
    assert msg.stamp == pytest.approx(12.25)
    np.testing.assert_allclose(msg.positions, [pos[n] for n in ROS_JOINTS])
    np.testing.assert_allclose(msg.velocities, [vel[n] for n in ROS_JOINTS])
    assert cdr.decode_joint_state(ros_joint_state(1.0, pos, None)).velocities.size == 0
    with pytest.raises(cdr.CdrError):
        cdr.decode_joint_state(b"\x00\x01\x00\x00\xff")


@pytest.mark.parametrize(("encoding", "channels"), [("rgb8", 3), ("bgr8", 3), ("mono8", 1)])
def test_image_from_rosbags_cdr_drops_row_padding(encoding: str, channels: int) -> None:
    rng = np.random.default_rng(0)
    shape = (IH, IW, channels) if channels == 3 else (IH, IW)
    pixels = rng.integers(0, 256, shape, dtype=np.uint8)
    img = cdr.decode_image(ros_image(3.5, pixels, encoding, pad=4))
    assert (img.encoding, img.width, img.height) == (encoding, IW, IH)
    np.testing.assert_array_equal(img.data, pixels)
    assert img.stamp == pytest.approx(3.5)


def test_unsupported_image_encodings_are_refused() -> None:
    payload = ros_image(1.0, np.zeros((IH, IW * 2), np.uint8), "16UC1")
    with pytest.raises(cdr.CdrError, match="16UC1"):
        cdr.decode_image(payload)


def test_velocity_command_is_what_rosbags_serializes() -> None:
    values = np.array([0.5, -0.25, 0.0])
    payload = cdr.encode_float64_multi_array(values)
    back = TS.deserialize_cdr(payload, F64Array.__msgtype__)
    np.testing.assert_array_equal(back.data, values)
    assert back.layout.dim == [] and back.layout.data_offset == 0
    reference = F64Array(layout=Layout(dim=[], data_offset=0), data=values)
    assert payload == bytes(TS.serialize_cdr(reference, F64Array.__msgtype__))
    assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header


# ---------------------------------------------------------------------------- robot file


def test_robot_file_gives_the_describe_answer(tmp_path: Path) -> None:
    spec = load_robot_file(write_robot_file(tmp_path))
    d = spec.description("bot")
    assert d.robot == "bot" and d.joint_names == JOINTS and spec.command_joints == COMMAND_JOINTS
    np.testing.assert_allclose(d.max_velocity, [1.0, 1.0, 1.0])
    (cam,) = d.cameras
    assert (cam.name, cam.width, cam.height, cam.rate_hz) == ("front", IW, IH, 10)
    np.testing.assert_allclose(cam.K, K_CV + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    np.testing.assert_allclose(cam.dist, [0.1, -0.05, 0.0, 0.0, 0.01])


def test_robot_file_errors_are_named(tmp_path: Path) -> None:
    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump({"joints": [{"name": "a", "lower": 0, "upper": 1,
                                                "max_velocity": 1}],
                                    "joint_state_rate_hz": 10, "command_joints": ["zz"]}))
    with pytest.raises(RobotFileError, match="command_joints"):
        load_robot_file(path)


# ---------------------------------------------------------------------------- command gate


def gate(ttl_max: float = 1.0) -> CommandGate:
    return CommandGate(JOINTS, COMMAND_JOINTS, np.array([1.0, 1.0, 0.5]), -np.ones(3),
                       np.ones(3), ttl_max)


def cmd(v: list[float], ttl: float, stamp: float, names: list[str] | None = None,
        source: str = "") -> JointCommand:
    return JointCommand(velocities=np.array(v), ttl=ttl, stamp=stamp, names=names or [],
                        source=source)


def test_gate_forwards_in_controller_order_and_zeros_once_on_expiry() -> None:
    g = gate()
    out = g.command(cmd([0.1, 0.2, 2.0], ttl=0.3, stamp=100.0), now=100.0)
    assert out is not None
    np.testing.assert_allclose(out, [0.5, 0.1, 0.2])  # c capped to its 0.5 rad/s
    assert g.tick(100.29) is None
    np.testing.assert_array_equal(g.tick(100.3), [0.0, 0.0, 0.0])
    assert g.tick(100.4) is None and g.tick(200.0) is None  # once


def test_gate_ttl_is_capped_and_never_outlives_receipt() -> None:
    g = gate(ttl_max=0.5)
    g.command(cmd([0.1, 0, 0], ttl=10.0, stamp=100.0), now=100.0)
    assert g.tick(100.49) is None and g.tick(100.5) is not None
    g.command(cmd([0.1, 0, 0], ttl=0.2, stamp=500.0), now=100.0)  # stamped in the future
    assert g.tick(100.21) is not None
    with pytest.raises(CommandRejected, match="expired"):
        g.command(cmd([0.1, 0, 0], ttl=0.2, stamp=99.0), now=100.0)


def test_gate_stops_when_the_commanding_controller_goes() -> None:
    g = gate()
    g.command(cmd([0.1, 0, 0], ttl=1.0, stamp=1.0, source="c1"), now=1.0)
    assert g.controller_lost("other") is None
    np.testing.assert_array_equal(g.controller_lost("c1"), [0, 0, 0])
    assert g.tick(1.5) is None


def test_gate_ignores_a_lost_controllers_late_command_until_its_token_is_back() -> None:
    g = gate()
    g.command(cmd([0.1, 0, 0], ttl=1.0, stamp=1.0, source="c1"), now=1.0)
    g.controller_lost("c1")
    # sent before the controller died, delivered after its token's deletion
    with pytest.raises(CommandRejected, match="c1 is gone"):
        g.command(cmd([0.1, 0, 0], ttl=1.0, stamp=1.01, source="c1"), now=1.02)
    assert not g.active
    assert g.command(cmd([0.2, 0, 0], ttl=1.0, stamp=1.03, source="c2"), now=1.03) is not None
    g.controller_seen("c1")
    assert g.command(cmd([0.1, 0, 0], ttl=1.0, stamp=1.04, source="c1"), now=1.04) is not None


def test_gate_estop_latches() -> None:
    g = gate()
    g.command(cmd([0.1, 0, 0], ttl=1.0, stamp=1.0), now=1.0)
    np.testing.assert_array_equal(g.estop(True), [0, 0, 0])
    with pytest.raises(CommandRejected, match="e-stop"):
        g.command(cmd([0.1, 0, 0], ttl=1.0, stamp=1.1), now=1.1)
    assert g.estop(False) is None
    assert g.command(cmd([0.1, 0, 0], ttl=1.0, stamp=1.2), now=1.2) is not None


def test_gate_holds_joints_at_their_limits_and_rejects_bad_commands() -> None:
    g = gate()
    g.positions = np.array([1.0, 0.0, -1.0])
    out = g.command(cmd([0.3, 0.3, -0.3], ttl=1.0, stamp=1.0), now=1.0)
    np.testing.assert_allclose(out, [0.0, 0.0, 0.3])  # a at upper, c at lower: held
    g.positions = np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(g.tick(1.1), [0.0, 0.0, 0.0])  # b reached its limit meanwhile
    with pytest.raises(CommandRejected, match="unknown"):
        g.command(cmd([0.1], ttl=1.0, stamp=1.0, names=["nope"]), now=1.0)
    with pytest.raises(CommandRejected):
        g.command(cmd([0.1, 0.2], ttl=1.0, stamp=1.0), now=1.0)


# ---------------------------------------------------------------------------- real sessions


class FakeRosSide:
    """What zenoh-bridge-ros2dds puts on Zenoh for a ROS driver and a velocity controller.

    The controller, like ros2_controllers' forward_command_controller, applies the last array
    it got forever: only the bridge's zeros stop it.
    """

    def __init__(self, args: SessionArgs, ns: str, rate: float = 100.0) -> None:
        self.session = open_session(args)
        self.ns = ns
        self.q = dict.fromkeys(ROS_JOINTS, 0.0)
        self.v = dict.fromkeys(ROS_JOINTS, 0.0)
        self.commands: list[tuple[float, np.ndarray]] = []
        self.pixels = np.random.default_rng(1).integers(0, 256, (IH, IW, 3), dtype=np.uint8)
        self.last_js_stamp = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._rate = rate
        self._sub = self.session.declare_subscriber(
            f"{ns}/forward_velocity_controller/commands", self._on_command)
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _on_command(self, sample) -> None:  # type: ignore[no-untyped-def]
        msg = TS.deserialize_cdr(sample.payload.to_bytes(), F64Array.__msgtype__)
        data = np.asarray(msg.data, dtype=np.float64)
        with self._lock:
            self.commands.append((time.time(), data))
            for name, value in zip(COMMAND_JOINTS, data, strict=True):
                self.v[name] = float(value)

    def _loop(self) -> None:
        n = 0
        last = t_next = time.monotonic()
        # absolute deadlines: the rate holds even when an iteration is slow on a loaded box
        while not self._stop.wait(max(0.0, t_next - time.monotonic())):
            t_next += 1.0 / self._rate
            now = time.monotonic()
            with self._lock:
                for j in ROS_JOINTS:
                    self.q[j] += self.v[j] * (now - last)
                q, v = dict(self.q), dict(self.v)
            last = now
            stamp = time.time()
            self.session.put(f"{self.ns}/joint_states", ros_joint_state(stamp, q, v))
            self.last_js_stamp = stamp
            if n % 10 == 0:
                self.session.put(f"{self.ns}/camera/image_raw",
                                 ros_image(stamp, self.pixels, "bgr8", pad=8))
            n += 1

    def received(self) -> list[tuple[float, np.ndarray]]:
        with self._lock:
            return list(self.commands)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sub.undeclare()
        self.session.close()


def start_bridge(router: RouterHandle, robot_file: Path, robot: str) -> subprocess.Popen:
    return subprocess.Popen(
        covgs_cmd("ros2-bridge", "--robot-file", str(robot_file), "--ros-namespace", "/bot",
                  "--joint-states-topic", "/joint_states",
                  "--image-topic", "/camera/image_raw:front",
                  "--command-topic", "/forward_velocity_controller/commands",
                  "--instance", "rb1", *router.args(robot).to_argv()),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def stop_bridge(proc: subprocess.Popen) -> str:
    proc.terminate()
    try:
        out = proc.communicate(timeout=10)[0].decode()
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate()[0].decode()
    assert proc.returncode == 0, out
    return out


def test_round_trip_through_the_bridge(router: RouterHandle, tmp_path: Path) -> None:
    args = router.args("arm")
    keys = args.keys()
    ros = FakeRosSide(router.args(), ns="bot")
    session = open_session(args)
    states: list[JointState] = []
    images: list[Image] = []
    subs = [session.declare_subscriber(
                keys.joint_state,
                lambda s: states.append(decode_as(JointState, s.payload.to_bytes()))),
            session.declare_subscriber(
                keys.image("front"),
                lambda s: images.append(decode_as(Image, s.payload.to_bytes())))]
    proc = start_bridge(router, write_robot_file(tmp_path), "arm")
    try:
        assert wait_alive(session, keys, "ros2_bridge", timeout=20)
        wait_until(lambda: len(states) >= 5 and images, timeout=10, what="joint states, image")

        # ROS -> covgs: joint order of the robot file, extra joint dropped, header stamps kept
        js = states[-1]
        assert js.names == JOINTS
        assert abs(js.stamp - time.time()) < 1.0
        img = images[-1]
        assert (img.camera, img.encoding, img.width, img.height) == ("front", "bgr8", IW, IH)
        np.testing.assert_array_equal(img.data, ros.pixels)
        np.testing.assert_allclose(img.K, K_CV + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        # a raw ROS image carries its lens's distortion (nil on the bus means undistorted)
        assert img.dist is not None
        np.testing.assert_allclose(img.dist, [0.1, -0.05, 0.0, 0.0, 0.01])
        (d,) = query(session, keys.describe, RobotDescription)
        assert d.joint_names == JOINTS and d.cameras[0].name == "front"

        # covgs -> ROS: in the controller's joint order, then zeros once the ttl is over
        pub = session.declare_publisher(keys.cmd_joint_velocity)
        t_sent = time.time()
        pub.put(cmd([0.1, -0.2, 0.3], ttl=0.3, stamp=t_sent).encode())
        wait_until(lambda: len(ros.received()) >= 2, timeout=5, what="command and zeros")
        (t1, first), (t2, zeros) = ros.received()[:2]
        np.testing.assert_allclose(first, [0.3, 0.1, -0.2])
        np.testing.assert_array_equal(zeros, [0.0, 0.0, 0.0])
        assert 0.25 <= t2 - t_sent <= 0.3 + 0.25
        wait_until(lambda: abs(states[-1].velocities[0] - 0.0) < 1e-9, timeout=2,
                   what="arm at rest")

        # the controller disappears with a 2 s command still valid: zeros long before the ttl
        ctrl = open_session(args)
        token = ctrl.liveliness().declare_token(keys.alive("controller", "c1"))
        wait_until(lambda: ("controller", "c1") in alive(session, keys, "controller"),
                   timeout=5, what="controller token")
        ctrl.put(keys.cmd_joint_velocity,
                 cmd([0.0, 0.0, 0.2], ttl=2.0, stamp=time.time(), source="c1").encode())
        wait_until(lambda: len(ros.received()) >= 3, timeout=5, what="second command")
        assert token is not None
        t_gone = time.time()
        ctrl.close()
        wait_until(lambda: len(ros.received()) >= 4, timeout=5, what="zeros on controller loss")
        t4, zeros2 = ros.received()[3]
        np.testing.assert_array_equal(zeros2, [0.0, 0.0, 0.0])
        assert t4 - t_gone < 1.0

        # garbage on the command key: counted, not forwarded
        session.put(keys.cmd_joint_velocity, b"not msgpack")
        session.put(keys.cmd_joint_velocity,
                    cmd([0.1], ttl=1.0, stamp=time.time(), names=["nope"]).encode())
        pub.put(cmd([0.0, 0.1, 0.0], ttl=0.2, stamp=time.time()).encode())
        wait_until(lambda: len(ros.received()) >= 6, timeout=5, what="a valid command after")
        sent = [v for _, v in ros.received()]
        np.testing.assert_allclose(sent[4], [0.0, 0.0, 0.1])
        assert len(sent) == 6  # nothing for the two bad commands; one stop per stop
    finally:
        for s in subs:
            s.undeclare()
        out = stop_bridge(proc)
        ros.close()
    wait_until(lambda: not alive(session, keys, "ros2_bridge"), timeout=5, what="token gone")
    session.close()
    assert "ROS keys" in out and "bot/joint_states" in out


def test_ros2_bridge_passes_the_bridge_conformance_suite(router: RouterHandle,
                                                         tmp_path: Path) -> None:
    ros = FakeRosSide(router.args(), ns="bot")
    proc = start_bridge(router, write_robot_file(tmp_path), "arm")
    try:
        session = open_session(router.args())
        try:
            assert wait_alive(session, router.args().keys(), "ros2_bridge", timeout=20)
        finally:
            session.close()
        results = run_checks(router.args(), "arm", CheckOptions(service="ros2_bridge"))
    finally:
        stop_bridge(proc)
        ros.close()
    failed = [r for r in results if not r.passed]
    assert not failed, "\n".join(f"{r.name}: {r.detail}" for r in failed)
    names = {r.name for r in results}
    assert {"stop.ttl_expiry", "stop.controller_lost", "camera.front.image"} <= names
    # it watches controller tokens, and ignores a lost controller's late commands
    late = next(r for r in results if r.name == "stop.late_command")
    assert late.status == "PASS", late
    # the ROS controller only stops because the bridge sent zeros; there were some
    assert any(not np.any(v) for _, v in ros.received())
