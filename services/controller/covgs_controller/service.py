"""The UVS controller on the bus: errors and joint states in, joint velocities out.

Acting is driven by the error stream only: each *fresh* GeometricError (a new ``image_seq``)
produces exactly one JointCommand, matched to the JointState nearest the error's image stamp.
Nothing acts on a timer, so a lockstep simulator (one period per command) and a realtime
robot are driven by the same code. The one timer, the watchdog, only ever stops the arm.

Safety, in order of precedence:
- e-stop (``cmd/estop``, latching until a message with ``engaged=False``): zero, HOLD;
- the error source's liveliness token gone (``covgs/alive/<perception|oracle>/*``): zero, HOLD;
- no fresh error for ``deadline`` seconds, or one that arrives older than that: zero, HOLD
  (not on a lockstep plant: it waits for the command however long the error takes, so a slow
  error source, such as learned perception on a busy CPU, is no danger there);
- resumes on the next fresh error once none of these holds.
Every command carries ``ttl`` (capped by the robot's ``command_ttl_max``), so a dead
controller stops the arm by itself. On a lockstep plant the holds do not send an extra zero
command of their own (the plant does not move without a command, and an extra command would
advance it a frame out of step); each fresh error is still answered with one command, zero
while holding.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import zenoh
from covgs_shared.bus import LatestSlot, Node, SessionArgs
from covgs_shared.messages import (
    ControllerState,
    EmergencyStop,
    GeometricError,
    JointCommand,
    JointState,
    RobotDescription,
)

from covgs_controller.scaling import DEFAULT_BEST_WEIGHTS, ErrorScaling, form_weights
from covgs_controller.uvs import PHASE_IDLE, UVSConfig, UVSController

log = logging.getLogger("covgs.controller")

#: which key and which liveliness token belong to each error source
ERROR_SOURCES = {"perception": "perception", "oracle": "oracle"}


@dataclass
class ControllerOptions:
    errors: str = "perception"  # perception | oracle
    uvs: UVSConfig = field(default_factory=UVSConfig)
    deadline: float = 0.3  # s without a fresh error before HOLD
    ttl: float = 0.25  # s, every command
    joints: list[int] | None = None  # controlled joint indices; None: all
    scales: dict[str, float] = field(default_factory=dict)
    # per constraint form, how much its components count in the budget's merit (the median
    # |w * E| whose least the return goes back to); a form not named counts 1. A learned
    # line's sine jitters by as much as it is worth near the goal, and by |E| the return went
    # where a line happened to fit rather than where the point was closest (README)
    best_weights: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_BEST_WEIGHTS))
    default_focal: float = 500.0
    describe_timeout: float = 3.0
    joint_state_wait: float = 0.05  # s to wait for the joint state of an error's frame
    state_period: float = 0.5  # s between ControllerState heartbeats when nothing happens


class ControllerService:
    def __init__(self, args: SessionArgs, opts: ControllerOptions,
                 instance: str | None = None) -> None:
        if opts.errors not in ERROR_SOURCES:
            raise ValueError(f"--errors must be one of {sorted(ERROR_SOURCES)}")
        self.opts = opts
        self.node = Node("controller", args, instance=instance)
        self.keys = self.node.keys
        self._lock = threading.RLock()
        self._js_cond = threading.Condition(self._lock)
        self._joint_states: deque[JointState] = deque(maxlen=64)
        self._slot: LatestSlot[GeometricError] = LatestSlot()
        self._recv: dict[int, float] = {}  # image_seq -> monotonic receipt time
        self._recv_lock = threading.Lock()
        self._stop = threading.Event()

        self.desc = self._describe(opts.describe_timeout)
        self.lockstep = bool(self.desc and self.desc.clock == "lockstep")
        ttl_max = self.desc.command_ttl_max if self.desc else math.inf
        self.ttl = min(opts.ttl, ttl_max) if ttl_max > 0 else opts.ttl
        focal = {c.name: ErrorScaling.focal_from_K(c.K) for c in self.desc.cameras} if self.desc else {}
        self.scaling = ErrorScaling(focal=focal, default_focal=opts.default_focal,
                                    overrides=opts.scales)
        self.core: UVSController | None = None
        self.joint_names: list[str] | None = list(self.desc.joint_names) if self.desc else None
        self.idx: np.ndarray | None = None

        self._estop: EmergencyStop | None = None
        self._source_alive: set[str] = set()
        self._hold: str | None = None  # why we hold, None when not holding
        self._last_seq: int | None = None
        self._last_episode: int | None = None
        self._last_fresh = math.nan  # monotonic receipt time of the last fresh error
        self._last_state = 0.0
        self._phase_out = PHASE_IDLE

        self.cmd_pub = self.node.publisher(self.keys.cmd_joint_velocity, JointCommand, express=True)
        self.state_pub = self.node.publisher(self.keys.controller_state, ControllerState)
        service = ERROR_SOURCES[opts.errors]
        self.error_key = self.keys.perception_error if opts.errors == "perception" else self.keys.oracle_error
        token_key = self.keys.alive_all(service)
        for reply in self.node.session.liveliness().get(token_key, timeout=1.0):
            if reply.ok is not None:
                self._source_alive.add(str(reply.ok.key_expr))
        self._lv = self.node.session.liveliness().declare_subscriber(
            token_key, self._on_token, history=True)
        self.node.subscribe(self.keys.joint_state, JointState, self._on_joint_state)
        self.node.subscribe(self.keys.estop, EmergencyStop, self._on_estop)
        self.node.subscribe(self.error_key, GeometricError, self._on_error)
        self._threads = [threading.Thread(target=self._work, daemon=True, name="controller-work"),
                         threading.Thread(target=self._watchdog, daemon=True, name="controller-dog")]

    # ------------------------------------------------------------------ set-up
    def _describe(self, timeout: float) -> RobotDescription | None:
        deadline = time.monotonic() + timeout
        while True:
            replies = self.node.query(self.keys.describe, RobotDescription,
                                      timeout=min(1.0, max(timeout, 0.1)))
            if replies:
                return replies[0]
            if time.monotonic() >= deadline:
                log.warning("no answer on %s: limits and focal lengths unknown, defaults used",
                            self.keys.describe)
                return None
            time.sleep(0.2)

    def _ensure_core(self, js: JointState) -> UVSController:
        if self.core is not None:
            return self.core
        names = list(js.names)
        if self.joint_names and list(self.joint_names) != names:
            log.warning("joint state names %s differ from the description's %s", names,
                        self.joint_names)
        self.joint_names = names
        n_all = len(names)
        idx = np.arange(n_all) if self.opts.joints is None else np.asarray(self.opts.joints)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= n_all:
            raise ValueError(f"--joints {self.opts.joints} out of range for {n_all} joints")
        self.idx = idx
        lower = upper = vmax = None
        if self.desc is not None and len(self.desc.joint_names) == n_all:
            lower, upper, vmax = self.desc.lower[idx], self.desc.upper[idx], self.desc.max_velocity[idx]
        self.core = UVSController(len(idx), self.opts.uvs, lower=lower, upper=upper,
                                  max_velocity=vmax)
        return self.core

    def start(self) -> None:
        for t in self._threads:
            t.start()
        self.node.ready(f"errors={self.opts.errors} lockstep={self.lockstep}")
        self._publish_state()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        with contextlib.suppress(zenoh.ZError):
            self._lv.undeclare()
        self.node.close()

    # ------------------------------------------------------------------ inputs
    def _on_joint_state(self, js: JointState, key: str) -> None:
        with self._js_cond:
            self._joint_states.append(js)
            self._js_cond.notify_all()

    def _on_estop(self, msg: EmergencyStop, key: str) -> None:
        with self._lock:
            if msg.engaged:
                first = self._estop is None
                self._estop = msg
                if first:
                    self._enter_hold(f"estop: {msg.reason or 'engaged'}", always_zero=True)
            elif self._estop is not None:
                self._estop = None
                self.node.counters.inc("estop.cleared")
                if self.lockstep and self.joint_names:
                    # a lockstep plant made no frames while stopped: one zero command asks it
                    # for the frame to resume on
                    self._send(np.zeros(len(self.joint_names)))
                self._publish_state(detail="estop cleared; resuming on the next fresh error")

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._source_alive.discard(key)
                if not self._source_alive:
                    self._enter_hold(f"liveliness: no {ERROR_SOURCES[self.opts.errors]} token")
            else:
                self._source_alive.add(key)

    def _on_error(self, msg: GeometricError, key: str) -> None:
        with self._recv_lock:
            self._recv[msg.image_seq] = time.monotonic()
            if len(self._recv) > 64:
                for k in sorted(self._recv)[:-32]:
                    del self._recv[k]
        self._slot.put(msg, key)

    # ------------------------------------------------------------------ acting
    def _work(self) -> None:
        while not self._stop.is_set():
            item = self._slot.take(timeout=0.2)
            if item is None or self._stop.is_set():
                continue
            try:
                self._handle(item[0])
            except Exception:
                self.node.counters.inc("errors.failed")
                log.exception("handling error frame failed")

    def _handle(self, msg: GeometricError) -> None:
        with self._recv_lock:
            recv = self._recv.pop(msg.image_seq, time.monotonic())
        with self._lock:
            if self._last_seq is not None and msg.image_seq == self._last_seq:
                self.node.counters.inc("errors.duplicate")
                return
            new_episode = self._last_episode is not None and msg.episode != self._last_episode
            if self._last_seq is not None and (msg.image_seq < self._last_seq or new_episode) \
                    and self.core:
                # a sim reset (a new grasp) or a source that restarted its count: the map
                # from joints to errors may have changed, so start over
                self.core.reset()
                self.node.counters.inc("episodes")
            self._last_seq = msg.image_seq
            self._last_episode = msg.episode
            self._last_fresh = recv
            js = self._match_joint_state(msg.image_stamp)
            if js is None:
                self.node.counters.inc("errors.no_joint_state")
                return
            core = self._ensure_core(js)
            why = self._hold_reason(msg)
            if why is not None:
                self._hold = why
                self._send(np.zeros(len(js.names)), js)
                self._publish_state(msg)
                return
            if self._hold is not None:
                self.node.counters.inc("resumed")
                self._hold = None
            e = self.scaling.normalise(msg)
            assert self.idx is not None
            q = js.positions[self.idx]
            t = msg.image_stamp if msg.image_stamp > 0 else recv
            before = core.phase
            qdot_c = core.step(e, q, t, form_weights(msg, self.opts.best_weights)
                               if self.opts.best_weights else None)
            if core.phase != before:  # the log then tells how a run went: why each re-probe
                log.info("%s -> %s at frame %d (|E| %.3g): %s", before, core.phase,
                         msg.image_seq, core.error_norm, core.detail)
            qdot = np.zeros(len(js.names))
            qdot[self.idx] = qdot_c
            self._send(qdot, js)
            self._publish_state(msg)
            for k, v in core.stats.items():
                self.node.counters.set(f"uvs.{k}", float(v))

    def _hold_reason(self, msg: GeometricError) -> str | None:
        if self._estop is not None:
            return f"estop: {self._estop.reason or 'engaged'}"
        if not self._source_alive:
            return f"liveliness: no {ERROR_SOURCES[self.opts.errors]} token"
        if msg.latency > self.opts.deadline and not self.lockstep:
            # (a lockstep plant waits for the command: an error computed slowly still shows it)
            return f"deadline: error {msg.latency * 1e3:.0f} ms old on arrival"
        if not np.all(np.isfinite(msg.error)):
            return "non-finite error"
        return None

    def _match_joint_state(self, stamp: float) -> JointState | None:
        """The joint state nearest ``stamp``, waiting briefly when the error overtook it."""
        deadline = time.monotonic() + self.opts.joint_state_wait
        with self._js_cond:
            while True:
                newest = self._joint_states[-1] if self._joint_states else None
                late = newest is None or (stamp > 0 and newest.stamp < stamp - 1e-6)
                remaining = deadline - time.monotonic()
                if not late or remaining <= 0:
                    break
                self._js_cond.wait(remaining)
            if not self._joint_states:
                return None
            if stamp <= 0:
                return self._joint_states[-1]
            return min(self._joint_states, key=lambda j: abs(j.stamp - stamp))

    def _send(self, qdot: np.ndarray, js: JointState | None = None) -> None:
        names = list(js.names) if js is not None else list(self.joint_names or [])
        if len(names) != qdot.shape[0]:
            names = []
        self.cmd_pub.put(JointCommand(velocities=qdot, ttl=self.ttl, names=names,
                                      source=self.node.instance))

    # ------------------------------------------------------------------ holding
    def _enter_hold(self, why: str, always_zero: bool = False) -> None:
        """Called with the lock held."""
        if self._hold == why:
            return
        self._hold = why
        self.node.counters.inc("holds")
        log.info("HOLD: %s", why)
        if (always_zero or not self.lockstep) and self.joint_names:
            self._send(np.zeros(len(self.joint_names)))
        self._publish_state()

    def _watchdog(self) -> None:
        while not self._stop.wait(0.02):
            with self._lock:
                now = time.monotonic()
                if self._hold is None and not self.lockstep and \
                        not math.isnan(self._last_fresh) and \
                        now - self._last_fresh > self.opts.deadline:
                    self._enter_hold(f"deadline: no fresh error for {self.opts.deadline * 1e3:.0f} ms")
                if now - self._last_state > self.opts.state_period:
                    self._publish_state()

    def _publish_state(self, msg: GeometricError | None = None, detail: str | None = None) -> None:
        core = self.core
        seq = msg.image_seq if msg is not None else self._last_seq
        if self._hold is not None:
            phase, text = "HOLD", self._hold
        elif core is not None:
            phase, text = core.phase, core.detail
        else:
            phase, text = PHASE_IDLE, "waiting for errors and joint states"
        self._phase_out = phase
        self._last_state = time.monotonic()
        self.node.state = phase.lower()
        self.state_pub.put(ControllerState(
            phase=phase,
            error_norm=core.error_norm if core is not None else math.nan,
            condition=core.condition if core is not None else math.nan,
            detail=detail or text,
            error_seq=-1 if seq is None else seq,
        ))
