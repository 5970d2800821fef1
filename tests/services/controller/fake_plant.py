"""A fake plant for the controller's service tests: a known map from joints to task errors.

It plays robot and error source at once: integrates JointCommand velocities (lockstep: one
period per command; realtime: at ``--rate`` with the command's ttl honoured), publishes
JointState and then the GeometricError of that frame on the error source's key, holds the
source's liveliness token, and answers ``describe``.

The map (normalised units, n = 7 joints, m = 6 errors, two cameras of focal length F)::

    linear:     E(q) = A (q - q*)
    nonlinear:  E(q) = A sin(q - q*) + 0.5 B (q - q*)^2      (elementwise sin and square)

published as, per camera c, a point-to-point block ``F * E[3c:3c+2]`` (pixels) and a
parallel block ``E[3c+2]`` (a sine), so the controller must undo the focal length itself.

Control (``<root>/fakeplant/ctl``, utf-8 text): ``pause`` / ``resume`` the errors (joint
states go on), ``drop_token`` / ``raise_token``, ``kick`` (lockstep: publish a frame without
a command). ``<root>/fakeplant/stats`` answers JSON: frames, commands, doubles (commands for
a frame that already had one), last command, q, |E|.

Run: ``python tests/services/controller/fake_plant.py --source oracle --clock lockstep <session flags>``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import numpy as np
import zenoh
from covgs_shared.bus import Node, SessionArgs, add_session_args
from covgs_shared.messages import (
    CameraInfo,
    ConstraintBlock,
    GeometricError,
    JointCommand,
    JointState,
    RobotDescription,
)

N, M, F = 7, 6, 400.0
NAMES = [f"j{i}" for i in range(N)]
LOWER = np.full(N, -2.5)
UPPER = np.full(N, 2.5)
VMAX = np.full(N, 1.5)
K = np.array([[F, 0.0, 320.0], [0.0, F, 240.0], [0.0, 0.0, 1.0]])


def plant_map(kind: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the map; the same numbers in the plant and in the tests."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (M, N))
    B = rng.normal(0.0, 0.3, (M, N)) if kind == "nonlinear" else np.zeros((M, N))
    return A, B


def errors_of(q: np.ndarray, q_star: np.ndarray, kind: str, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    d = q - q_star
    if kind == "linear":
        return A @ d
    return A @ np.sin(d) + 0.5 * (B @ d**2)


class FakePlant:
    def __init__(self, args: SessionArgs, source: str, clock: str, kind: str, seed: int,
                 rate: float, period: float, noise: float, error_delay: float = 0.0) -> None:
        self.source, self.clock, self.kind = source, clock, kind
        self.A, self.B = plant_map(kind, seed)
        self.seed = seed
        self.episode = 0
        rng = np.random.default_rng(seed + 1)
        self.q_star = rng.uniform(-0.4, 0.4, N)
        self.q = self.q_star + rng.uniform(-0.35, 0.35, N)
        self.noise = noise
        self.error_delay = error_delay
        self.rng = rng
        self.rate, self.period = rate, period
        self.node = Node("fakeplant", args)
        self.keys = self.node.keys
        self.lock = threading.Lock()
        self.t = 0.0
        self.frame = 0
        self.commands = 0
        self.doubles = 0
        self.answered = -1  # last frame a command arrived for
        self.cmd = np.zeros(N)
        self.expiry = 0.0
        self.paused = False
        self.stop = threading.Event()
        self.token: zenoh.LivelinessToken | None = None
        self.js_pub = self.node.publisher(self.keys.joint_state, JointState)
        key = self.keys.perception_error if source == "perception" else self.keys.oracle_error
        self.err_pub = self.node.publisher(key, GeometricError)
        self.node.subscribe(self.keys.cmd_joint_velocity, JointCommand, self._on_cmd)
        self.node.queryable(self.keys.describe, self._on_describe)
        root = self.keys.root
        self.node.session.declare_subscriber(f"{root}/fakeplant/ctl", self._on_ctl)
        self.node.queryable(f"{root}/fakeplant/stats", self._on_stats)

    # -- bus
    def _on_describe(self, query: zenoh.Query) -> None:
        cams = [CameraInfo(name=c, width=640, height=480, K=K) for c in ("cam0", "cam1")]
        desc = RobotDescription(robot=self.keys.robot, joint_names=NAMES, lower=LOWER, upper=UPPER,
                                max_velocity=VMAX, cameras=cams, command_ttl_max=1.0,
                                clock=self.clock)
        query.reply(self.keys.describe, desc.encode())

    def _on_stats(self, query: zenoh.Query) -> None:
        with self.lock:
            e = errors_of(self.q, self.q_star, self.kind, self.A, self.B)
            body = {"frames": self.frame, "commands": self.commands, "doubles": self.doubles,
                    "cmd": self.cmd.tolist(), "q": self.q.tolist(), "error_norm": float(np.linalg.norm(e)),
                    "moving": bool(time.monotonic() < self.expiry and np.any(self.cmd != 0))}
        query.reply(query.key_expr, json.dumps(body).encode())

    def _on_ctl(self, sample: zenoh.Sample) -> None:
        word = sample.payload.to_bytes().decode()
        with self.lock:
            if word == "pause":
                self.paused = True
            elif word == "resume":
                self.paused = False
            elif word == "drop_token":
                self.drop_token()
            elif word == "raise_token":
                self.raise_token()
            elif word == "kick" and self.clock == "lockstep":
                self._publish_frame()
            elif word == "new_episode":  # a reset: a new map from joints to errors (a new grasp)
                self.episode += 1
                self.A, self.B = plant_map(self.kind, self.seed + 100 * self.episode)
                self.q_star = self.q + self.rng.uniform(-0.35, 0.35, N)

    def _on_cmd(self, cmd: JointCommand, key: str) -> None:
        v = np.zeros(N)
        for name, value in zip(cmd.names or NAMES, cmd.velocities, strict=True):
            v[NAMES.index(name)] = value
        with self.lock:
            self.commands += 1
            if self.answered == self.frame - 1:
                self.doubles += 1
            self.answered = self.frame - 1
            self.cmd = np.clip(v, -VMAX, VMAX)
            self.expiry = time.monotonic() + cmd.ttl
            if self.clock == "lockstep":
                self._advance(self.period, self.cmd)
                self._publish_frame()

    # -- plant
    def raise_token(self) -> None:
        if self.token is None:
            self.token = self.node.session.liveliness().declare_token(self.keys.alive(self.source, "fake"))

    def drop_token(self) -> None:
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    def _advance(self, dt: float, v: np.ndarray) -> None:
        self.q = np.clip(self.q + v * dt, LOWER, UPPER)
        self.t += dt

    def _publish_frame(self) -> None:
        """Joint state, then the error of the same frame (called with the lock held)."""
        stamp = self.t if self.clock == "lockstep" else time.time()
        self.js_pub.put(JointState(names=NAMES, positions=self.q, velocities=self.cmd, stamp=stamp))
        if self.paused:
            self.frame += 1
            return
        e = errors_of(self.q, self.q_star, self.kind, self.A, self.B)
        if self.noise > 0:
            e = e + self.rng.normal(0.0, self.noise, e.shape)
        blocks = []
        for c, cam in enumerate(("cam0", "cam1")):
            pp = F * e[3 * c:3 * c + 2]
            blocks.append(ConstraintBlock(name="point_to_point", kind="point_to_point", camera=cam,
                                          error=pp, pixels=np.zeros((2, 2)), scores=np.ones(1)))
            blocks.append(ConstraintBlock(name="line_to_line", kind="line_to_line", camera=cam,
                                          error=e[3 * c + 2:3 * c + 3], pixels=np.zeros((4, 2)),
                                          scores=np.ones(1)))
        msg = GeometricError(task="fake", error=GeometricError.stack(blocks), blocks=blocks,
                             image_seq=self.frame, image_stamp=stamp, source=self.source,
                             stamp=stamp, episode=self.episode)
        if self.error_delay > 0:
            threading.Timer(self.error_delay, self.err_pub.put, args=(msg,)).start()
        else:
            self.err_pub.put(msg)
        self.frame += 1

    def run(self) -> None:
        self.raise_token()
        self.node.ready(f"clock={self.clock} map={self.kind}")
        if self.clock == "lockstep":
            self.stop.wait()
            return
        dt = 1.0 / self.rate
        nxt = time.monotonic()
        while not self.stop.is_set():
            with self.lock:
                live = time.monotonic() < self.expiry
                self._advance(dt, self.cmd if live else np.zeros(N))
                if not live:
                    self.cmd = np.zeros(N)
                self._publish_frame()
            nxt += dt
            self.stop.wait(max(0.0, nxt - time.monotonic()))


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--source", choices=("perception", "oracle"), default="oracle")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--map", choices=("linear", "nonlinear"), default="linear")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--period", type=float, default=0.05)
    p.add_argument("--noise", type=float, default=0.0)
    p.add_argument("--error-delay", type=float, default=0.0,
                   help="lockstep: publish each frame's error this long after its joint state "
                        "(a slow error source)")
    add_session_args(p)
    ns = p.parse_args(argv)
    plant = FakePlant(SessionArgs.from_namespace(ns), ns.source, ns.clock, ns.map, ns.seed,
                      ns.rate, ns.period, ns.noise, ns.error_delay)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: plant.stop.set())
    plant.run()
    plant.node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
