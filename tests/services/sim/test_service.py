"""The sim service as a real process on a real zenoh router: lockstep determinism, command
clamping and time-to-live, e-stop, describe/reset queryables, malformed payloads."""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
from covgs_shared.bus import Counters, TypedPublisher, open_session, wait_alive
from covgs_shared.messages import (
    EmergencyStop,
    Image,
    JointCommand,
    JointState,
    RobotDescription,
    Status,
    Truth,
)
from covgs_shared.wire import decode_as
from covgs_sim.service import active_seconds

from ...conftest import RouterHandle, covgs_cmd, wait_until

pytestmark = pytest.mark.slow


class Bus:
    """A client of the router that records what the sim publishes."""

    def __init__(self, router: RouterHandle) -> None:
        self.session = open_session(router.args())
        self.keys = router.args().keys()
        self.lock = threading.Lock()
        self.joints: list[JointState] = []
        self.truths: list[Truth] = []
        self.images: dict[int, dict[str, Image]] = {}
        self.status: dict[str, float] = {}
        c = Counters()
        self.cmd = TypedPublisher(self.session, self.keys.cmd_joint_velocity, JointCommand, c)
        self.estop = TypedPublisher(self.session, self.keys.estop, EmergencyStop, c)
        self.raw_cmd = self.session.declare_publisher(self.keys.cmd_joint_velocity)
        self._subs = [
            self.session.declare_subscriber(self.keys.joint_state, self._cb(JointState, self.joints)),
            self.session.declare_subscriber(self.keys.sim_truth, self._cb(Truth, self.truths)),
            self.session.declare_subscriber(self.keys.images(), self._on_image),
            self.session.declare_subscriber(self.keys.status_all(), self._on_status),
        ]

    def _cb(self, cls: Any, out: list[Any]) -> Any:
        def f(sample: Any) -> None:
            msg = decode_as(cls, sample.payload.to_bytes())
            with self.lock:
                out.append(msg)
        return f

    def _on_image(self, sample: Any) -> None:
        img = decode_as(Image, sample.payload.to_bytes())
        with self.lock:
            self.images.setdefault(img.frame_id, {})[img.camera] = img

    def _on_status(self, sample: Any) -> None:
        st = decode_as(Status, sample.payload.to_bytes())
        if st.service == "sim":
            with self.lock:
                self.status = dict(st.counters)

    def query(self, key: str, cls: Any, payload: bytes | None = None, timeout: float = 20.0) -> Any:
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                return decode_as(cls, reply.ok.payload.to_bytes())
            raise AssertionError(f"{key}: {reply.err.payload.to_bytes()!r}")
        raise AssertionError(f"no reply on {key}")

    def reset(self, seed: int, **kw: Any) -> Truth:
        return self.query(self.keys.sim_reset, Truth, msgpack.packb({"seed": seed, **kw}))

    def last_truth_id(self) -> int:
        with self.lock:
            return self.truths[-1].frame_id if self.truths else -1

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _start_sim(router: RouterHandle, *flags: str) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(covgs_cmd("sim", *flags, *router.args().to_argv()), env=router.env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    return proc


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture
def lockstep(router: RouterHandle) -> Iterator[tuple[Bus, subprocess.Popen[bytes]]]:
    proc = _start_sim(router, "--clock", "lockstep", "--period", "0.1", "--lockstep-timeout", "0.5",
                      "--width", "160", "--height", "120", "--workers", "0", "--seed", "1")
    bus = Bus(router)
    try:
        if not wait_alive(bus.session, bus.keys, "sim", timeout=60):
            out = proc.stdout.read().decode() if proc.poll() is not None and proc.stdout else ""
            raise AssertionError(f"sim did not come up: {out}")
        yield bus, proc
    finally:
        bus.close()
        _stop(proc)


def _command_and_wait(bus: Bus, v: Any, ttl: float = 1.0, **kw: Any) -> Truth:
    """Send one command and wait for the frame set it triggers (lockstep)."""
    before = bus.last_truth_id()
    bus.cmd.put(JointCommand(velocities=np.asarray(v, dtype=np.float64), ttl=ttl, **kw))
    wait_until(lambda: bus.last_truth_id() > before, timeout=20, what="a frame after the command")
    with bus.lock:
        return bus.truths[-1]


def _run_episode(bus: Bus, seed: int, commands: list[np.ndarray]) -> list[tuple[bytes, ...]]:
    t0 = bus.reset(seed)
    wait_until(lambda: bus.last_truth_id() >= t0.frame_id, timeout=20, what="the reset frame")
    frames = []
    for v in commands:
        tr = _command_and_wait(bus, v)
        wait_until(lambda tr=tr: len(bus.images.get(tr.frame_id, {})) == 2, timeout=20, what="images")
        with bus.lock:
            imgs = bus.images[tr.frame_id]
            js = bus.joints[-1]
        # stamps and frame ids count on across resets; the content must repeat exactly
        frames.append((imgs["left"].data.tobytes(), imgs["right"].data.tobytes(),
                       js.positions.tobytes(), tr.T_world_tool.tobytes(),
                       np.stack([tr.points_px["left"][k] for k in sorted(tr.points_px["left"])]).tobytes()))
        assert imgs["left"].frame_id == tr.frame_id and imgs["left"].encoding == "rgb8"
        assert imgs["left"].episode == imgs["right"].episode == tr.episode == t0.episode
        assert imgs["left"].data.shape == (120, 160, 3)
    return frames


def test_lockstep_determinism_describe_and_reset(lockstep: tuple[Bus, Any]) -> None:
    bus, _ = lockstep
    desc = bus.query(bus.keys.describe, RobotDescription)
    assert desc.clock == "lockstep" and len(desc.joint_names) == 7
    assert [c.name for c in desc.cameras] == ["left", "right"] and desc.cameras[0].width == 160
    assert desc.cameras[0].K.shape == (3, 3) and desc.cameras[0].T_world_cam is not None
    assert np.all(desc.max_velocity > 0) and np.all(desc.lower < desc.upper)
    rng = np.random.default_rng(4)
    cmds = [rng.normal(0, 0.5, 7) for _ in range(4)]
    e0 = bus.reset(7).episode
    a = _run_episode(bus, 7, cmds)
    b = _run_episode(bus, 7, cmds)
    assert a == b
    # each reset is a new episode (what perception and the controller start over on)
    assert bus.reset(7).episode == e0 + 3
    assert a[0][2] != a[1][2]  # the arm moved between frames
    t8 = bus.reset(8, hammer="B")
    assert t8.hammer == "B" and "hammer.face_center" in t8.points_world


def test_lockstep_clamp_ttl_estop_and_bad_payloads(lockstep: tuple[Bus, Any]) -> None:
    bus, proc = lockstep
    vmax = bus.query(bus.keys.describe, RobotDescription).max_velocity
    t0 = bus.reset(3)
    wait_until(lambda: bus.last_truth_id() >= t0.frame_id, timeout=20, what="reset frame")
    with bus.lock:
        q0 = bus.joints[-1].positions.copy()
    # 100 rad/s on joint 1 for a ttl of half a period: scaled to the limit, for half the period
    _command_and_wait(bus, [100.0, 0, 0, 0, 0, 0, 0], ttl=0.05)
    with bus.lock:
        q1 = bus.joints[-1].positions.copy()
    np.testing.assert_allclose(q1 - q0, [vmax[0] * 0.05, 0, 0, 0, 0, 0, 0], atol=1e-9)
    # named subset, other joints zero
    _command_and_wait(bus, [0.2], ttl=1.0, names=["lbr_iiwa_joint_3"])
    with bus.lock:
        q2 = bus.joints[-1].positions.copy()
    np.testing.assert_allclose(q2 - q1, [0, 0, 0.02, 0, 0, 0, 0], atol=1e-9)
    # garbage and unknown joints: counted, dropped, the service goes on
    bus.raw_cmd.put(b"\xc1 not msgpack")
    bus.cmd.put(JointCommand(velocities=np.array([1.0]), ttl=1.0, names=["no_such_joint"]))
    wait_until(lambda: bus.status.get("malformed", 0) >= 1 and bus.status.get("cmd_rejected", 0) >= 1,
               timeout=20, what="malformed/rejected counters")
    # e-stop: commands ignored, the clock still ticks (timeout) at zero velocity
    bus.estop.put(EmergencyStop(engaged=True, reason="test"))
    wait_until(lambda: bus.status.get("estop", 0) == 1.0, timeout=20, what="estop latched")
    before = bus.last_truth_id()
    bus.cmd.put(JointCommand(velocities=np.full(7, 0.3), ttl=1.0))
    wait_until(lambda: bus.last_truth_id() > before, timeout=20, what="a timeout step")
    with bus.lock:
        np.testing.assert_array_equal(bus.joints[-1].positions, q2)
    bus.estop.put(EmergencyStop(engaged=False))
    wait_until(lambda: bus.status.get("estop", 1) == 0.0, timeout=20, what="estop released")
    _command_and_wait(bus, np.full(7, 0.1))
    with bus.lock:
        assert not np.allclose(bus.joints[-1].positions, q2)
    assert proc.poll() is None


def test_lockstep_ignores_a_lost_controllers_late_commands(lockstep: tuple[Bus, Any],
                                                           router: RouterHandle) -> None:
    """BRIDGE.md rule 5: zenoh may deliver a controller's last command after its token's
    deletion; the lockstep sim must not step a frame with it (it would land in the next
    trial), and the same id counts again once its token is back."""
    bus, proc = lockstep
    t0 = bus.reset(3)
    wait_until(lambda: bus.last_truth_id() >= t0.frame_id, timeout=20, what="reset frame")
    ctrl = open_session(router.args())
    token = ctrl.liveliness().declare_token(bus.keys.alive("controller", "c-lost"))
    with bus.lock:
        q0 = bus.joints[-1].positions.copy()
    _command_and_wait(bus, np.full(7, 0.2), source="c-lost")
    with bus.lock:
        q1 = bus.joints[-1].positions.copy()
    assert not np.allclose(q1, q0)  # its commands count while it lives
    token.undeclare()
    ctrl.close()
    wait_until(lambda: bus.status.get("controllers_lost", 0) >= 1, timeout=20,
               what="the sim sees the token go")
    for _ in range(3):
        bus.cmd.put(JointCommand(velocities=np.full(7, 0.2), ttl=1.0, source="c-lost"))
    wait_until(lambda: bus.status.get("cmd_ignored_lost", 0) >= 3, timeout=20,
               what="the late commands counted as ignored")
    with bus.lock:
        np.testing.assert_array_equal(bus.joints[-1].positions, q1)
    # back: the same id's commands move the arm again
    ctrl = open_session(router.args())
    try:
        token = ctrl.liveliness().declare_token(bus.keys.alive("controller", "c-lost"))

        def moved() -> bool:
            bus.cmd.put(JointCommand(velocities=np.full(7, 0.2), ttl=1.0, source="c-lost"))
            time.sleep(0.2)
            with bus.lock:
                return not np.allclose(bus.joints[-1].positions, q1)

        wait_until(moved, timeout=20, what="a command of the controller that came back")
        token.undeclare()
    finally:
        ctrl.close()
    assert proc.poll() is None


def test_realtime_rates_and_ttl(router: RouterHandle) -> None:
    proc = _start_sim(router, "--clock", "realtime", "--width", "80", "--height", "60",
                      "--workers", "0", "--camera-rate", "10")
    bus = Bus(router)
    try:
        assert wait_alive(bus.session, bus.keys, "sim", timeout=60), "sim did not come up"
        desc = bus.query(bus.keys.describe, RobotDescription)
        assert desc.clock == "realtime" and desc.joint_state_rate_hz == 100.0
        n0 = len(bus.joints)
        t0 = time.monotonic()
        wait_until(lambda: len(bus.joints) >= n0 + 100, timeout=20, what="100 joint states")
        assert (len(bus.joints) - n0) / (time.monotonic() - t0) > 60  # 100 Hz, with slack for load
        with bus.lock:
            q0 = bus.joints[-1].positions.copy()
        # an expired command (stamped 2 s ago, ttl 0.5 s) does nothing
        bus.cmd.put(JointCommand(velocities=np.full(7, 0.5), ttl=0.5, stamp=time.time() - 2.0))
        n1 = len(bus.joints)
        wait_until(lambda: len(bus.joints) >= n1 + 30, timeout=20, what="joint states")
        with bus.lock:
            np.testing.assert_allclose(bus.joints[-1].positions, q0, atol=1e-12)
        # a fresh command moves the arm for its ttl, then the arm stops by itself
        bus.cmd.put(JointCommand(velocities=np.r_[0.5, np.zeros(6)], ttl=0.3))
        wait_until(lambda: abs(bus.joints[-1].velocities[0]) > 0.1, timeout=10, what="motion")
        wait_until(lambda: bus.joints[-1].velocities[0] == 0.0, timeout=10, what="stop after ttl")
        with bus.lock:
            dq = bus.joints[-1].positions - q0
        assert dq[0] == pytest.approx(0.15, abs=0.02) and np.allclose(dq[1:], 0)
        frames = sorted(bus.images)
        assert len(frames) >= 3 and all(len(bus.images[f]) == 2 for f in frames[:-1])
        with bus.lock:
            ids = {t.frame_id for t in bus.truths}
        assert set(frames[:-1]) <= ids
    finally:
        bus.close()
        _stop(proc)


def test_a_command_applies_only_within_its_validity() -> None:
    # a 0.3 s command stamped at 10.0, seen by steps ending at 10.1, 10.25 (long), 10.4
    assert active_seconds(10.1, 0.01, 10.0, 10.3) == pytest.approx(0.01)
    assert active_seconds(10.1, 0.117, 10.0, 10.3) == pytest.approx(0.1)  # began before the stamp
    assert active_seconds(10.35, 0.1, 10.0, 10.3) == pytest.approx(0.05)  # ends after expiry
    assert active_seconds(10.5, 0.1, 10.0, 10.3) == 0.0
    assert active_seconds(10.35, 0.5, 10.0, 10.3) == pytest.approx(0.3)  # spans it all
