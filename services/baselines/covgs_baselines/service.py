"""The baselines on the bus: a drop-in replacement for the ``covgs controller`` process.

The process holds the liveliness token ``covgs/alive/controller/<instance>`` (so whatever
waits for a controller waits for it unchanged), subscribes the joint state and the camera
images, and acts on each *fresh frame*: the complete image set of one ``frame_id`` (every
camera of the robot's description) together with the joint state of that instant. Each
fresh frame gets exactly one JointCommand (short ``ttl``) and one ControllerState whose
``error_seq`` is that ``frame_id``; nothing commands on a timer, so a lockstep simulator
(one period per command) and a realtime robot are driven by the same code. The one timer
publishes the ControllerState heartbeat, never a command.

A frame whose stamp does not advance past the previous one (a lockstep sim's ``reset``
republishes the current stamp) starts the policy over: a new trial.

E-stop (``cmd/estop``, latching): zero command at once, HOLD, every frame answered with zero
until a message with ``engaged=False``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh
from covgs_shared.bus import Node, SessionArgs
from covgs_shared.messages import (
    ControllerState,
    EmergencyStop,
    Image,
    JointCommand,
    JointState,
    RobotDescription,
)

from covgs_baselines.tracking import PHASE_FAULT, PHASE_IDLE, Decision

log = logging.getLogger("covgs.baseline")


@dataclass
class Frame:
    frame_id: int
    stamp: float
    joints: JointState
    images: dict[str, np.ndarray]  # camera -> HxWx3 RGB (empty when the policy needs no pixels)
    restart: bool = False  # its stamp did not advance: a new trial (or a dropped frame before was one)


class FrameAssembler:
    """Groups images by ``frame_id``; a set is complete when every expected camera is in.

    ``cameras`` None: the first image of each frame_id completes it (a policy that only needs
    the frame clock). Incomplete sets older than the newest complete one are dropped.
    """

    def __init__(self, cameras: list[str] | None, keep_pixels: bool, max_pending: int = 8) -> None:
        self.cameras = set(cameras) if cameras else None
        self.keep_pixels = keep_pixels
        self.max_pending = max_pending
        self._pending: OrderedDict[int, tuple[float, dict[str, np.ndarray]]] = OrderedDict()
        self._done = -1

    def add(self, img: Image) -> tuple[int, float, dict[str, np.ndarray]] | None:
        fid = int(img.frame_id)
        if fid <= self._done and fid >= 0:
            return None
        if self.cameras is not None and img.camera not in self.cameras:
            return None
        stamp, imgs = self._pending.setdefault(fid, (float(img.stamp), {}))
        imgs[img.camera] = img.rgb() if self.keep_pixels else np.zeros((0, 0, 3), np.uint8)
        if self.cameras is None or self.cameras <= set(imgs):
            del self._pending[fid]
            for k in [k for k in self._pending if k < fid]:
                del self._pending[k]
            self._done = fid
            return fid, stamp, imgs
        while len(self._pending) > self.max_pending:
            self._pending.popitem(last=False)
        return None


class _Latest:
    """Keeps only the newest frame (a slow policy stays current instead of queueing)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Frame | None = None
        self.dropped = 0

    def put(self, f: Frame) -> None:
        with self._cond:
            if self._item is not None:
                self.dropped += 1
                f.restart = f.restart or self._item.restart  # a dropped restart still counts
            self._item = f
            self._cond.notify()

    def take(self, timeout: float) -> Frame | None:
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            f, self._item = self._item, None
            return f


#: the policy of a baseline: (frame, restart?) -> Decision
FramePolicy = Callable[[Frame, bool], Decision]


class BaselineService:
    def __init__(self, args: SessionArgs, name: str, policy: FramePolicy, need_pixels: bool,
                 cameras: list[str] | None = None, instance: str | None = None, ttl: float = 0.25,
                 describe_timeout: float = 3.0, joint_state_wait: float = 0.2,
                 state_period: float = 0.5) -> None:
        self.name = name
        self.policy = policy
        self.node = Node("controller", args, instance=instance)
        self.keys = self.node.keys
        self.desc = self._describe(describe_timeout)
        self.lockstep = bool(self.desc and self.desc.clock == "lockstep")
        ttl_max = self.desc.command_ttl_max if self.desc else math.inf
        self.ttl = min(ttl, ttl_max) if ttl_max > 0 else ttl
        desc_cams = [c.name for c in self.desc.cameras] if self.desc else []
        if cameras and desc_cams and not set(cameras) <= set(desc_cams):
            raise ValueError(f"the model needs cameras {cameras}; the robot has {desc_cams}")
        want = list(cameras or desc_cams) or None
        self.assembler = FrameAssembler(want if need_pixels or want else None, keep_pixels=need_pixels)
        self.joint_state_wait = joint_state_wait
        self.state_period = state_period
        self._lock = threading.Lock()
        self._js_cond = threading.Condition(self._lock)
        self._js: JointState | None = None
        self._frames = _Latest()
        self._estop: EmergencyStop | None = None
        self._last_stamp: float | None = None
        self._last_seq = -1
        self._last_state = 0.0
        self._last: Decision | None = None
        self._stop = threading.Event()
        self.cmd_pub = self.node.publisher(self.keys.cmd_joint_velocity, JointCommand, express=True)
        self.state_pub = self.node.publisher(self.keys.controller_state, ControllerState)
        self.node.subscribe(self.keys.joint_state, JointState, self._on_joint_state)
        self.node.subscribe(self.keys.images(), Image, self._on_image)
        self.node.subscribe(self.keys.estop, EmergencyStop, self._on_estop)
        self._threads = [threading.Thread(target=self._work, daemon=True, name=f"{name}-work"),
                         threading.Thread(target=self._heartbeat, daemon=True, name=f"{name}-state")]

    def _describe(self, timeout: float) -> RobotDescription | None:
        deadline = time.monotonic() + timeout
        while True:
            replies = self.node.query(self.keys.describe, RobotDescription,
                                      timeout=min(1.0, max(timeout, 0.1)))
            if replies:
                return replies[0]
            if time.monotonic() >= deadline:
                log.warning("no answer on %s: no speed limits, cameras from the images", self.keys.describe)
                return None
            time.sleep(0.2)

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        for t in self._threads:
            t.start()
        self.node.ready(f"{self.name} lockstep={self.lockstep}")
        self._publish_state(PHASE_IDLE, "waiting for frames")

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.node.close()

    # ------------------------------------------------------------------ inputs
    def _on_joint_state(self, js: JointState, key: str) -> None:
        with self._js_cond:
            self._js = js
            self._js_cond.notify_all()

    def _on_image(self, img: Image, key: str) -> None:
        with self._lock:  # cameras may arrive on different threads
            done = self.assembler.add(img)
            if done is None:
                return
            fid, stamp, imgs = done
            # judged on every complete set, not only on those the worker gets to handle
            restart = self._last_stamp is not None and stamp <= self._last_stamp + 1e-9
            self._last_stamp = stamp
        js = self._joint_state_for(stamp)
        if js is None:
            self.node.counters.inc("frames.no_joint_state")
            return
        self._frames.put(Frame(fid, stamp, js, imgs, restart))
        self.node.counters.set("frames.dropped", self._frames.dropped)

    def _joint_state_for(self, stamp: float) -> JointState | None:
        """The newest joint state, waiting briefly while it is older than the image set."""
        deadline = time.monotonic() + self.joint_state_wait
        with self._js_cond:
            while self._js is None or self._js.stamp < stamp - 1e-6:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._js_cond.wait(left)
            return self._js

    def _on_estop(self, msg: EmergencyStop, key: str) -> None:
        with self._lock:
            was = self._estop
            self._estop = msg if msg.engaged else None
        if msg.engaged and was is None:
            n = len(self._js.names) if self._js is not None else (
                len(self.desc.joint_names) if self.desc else 0)
            if n:
                self._send(np.zeros(n), self._js)
            self._publish_state("HOLD", f"estop: {msg.reason or 'engaged'}")
        elif not msg.engaged and was is not None:
            self._publish_state("HOLD", "estop cleared; resuming on the next frame")
            if self.lockstep and self._js is not None:
                self._send(np.zeros(len(self._js.names)), self._js)  # ask a lockstep plant for a frame

    # ------------------------------------------------------------------ acting
    def _work(self) -> None:
        while not self._stop.is_set():
            f = self._frames.take(timeout=0.2)
            if f is None or self._stop.is_set():
                continue
            try:
                self._handle(f)
            except Exception:
                self.node.counters.inc("frames.failed")
                log.exception("handling frame failed")

    def _handle(self, f: Frame) -> None:
        if f.restart:
            self.node.counters.inc("episodes")
        self._last_seq = f.frame_id
        self.node.counters.inc("frames")
        with self._lock:
            estop = self._estop
        if estop is not None:
            self._send(np.zeros(len(f.joints.names)), f.joints)
            self._publish_state("HOLD", f"estop: {estop.reason or 'engaged'}", seq=f.frame_id)
            return
        t0 = time.perf_counter()
        d = self.policy(f, f.restart)
        self.node.counters.set("policy_ms", 1e3 * (time.perf_counter() - t0))
        self._last = d
        self._send(d.qdot, f.joints)
        self._publish_state(d.phase, d.detail, d.error_norm, seq=f.frame_id)
        if d.phase == PHASE_FAULT:
            self.node.counters.inc("faults")

    def _send(self, qdot: np.ndarray, js: JointState | None) -> None:
        names = list(js.names) if js is not None and len(js.names) == len(qdot) else []
        self.cmd_pub.put(JointCommand(velocities=np.asarray(qdot, dtype=np.float64), ttl=self.ttl,
                                      names=names, source=self.node.instance))

    def _publish_state(self, phase: str, detail: str, error_norm: float = math.nan,
                       seq: int | None = None) -> None:
        self._last_state = time.monotonic()
        self.node.state = phase.lower()
        with contextlib.suppress(zenoh.ZError):
            self.state_pub.put(ControllerState(phase=phase, error_norm=float(error_norm), detail=detail,
                                               error_seq=self._last_seq if seq is None else seq))

    def _heartbeat(self) -> None:
        while not self._stop.wait(0.05):
            if time.monotonic() - self._last_state > self.state_period:
                d = self._last
                if self._estop is not None:
                    self._publish_state("HOLD", f"estop: {self._estop.reason or 'engaged'}")
                elif d is None:
                    self._publish_state(PHASE_IDLE, "waiting for frames")
                else:
                    self._publish_state(d.phase, d.detail, d.error_norm)
