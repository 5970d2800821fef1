"""Real Zenoh sessions between real processes on TCP loopback."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from covgs_shared import messages as m
from covgs_shared.bus import Node, alive, open_session, wait_alive
from covgs_shared.wire import Message, decode, decode_as, encode

from ..conftest import wait_until
from .samples import assert_same, samples

PEER = str(Path(__file__).with_name("echo_peer.py"))


def start_peer(router, schema: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, PEER, schema, *router.args().to_argv()],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
    )


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class Inbox:
    def __init__(self, session, key: str) -> None:
        self.items: list[tuple[str, Message]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), decode(sample.payload.to_bytes())))

    def of(self, suffix: str) -> list[Message]:
        with self._lock:
            return [msg for key, msg in self.items if key.endswith(suffix)]


def test_every_message_type_round_trips_between_processes(router):
    peer = start_peer(router, "any")
    try:
        with Node("tester", router.args()) as node:
            assert wait_alive(node.session, node.keys, "echo", timeout=20)
            inbox = Inbox(node.session, f"{router.root}/out/**")
            sent = samples()
            for i, msg in enumerate(sent):
                node.session.put(f"{router.root}/in/{i}", encode(msg))
            wait_until(lambda: all(inbox.of(f"/out/{i}") for i in range(len(sent))),
                       timeout=10, what="every echo")
            for i, msg in enumerate(sent):
                assert_same(inbox.of(f"/out/{i}")[0], msg)
    finally:
        stop(peer)


def test_malformed_payloads_are_counted_and_dropped_while_good_ones_flow(router):
    peer = start_peer(router, m.JointState.SCHEMA)
    good = m.JointState(names=["a", "b"], positions=np.array([1.0, 2.0]), velocities=np.zeros(2))
    raw = msgpack.unpackb(encode(good))
    truncated = dict(raw, positions={**raw["positions"], "data": raw["positions"]["data"][:-3]})
    missing = {k: v for k, v in raw.items() if k != "velocities"}
    bad = [
        np.random.default_rng(1).bytes(64),
        encode(m.EmergencyStop(engaged=True)),  # a valid message of the wrong schema
        msgpack.packb(dict(raw, schema="covgs.JointState/7")),
        msgpack.packb(missing),
        msgpack.packb(truncated),
    ]
    statuses: list[m.Status] = []
    try:
        with Node("tester", router.args()) as node:
            assert wait_alive(node.session, node.keys, "echo", timeout=20)
            node.session.declare_subscriber(
                node.keys.status("echo", "peer"),
                lambda s: statuses.append(decode_as(m.Status, s.payload.to_bytes())),
            )
            inbox = Inbox(node.session, f"{router.root}/out/**")
            for round_ in range(2):
                for j, payload in enumerate(bad):
                    node.session.put(f"{router.root}/in/bad{round_}{j}", payload)
                node.session.put(f"{router.root}/in/good{round_}", encode(good))
            wait_until(lambda: inbox.of("/out/good1"), timeout=10, what="the good message after bad ones")
            assert_same(inbox.of("/out/good0")[0], good)
            assert not [k for k, _ in inbox.items if "/bad" in k]
            last = wait_until(
                lambda: next((s for s in reversed(statuses) if s.counters.get("malformed") == 10), None),
                timeout=10, what="malformed=10 in the peer's Status",
            )
            assert last.counters["malformed.not_msgpack"] == 2
            assert last.counters["malformed.unknown_schema"] == 4
            assert last.counters["malformed.missing_field"] == 2
            assert last.counters["malformed.bad_array"] == 2
            assert last.counters["sub.JointState"] == 2
            assert peer.poll() is None, "the subscriber must survive bad input"
    finally:
        stop(peer)


def test_liveliness_token_comes_and_goes_with_the_process(router):
    peer = start_peer(router, "any")
    session = open_session(router.args())
    try:
        keys = router.args().keys()
        assert wait_alive(session, keys, "echo", timeout=20)
        assert ("echo", "peer") in alive(session, keys)
        peer.kill()
        peer.wait()
        wait_until(lambda: not alive(session, keys, "echo"), timeout=15, what="token to disappear")
    finally:
        session.close()
        if peer.poll() is None:
            stop(peer)


def test_typed_publisher_numbers_messages_and_refuses_other_types(router):
    with Node("tester", router.args()) as node:
        got: list[m.EmergencyStop] = []
        node.subscribe(node.keys.estop, m.EmergencyStop, lambda msg, key: got.append(msg))
        pub = node.publisher(node.keys.estop, m.EmergencyStop)
        wait_until(lambda: (pub.put(m.EmergencyStop(engaged=True)), len(got) >= 3)[1], timeout=10,
                   what="three estops")
        seqs = [g.seq for g in got]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert all(g.stamp > 0 for g in got)
        with pytest.raises(TypeError):
            pub.put(m.Status(service="x", instance="y", state="z"))  # type: ignore[arg-type]
