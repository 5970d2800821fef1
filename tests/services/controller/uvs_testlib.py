"""Helpers of the controller tests: child processes that are always cleaned up, a bus watcher
that records what the controller says and does, and starters for the fake plant and the
controller."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh
from covgs_shared.bus import SessionArgs, alive, open_session
from covgs_shared.messages import ControllerState, JointCommand, JointState, Status
from covgs_shared.wire import decode_as

from tests.conftest import covgs_cmd, wait_until

HERE = Path(__file__).resolve().parent
FAKE_PLANT = HERE / "fake_plant.py"


class Procs:
    """Child processes in their own process groups; teardown stops every one it started."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: dict[str, Path] = {}

    def start(self, name: str, argv: list[str], tmp: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        log = tmp / f"{name}.log"
        self.logs[name] = log
        p = subprocess.Popen(argv, stdout=log.open("wb"), stderr=subprocess.STDOUT,
                             start_new_session=True, env=env or dict(os.environ))
        self.procs[name] = p
        return p

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs[name]
        if p.poll() is None:
            os.killpg(p.pid, sig)
            p.wait(10)

    def log(self, name: str) -> str:
        return self.logs[name].read_text(errors="replace") if name in self.logs else ""

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        for p in self.procs.values():
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


class Watch:
    """A client session recording ControllerState and JointCommand, and talking to the fake plant."""

    def __init__(self, args: SessionArgs) -> None:
        self.args = args
        self.keys = args.keys()
        self.session = open_session(args)
        self.lock = threading.Lock()
        self.states: list[ControllerState] = []
        self.commands: list[JointCommand] = []
        self.joint_states: list[JointState] = []
        self.js_times: list[float] = []  # monotonic receipt time of each joint state
        self.statuses: dict[str, Status] = {}  # controller instance -> its newest Status
        self._subs = [
            self.session.declare_subscriber(self.keys.controller_state, self._on(ControllerState, self.states)),
            self.session.declare_subscriber(self.keys.cmd_joint_velocity, self._on(JointCommand, self.commands)),
            self.session.declare_subscriber(self.keys.joint_state, self._on_js),
            self.session.declare_subscriber(f"{self.keys.root}/status/controller/*", self._on_status),
        ]

    def _on(self, cls, into):
        def cb(sample: zenoh.Sample) -> None:
            msg = decode_as(cls, sample.payload.to_bytes())
            with self.lock:
                into.append(msg)
        return cb

    def _on_js(self, sample: zenoh.Sample) -> None:
        msg = decode_as(JointState, sample.payload.to_bytes())
        with self.lock:
            self.joint_states.append(msg)
            self.js_times.append(time.monotonic())

    def _on_status(self, sample: zenoh.Sample) -> None:
        msg = decode_as(Status, sample.payload.to_bytes())
        with self.lock:
            self.statuses[msg.instance] = msg

    def counters(self, instance: str = "controller") -> dict[str, float]:
        with self.lock:
            st = self.statuses.get(instance)
            return dict(st.counters) if st else {}

    def phase(self) -> str | None:
        with self.lock:
            return self.states[-1].phase if self.states else None

    def last_state(self) -> ControllerState | None:
        with self.lock:
            return self.states[-1] if self.states else None

    def last_command(self) -> JointCommand | None:
        with self.lock:
            return self.commands[-1] if self.commands else None

    def n_commands(self) -> int:
        with self.lock:
            return len(self.commands)

    def alive(self, service: str) -> list[tuple[str, str]]:
        return alive(self.session, self.keys, service, timeout=0.5)

    def ctl(self, word: str) -> None:
        self.session.put(f"{self.keys.root}/fakeplant/ctl", word.encode())

    def plant_stats(self) -> dict:
        for reply in self.session.get(f"{self.keys.root}/fakeplant/stats", timeout=2.0):
            if reply.ok is not None:
                return dict(json.loads(reply.ok.payload.to_bytes()))
        raise AssertionError("fake plant did not answer stats")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def fake_plant_cmd(args: SessionArgs, *extra: str) -> list[str]:
    return [sys.executable, str(FAKE_PLANT), *extra, *args.to_argv()]


def start_plant(procs: Procs, router, tmp: Path, *extra: str) -> None:
    args = router.args()
    procs.start("plant", fake_plant_cmd(args, *extra), tmp, env=router.env())
    w = Watch(args)
    try:
        wait_until(lambda: w.alive("fakeplant"), timeout=20, what=f"fake plant ({procs.log('plant')})")
    finally:
        w.close()


def start_controller(procs: Procs, router, tmp: Path, watch: Watch, *extra: str,
                     name: str = "controller") -> None:
    argv = covgs_cmd("controller", "--instance", name, *extra, *router.args().to_argv())
    procs.start(name, argv, tmp, env=router.env())
    wait_until(lambda: ("controller", name) in watch.alive("controller"), timeout=30,
               what=f"controller token ({procs.log(name)[-2000:]})")
