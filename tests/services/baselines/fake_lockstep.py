"""A tiny lockstep plant for the baseline service tests: integrates commanded joint velocities
and publishes JointState, then one small Image per camera (same frame_id and stamp).

One frame per command (lockstep); the first frame on ``<root>/fakeplant/ctl`` = ``kick``;
``reset`` republishes the current state as a new frame with the same stamp (as the sim's
``sim/reset`` does), after moving the arm back to its start. ``<root>/fakeplant/stats`` answers
JSON: frames, commands, doubles (commands for a frame that already had one), q, last command.
Answers ``describe`` (lockstep clock, cameras left/right, speed limits).

Run: ``python tests/services/baselines/fake_lockstep.py --q0 0,0,0,0,0,0,0 <session flags>``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading

import numpy as np
import zenoh
from covgs_shared.bus import Node, SessionArgs, add_session_args
from covgs_shared.messages import CameraInfo, Image, JointCommand, JointState, RobotDescription
from covgs_shared.procs import StopSignal

N = 7
NAMES = [f"j{i}" for i in range(N)]
VMAX = np.full(N, 1.5)
W, H = 32, 24
K = np.array([[30.0, 0.0, W / 2], [0.0, 30.0, H / 2], [0.0, 0.0, 1.0]])
CAMERAS = ("left", "right")


class Plant:
    def __init__(self, args: SessionArgs, q0: np.ndarray, period: float) -> None:
        self.q0 = q0.copy()
        self.q = q0.copy()
        self.period = period
        self.node = Node("fakeplant", args)
        k = self.node.keys
        self.keys = k
        self.lock = threading.Lock()
        self.t = 1.0
        self.frame = 0
        self.commands = 0
        self.doubles = 0
        self.answered = -1
        self.cmd = np.zeros(N)
        self.stop = threading.Event()
        self.js_pub = self.node.publisher(k.joint_state, JointState, express=True)
        self.img_pub = {c: self.node.publisher(k.image(c), Image) for c in CAMERAS}
        self.node.subscribe(k.cmd_joint_velocity, JointCommand, self._on_cmd)
        self.node.queryable(k.describe, self._on_describe)
        self.node.session.declare_subscriber(f"{k.root}/fakeplant/ctl", self._on_ctl)
        self.node.queryable(f"{k.root}/fakeplant/stats", self._on_stats)

    def _on_describe(self, query: zenoh.Query) -> None:
        cams = [CameraInfo(name=c, width=W, height=H, K=K) for c in CAMERAS]
        desc = RobotDescription(robot=self.keys.robot, joint_names=NAMES, lower=np.full(N, -3.0),
                                upper=np.full(N, 3.0), max_velocity=VMAX, cameras=cams,
                                command_ttl_max=1.0, clock="lockstep")
        query.reply(self.keys.describe, desc.encode())

    def _on_stats(self, query: zenoh.Query) -> None:
        with self.lock:
            body = {"frames": self.frame, "commands": self.commands, "doubles": self.doubles,
                    "q": self.q.tolist(), "cmd": self.cmd.tolist()}
        query.reply(query.key_expr, json.dumps(body).encode())

    def _on_ctl(self, sample: zenoh.Sample) -> None:
        word = sample.payload.to_bytes().decode()
        with self.lock:
            if word == "kick":
                self._publish()
            elif word == "reset":
                self.q = self.q0.copy()
                self._publish()

    def _on_cmd(self, cmd: JointCommand, key: str) -> None:
        v = np.zeros(N)
        for name, x in zip(cmd.names or NAMES, cmd.velocities, strict=True):
            v[NAMES.index(name)] = x
        with self.lock:
            self.commands += 1
            if self.answered == self.frame - 1:
                self.doubles += 1
            self.answered = self.frame - 1
            ratio = float(np.max(np.abs(v) / VMAX))
            self.cmd = v / ratio if ratio > 1 else v
            self.q = self.q + self.cmd * min(cmd.ttl, self.period)
            self.t += self.period
            self._publish()

    def _publish(self) -> None:
        self.js_pub.put(JointState(names=NAMES, positions=self.q, velocities=self.cmd, stamp=self.t))
        # the picture encodes q a little (a bar whose length follows joint 0): enough to be an image
        for i, c in enumerate(CAMERAS):
            img = np.full((H, W, 3), 40 + 60 * i, np.uint8)
            n = int(np.clip((self.q[0] + 1.5) / 3.0 * W, 0, W))
            img[H // 2 - 2:H // 2 + 2, :n] = 230
            self.img_pub[c].put(Image(camera=c, width=W, height=H, encoding="rgb8", data=img, K=K,
                                      frame_id=self.frame, stamp=self.t))
        self.frame += 1


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--q0", default=",".join(["0"] * N))
    p.add_argument("--period", type=float, default=0.1)
    add_session_args(p)
    ns = p.parse_args(argv)
    plant = Plant(SessionArgs.from_namespace(ns), np.array([float(x) for x in ns.q0.split(",")]), ns.period)
    StopSignal(plant.stop.set)  # not set() in a handler: that can deadlock (covgs_shared.procs)
    plant.node.ready("lockstep")
    plant.stop.wait()
    plant.node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
