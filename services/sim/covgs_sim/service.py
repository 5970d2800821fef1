"""The sim service: streams a :class:`~covgs_sim.scene.Scene` on the bus and takes commands.

Clocks:
- ``realtime``: the arm advances with wall time; joint state at ``--joint-rate``, an image set
  (every camera, then the truth of the same frame) at ``--camera-rate``, rendered by worker
  processes while the joint loop keeps running.
- ``lockstep``: the simulation advances one ``--period`` after each JointCommand (or after
  ``--lockstep-timeout`` without one, at zero velocity), then publishes joint state, the image
  set and truth. Stamps are simulated seconds; they start at 1.0 because a zero stamp means
  "fill in the wall clock" to the publisher. Same seed and same commands give the same frames.

Commands: velocities are scaled down to the speed limits and joints stop at their position
limits. A command is valid for ``ttl`` seconds from its stamp (realtime; capped at
``command_ttl_max``), or for ``min(ttl, period)`` of the step it triggers (lockstep); expired
means zero. Commands naming unknown joints or carrying non-finite values are counted and
dropped. An engaged EmergencyStop zeroes the arm and ignores commands until released. A
controller whose liveliness token goes has its command stopped and its late commands ignored
until the token is back (BRIDGE.md rule 5).
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import zenoh
from covgs_shared.bus import Node, SessionArgs, add_session_args
from covgs_shared.messages import (
    EmergencyStop,
    Image,
    JointCommand,
    JointState,
    RobotDescription,
    Truth,
)
from covgs_shared.procs import StopSignal
from covgs_shared.safety import LostControllers

from covgs_sim.cameras import load_cameras
from covgs_sim.demos import default_workers
from covgs_sim.scene import Scene

log = logging.getLogger("covgs.sim")

COMMAND_TTL_MAX = 1.0
LOCKSTEP_EPOCH = 1.0


@dataclass
class _Command:
    velocities: np.ndarray  # (7,), joint order of the scene, not yet clamped
    valid_until: float  # wall clock (realtime)
    ttl: float
    valid_from: float = 0.0  # wall clock: the command's stamp (or its arrival)
    source: str = ""  # the sending controller's instance id


def active_seconds(now: float, dt: float, valid_from: float, valid_until: float) -> float:
    """Seconds of the step ``[now - dt, now]`` inside a command's validity
    ``[valid_from, valid_until]`` (wall clock). A step that began before the command's stamp (a
    loop that stalled under load) must not apply the command retroactively."""
    return max(0.0, min(now, valid_until) - max(now - dt, valid_from))


def add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--cameras", default=None, help="camera file (default: the shipped stereo pair)")
    ap.add_argument("--hammer", default="A", help="hammer name (A..D) or path to a hammer.yaml")
    ap.add_argument("--nail", default=None, help="path to a nail.yaml (default: the shipped nail)")
    ap.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    ap.add_argument("--camera-rate", type=float, default=10.0, help="image sets per second (realtime)")
    ap.add_argument("--joint-rate", type=float, default=100.0, help="joint states per second (realtime)")
    ap.add_argument("--period", type=float, default=0.1, help="lockstep control period, seconds")
    ap.add_argument("--lockstep-timeout", type=float, default=1.0,
                    help="lockstep: advance at zero velocity after this long without a command")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=None, help="override every camera's width (K scales)")
    ap.add_argument("--height", type=int, default=None, help="override every camera's height")
    ap.add_argument("--workers", type=int, default=None,
                    help="render processes (default: one per camera, at most the CPU count)")
    ap.add_argument("--self-mask", action=argparse.BooleanOptionalAction, default=True,
                    help="send the robot's own pixels with each image (Image.self_mask), as a "
                    "robot's self filter would")


class SimService:
    def __init__(self, ns: argparse.Namespace, session: SessionArgs) -> None:
        rig = load_cameras(ns.cameras).resized(ns.width, ns.height)
        self.clock = ns.clock
        self.period = float(ns.period)
        self.camera_rate = float(ns.camera_rate)
        self.joint_rate = float(ns.joint_rate)
        self.lockstep_timeout = float(ns.lockstep_timeout)
        if self.period <= 0 or self.camera_rate <= 0 or self.joint_rate <= 0:
            raise ValueError("--period, --camera-rate and --joint-rate must be positive")
        workers = default_workers(len(rig.cameras)) if ns.workers is None else int(ns.workers)
        # the workers start before the zenoh session so that no process is forked with its threads
        self.scene = Scene(cameras=rig, hammer=ns.hammer, seed=ns.seed, nail=ns.nail,
                           render_workers=workers, self_mask=getattr(ns, "self_mask", True))
        self.names = list(self.scene.joint_names)
        self._index = {n: i for i, n in enumerate(self.names)}
        self.node = Node("sim", session)
        k = self.node.keys
        self.keys = k
        self._pub_img = {c.name: self.node.publisher(k.image(c.name), Image) for c in rig.cameras}
        self._pub_js = self.node.publisher(k.joint_state, JointState, express=True)
        self._pub_truth = self.node.publisher(k.sim_truth, Truth)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._cmd: _Command | None = None
        self._estop = False
        self._lost = LostControllers()
        self._resets: queue.Queue[tuple[dict[str, Any], Future[Truth]]] = queue.Queue()
        self.frame_id = 0
        self.sim_time = LOCKSTEP_EPOCH
        self._qdot = np.zeros(len(self.names))
        self.node.subscribe(k.cmd_joint_velocity, JointCommand, self._on_command)
        self.node.subscribe(k.estop, EmergencyStop, self._on_estop)
        self.node.queryable(k.describe, self._on_describe)
        self.node.queryable(k.sim_reset, self._on_reset)
        self._token_sub = self.node.session.liveliness().declare_subscriber(
            k.alive_all("controller"), self._on_controller_token)

    # ------------------------------------------------------------------ inputs

    def _on_command(self, msg: JointCommand, key: str) -> None:
        c = self.node.counters
        v = np.zeros(len(self.names))
        if msg.names:
            unknown = [n for n in msg.names if n not in self._index]
            if unknown:
                c.inc("cmd_rejected")
                log.warning("command names unknown joints %s", unknown)
                return
            for n, x in zip(msg.names, msg.velocities, strict=True):
                v[self._index[n]] = x
        elif msg.velocities.shape[0] == len(self.names):
            v[:] = msg.velocities
        else:
            c.inc("cmd_rejected")
            log.warning("command has %d velocities for %d joints", msg.velocities.shape[0], len(self.names))
            return
        if not np.all(np.isfinite(v)):
            c.inc("cmd_rejected")
            return
        ttl = min(float(msg.ttl), COMMAND_TTL_MAX)
        now = time.time()
        # a stamp from the future (clock skew) must not stretch the validity
        start = min(msg.stamp, now) if msg.stamp > 0 else now
        with self._lock:
            if self._estop:
                c.inc("cmd_ignored_estop")
                return
            if msg.source in self._lost:
                c.inc("cmd_ignored_lost")
                return
            self._cmd = _Command(v, start + ttl, ttl, start, msg.source)
        c.inc("cmd_accepted")
        self._wake.set()

    def _on_controller_token(self, sample: zenoh.Sample) -> None:
        """A controller's token: gone, its command stops now (realtime) or makes no step
        (lockstep), and its late commands are ignored until the token is back (BRIDGE.md
        rule 5: zenoh may deliver its last command after the deletion)."""
        try:
            _, instance = self.keys.parse_alive(str(sample.key_expr))
        except ValueError:
            self.node.counters.inc("malformed")
            return
        if sample.kind != zenoh.SampleKind.DELETE:
            self._lost.seen(instance)
            return
        self._lost.lost(instance)
        self.node.counters.inc("controllers_lost")
        with self._lock:
            if self._cmd is not None and self._cmd.source == instance:
                self._cmd = None
                self.node.counters.inc("stop_controller_lost")
                log.warning("controller %s left: its command is stopped", instance)

    def _on_estop(self, msg: EmergencyStop, key: str) -> None:
        with self._lock:
            self._estop = bool(msg.engaged)
            if msg.engaged:
                self._cmd = None
        self.node.counters.set("estop", 1.0 if msg.engaged else 0.0)
        log.warning("emergency stop %s%s", "ENGAGED" if msg.engaged else "released",
                    f": {msg.reason}" if msg.reason else "")

    def _describe(self) -> RobotDescription:
        rate = self.camera_rate if self.clock == "realtime" else 1.0 / self.period
        cams = self.scene.camera_infos()
        for c in cams:
            c.rate_hz = rate
        return RobotDescription(
            robot=self.keys.robot, joint_names=list(self.names), lower=self.scene.lower.copy(),
            upper=self.scene.upper.copy(), max_velocity=self.scene.max_velocity.copy(), cameras=cams,
            joint_state_rate_hz=self.joint_rate if self.clock == "realtime" else 1.0 / self.period,
            command_ttl_max=COMMAND_TTL_MAX, clock=self.clock)

    def _on_describe(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, self._describe().encode())

    def _on_reset(self, query: zenoh.Query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = msgpack.unpackb(raw, raw=False) if raw else {}
        except Exception as e:  # msgpack raises several unrelated types
            raise ValueError(f"reset payload is not msgpack: {e}") from e
        if not isinstance(req, dict):
            raise ValueError("reset payload must be a map {seed, hammer?, q0?}")
        fut: Future[Truth] = Future()
        self._resets.put((req, fut))
        self._wake.set()
        truth = fut.result(timeout=60)
        query.reply(query.key_expr, truth.encode())

    # ------------------------------------------------------------------ outputs

    def _stamp(self) -> float:
        return self.sim_time if self.clock == "lockstep" else time.time()

    def _publish_joints(self) -> None:
        self._pub_js.put(JointState(names=list(self.names), positions=self.scene.q(),
                                    velocities=self._qdot.copy(), stamp=self._stamp()))

    def _publish_images(self, views: dict[str, np.ndarray], truth: Truth, stamp: float) -> None:
        masks = self.scene.self_masks()
        for c in self.scene.rig.cameras:
            mask = masks.get(c.name)
            self._pub_img[c.name].put(Image(
                camera=c.name, width=c.width, height=c.height, encoding="rgb8", data=views[c.name],
                K=np.asarray(c.K), T_world_cam=np.asarray(c.T_world_cam), frame_id=truth.frame_id,
                episode=truth.episode, stamp=stamp,
                self_mask=None if mask is None else Image.pack_mask(mask)))
        self._pub_truth.put(truth)
        self.node.counters.set("frame_id", float(truth.frame_id))

    def _frame_truth(self, stamp: float) -> Truth:
        truth = self.scene.truth()
        truth.frame_id = self.frame_id
        truth.stamp = stamp
        self.frame_id += 1
        return truth

    def _publish_frame_now(self) -> None:
        stamp = self._stamp()
        truth = self._frame_truth(stamp)
        self._publish_images(self.scene.render_views(), truth, stamp)

    def _do_resets(self) -> bool:
        did = False
        while True:
            try:
                req, fut = self._resets.get_nowait()
            except queue.Empty:
                return did
            try:
                if "hammer" in req and req["hammer"]:
                    self.scene.set_hammer(str(req["hammer"]))
                q0 = req.get("q0")
                seed = req.get("seed")
                if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
                    raise ValueError("seed must be an int")
                self.scene.reset(seed=seed, q0=None if q0 is None else np.asarray(q0, dtype=np.float64))
                with self._lock:
                    self._cmd = None
                self._qdot = np.zeros(len(self.names))
                self.node.counters.inc("resets")
                truth = self.scene.truth()
                truth.frame_id = self.frame_id  # the next image set shows this state
                truth.stamp = self._stamp()
                fut.set_result(truth)
                did = True
            except Exception as e:
                fut.set_exception(e)

    def _velocity(self, now_wall: float, dt: float) -> tuple[np.ndarray, float]:
        """(velocity, seconds of dt it applies) for a realtime step ending at now_wall."""
        with self._lock:
            cmd, estop = self._cmd, self._estop
        if estop or cmd is None:
            return np.zeros(len(self.names)), 0.0
        active = active_seconds(now_wall, dt, cmd.valid_from, cmd.valid_until)
        if active <= 0:
            self.node.counters.inc("cmd_expired_steps")
        return cmd.velocities, active

    def _advance(self, v: np.ndarray, active: float, dt: float) -> None:
        """Step ``dt`` seconds: ``v`` for the first ``active`` of them, then zero velocity."""
        q0 = self.scene.q()
        if active > 0:
            self.scene.step(v, active)
        if dt - active > 1e-12:
            self.scene.step(np.zeros(len(self.names)), dt - active)
        if dt > 0:
            self._qdot = (self.scene.q() - q0) / dt

    # ------------------------------------------------------------------ loops

    def run(self) -> None:
        try:
            if self.clock == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.close()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def _run_realtime(self) -> None:
        js_dt, cam_dt = 1.0 / self.joint_rate, 1.0 / self.camera_rate
        t_prev = time.monotonic()
        next_js = t_prev
        next_cam = t_prev
        pending: tuple[Truth, float] | None = None
        ready = False
        while not self._stop.is_set():
            self._do_resets()
            now = time.monotonic()
            dt = now - t_prev
            t_prev = now
            v, active = self._velocity(time.time(), dt)
            self._advance(v, active, dt)
            self._publish_joints()
            if pending is not None and (not self.scene.render_busy or self.scene._pool is None
                                        or self.scene._pool.poll()):
                truth, stamp = pending
                self._publish_images(self.scene.render_collect(), truth, stamp)
                pending = None
                if not ready:
                    self.node.ready(f"{self.clock}, {len(self._pub_img)} cameras")
                    ready = True
            if pending is None and now >= next_cam:
                stamp = time.time()
                pending = (self._frame_truth(stamp), stamp)
                self.scene.render_start()
                # keep the schedule, but never try to catch up on missed frames
                next_cam = max(next_cam + cam_dt, now)
            next_js += js_dt
            delay = next_js - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif -delay > 5 * js_dt:
                # far behind (a stall): drop the backlog; a few periods late: catch up
                next_js = time.monotonic()

    def _run_lockstep(self) -> None:
        zero = np.zeros(len(self.names))
        self._publish_joints()
        self._publish_frame_now()
        self.node.ready(f"lockstep, period {self.period} s")
        while not self._stop.is_set():
            woke = self._wake.wait(self.lockstep_timeout)
            self._wake.clear()
            if self._stop.is_set():
                break
            if self._do_resets():
                self._publish_joints()
                self._publish_frame_now()
                continue
            with self._lock:
                cmd, self._cmd = self._cmd, None
                estop = self._estop
            if woke and cmd is None:
                continue  # woken by something that was not a command (a stale wake)
            if cmd is not None and not estop:
                self._advance(cmd.velocities, min(cmd.ttl, self.period), self.period)
            else:
                self._advance(zero, 0.0, self.period)
            self.sim_time += self.period
            self._publish_joints()
            self._publish_frame_now()

    def close(self) -> None:
        self._stop.set()
        try:
            self.node.close()
        finally:
            self.scene.close()


def main(argv: list[str] | None = None, prog: str = "covgs sim") -> int:
    ap = argparse.ArgumentParser(prog=prog, description="Run the PyBullet simulator service.")
    add_args(ap)
    add_session_args(ap)
    ap.add_argument("--log-level", default="INFO")
    ns = ap.parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(ns.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    svc = SimService(ns, SessionArgs.from_namespace(ns))

    StopSignal(svc.stop)
    svc.run()
    return 0

