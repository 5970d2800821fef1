"""`covgs echo`, `covgs echo --hz` and `covgs status` as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
from covgs_shared.bus import Node, wait_alive
from covgs_shared.messages import JointState

from ..conftest import covgs_cmd

PEER = str(Path(__file__).with_name("echo_peer.py"))


def publish_until(node: Node, stop: threading.Event, hz: float = 50.0) -> threading.Thread:
    pub = node.publisher(node.keys.joint_state, JointState)

    def loop() -> None:
        while not stop.wait(1.0 / hz):
            pub.put(JointState(names=["a"], positions=np.array([0.5]), velocities=np.zeros(1)))

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def test_echo_prints_decoded_messages(router):
    stop = threading.Event()
    with Node("tester", router.args()) as node:
        t = publish_until(node, stop)
        try:
            out = subprocess.run(
                covgs_cmd("echo", node.keys.joint_state, "--count", "3", *router.args().to_argv()),
                capture_output=True, text=True, timeout=30,
            )
        finally:
            stop.set()
            t.join()
    lines = [line for line in out.stdout.splitlines() if line.startswith(node.keys.joint_state)]
    assert len(lines) == 3, out.stdout + out.stderr
    body = json.loads(lines[0].split(": ", 1)[1])
    assert body["schema"] == "covgs.JointState/1" and body["positions"] == [0.5]


def test_echo_hz_reports_the_rate(router):
    stop = threading.Event()
    with Node("tester", router.args()) as node:
        t = publish_until(node, stop, hz=40.0)
        try:
            out = subprocess.run(
                covgs_cmd("echo", node.keys.joint_state, "--hz", "--duration", "2.5",
                          *router.args().to_argv()),
                capture_output=True, text=True, timeout=30,
            )
        finally:
            stop.set()
            t.join()
    rates = [float(line.split("average rate: ")[1]) for line in out.stdout.splitlines()
             if "average rate" in line]
    assert rates, out.stdout + out.stderr
    assert 20.0 < rates[-1] < 45.0


def test_status_lists_live_services_with_counters(router):
    peer = subprocess.Popen([sys.executable, PEER, "any", *router.args().to_argv()],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with Node("tester", router.args()) as node:
            assert wait_alive(node.session, node.keys, "echo", timeout=20)
        out = subprocess.run(covgs_cmd("status", "--json", *router.args().to_argv()),
                             capture_output=True, text=True, timeout=30)
        rows = json.loads(out.stdout)
        echo = [r for r in rows if r["service"] == "echo"]
        assert echo and echo[0]["instance"] == "peer" and echo[0]["state"] == "ready"
        assert "malformed" not in echo[0]["counters"] or echo[0]["counters"]["malformed"] == 0
    finally:
        peer.terminate()
        peer.wait(10)


def test_status_without_a_router_says_so_instead_of_a_traceback():
    out = subprocess.run(covgs_cmd("status", "--connect", "tcp/127.0.0.1:9", "--no-multicast-scouting"),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "cannot open a zenoh session" in out.stderr and "Traceback" not in out.stderr
