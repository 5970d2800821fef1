"""A small reference robot bridge for the conformance tests: what shared/BRIDGE.md asks, no more.

It integrates commanded joint velocities, honours the command ttl (and the liveliness of the
commanding controller), publishes joint states and one synthetic camera, and answers describe.
``--fault`` makes it deliberately break one rule, so that the suite can be shown to catch it.

Run: ``python tests/shared/reference_bridge.py --robot R [--fault F] <session flags>``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import numpy as np
import zenoh
from covgs_shared.bus import Node, SessionArgs, add_session_args
from covgs_shared.messages import CameraInfo, Image, JointCommand, JointState, RobotDescription
from covgs_shared.procs import StopSignal

FAULTS = ("none", "ignore-ttl", "slow", "bad-describe", "ignore-controller", "obey-late",
          "undeclared-dist")

JOINTS = ["j1", "j2", "j3"]
LOWER = np.array([-2.0, -2.0, -2.0])
UPPER = np.array([2.0, 2.0, 2.0])
MAX_VEL = np.array([1.0, 1.0, 1.0])
TTL_MAX = 2.0
W, H = 64, 48
K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])  # a raw camera: its images carry this


class ReferenceBridge:
    def __init__(self, args: SessionArgs, fault: str = "none", rate: float = 100.0,
                 camera_rate: float = 10.0) -> None:
        self.fault = fault
        self.rate = 20.0 if fault == "slow" else rate
        self.camera_rate = camera_rate
        self.node = Node("reference_bridge", args)
        self.keys = self.node.keys
        self._lock = threading.Lock()
        self.q = np.zeros(len(JOINTS))
        self._cmd = np.zeros(len(JOINTS))
        self._expiry = 0.0
        self._source = ""
        self._lost: set[str] = set()  # controllers whose token went: their late commands are void
        self._stop = threading.Event()
        self.desc = RobotDescription(
            robot=self.keys.robot, joint_names=JOINTS, lower=LOWER, upper=UPPER,
            max_velocity=MAX_VEL, joint_state_rate_hz=rate, command_ttl_max=TTL_MAX,
            cameras=[CameraInfo(name="cam0", width=W, height=H,
                                K=K * (1.1 if fault == "bad-describe" else 1.0),
                                dist=DIST, rate_hz=camera_rate)])
        self.js_pub = self.node.publisher(self.keys.joint_state, JointState)
        self.img_pub = self.node.publisher(self.keys.image("cam0"), Image)
        self.node.subscribe(self.keys.cmd_joint_velocity, JointCommand, self._on_command)
        self.node.queryable(self.keys.describe, self._on_describe)
        self._lv = self.node.session.liveliness().declare_subscriber(
            self.keys.alive_all("controller"), self._on_controller_token)
        self._threads = [threading.Thread(target=self._joint_loop, daemon=True),
                         threading.Thread(target=self._camera_loop, daemon=True)]

    def _on_describe(self, query: zenoh.Query) -> None:
        query.reply(self.keys.describe, self.desc.encode())

    def _on_command(self, cmd: JointCommand, key: str) -> None:
        names = cmd.names or JOINTS
        now = time.time()
        # BRIDGE.md: valid until min(stamp, receipt) + min(ttl, command_ttl_max)
        expiry = min(cmd.stamp, now) + min(cmd.ttl, TTL_MAX)
        if (len(names) != cmd.velocities.shape[0] or set(names) - set(JOINTS)
                or not np.all(np.isfinite(cmd.velocities)) or expiry <= now
                or (cmd.source and cmd.source in self._lost)):
            self.node.counters.inc("commands.rejected")
            return
        v = np.zeros(len(JOINTS))
        for name, value in zip(names, cmd.velocities, strict=True):
            v[JOINTS.index(name)] = value
        with self._lock:
            self._cmd = np.clip(v, -MAX_VEL, MAX_VEL)
            self._expiry = expiry
            self._source = cmd.source

    def _on_controller_token(self, sample: zenoh.Sample) -> None:
        if self.fault == "ignore-controller":
            return
        _, instance = self.keys.parse_alive(str(sample.key_expr))
        with self._lock:
            if sample.kind != zenoh.SampleKind.DELETE:
                self._lost.discard(instance)
            elif instance:
                # BRIDGE.md rule 5: a command can arrive after its sender's token is deleted
                if self.fault != "obey-late":
                    self._lost.add(instance)
                if instance == self._source:
                    self._expiry = 0.0

    def _joint_loop(self) -> None:
        period = 1.0 / self.rate
        t_next = time.monotonic()
        last = t_next
        while not self._stop.is_set():
            now = time.monotonic()
            dt, last = now - last, now
            with self._lock:
                live = self.fault == "ignore-ttl" or time.time() < self._expiry
                v = self._cmd.copy() if live else np.zeros(len(JOINTS))
            q = np.clip(self.q + v * dt, LOWER, UPPER)
            v = np.where((q <= LOWER) | (q >= UPPER), 0.0, v)
            self.q = q
            self.js_pub.put(JointState(names=JOINTS, positions=q, velocities=v))
            t_next += period
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    def _camera_loop(self) -> None:
        n = 0
        while not self._stop.wait(1.0 / self.camera_rate):
            img = np.full((H, W, 3), n % 256, dtype=np.uint8)
            self.img_pub.put(Image(camera="cam0", width=W, height=H, encoding="rgb8", data=img,
                                   K=K, frame_id=n,
                                   dist=None if self.fault == "undeclared-dist" else DIST))
            n += 1

    def start(self) -> None:
        for t in self._threads:
            t.start()
        self.node.ready(f"fault={self.fault}")

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.node.close()


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--fault", choices=FAULTS, default="none")
    add_session_args(p)
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    bridge = ReferenceBridge(SessionArgs.from_namespace(ns), fault=ns.fault)
    bridge.start()
    stop = threading.Event()
    # not stop.set() in a handler of our own: that can deadlock (covgs_shared.procs)
    StopSignal(stop.set)
    while not stop.wait(0.2):
        pass
    bridge.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
