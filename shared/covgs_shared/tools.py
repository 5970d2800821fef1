"""Small bus tools: ``covgs router``, ``covgs status``, ``covgs echo``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from covgs_shared.bus import Node, SessionArgs, add_session_args, alive, open_session, run_forever
from covgs_shared.keys import DEFAULT_ENDPOINT
from covgs_shared.messages import Status
from covgs_shared.wire import Message, WireError, decode, decode_as


def router_main(argv: list[str], prog: str = "covgs router") -> int:
    p = argparse.ArgumentParser(prog=prog, description="A zenoh router for the covgs services.")
    add_session_args(p, robot=False)
    ns = p.parse_args(argv)
    args = SessionArgs.from_namespace(ns)
    args.mode = "router"
    if not args.listen:
        args.listen = [DEFAULT_ENDPOINT]
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    node = Node("router", args, instance="main")
    node.ready(f"listening on {','.join(args.listen)}")
    logging.getLogger("covgs.router").info("zenoh router up on %s", ", ".join(args.listen))
    run_forever(node)
    return 0


def status_main(argv: list[str], prog: str = "covgs status") -> int:
    p = argparse.ArgumentParser(prog=prog, description="List live covgs services.")
    add_session_args(p, robot=False)
    p.add_argument("--wait", type=float, default=1.5, help="seconds to collect Status messages")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ns = p.parse_args(argv)
    args = SessionArgs.from_namespace(ns)
    keys = args.keys()
    session = open_session(args, timeout=3.0)
    statuses: dict[tuple[str, str], Status] = {}
    lock = threading.Lock()

    def on_status(sample: Any) -> None:
        try:
            st = decode_as(Status, sample.payload.to_bytes())
        except WireError:
            return
        with lock:
            statuses[(st.service, st.instance)] = st

    sub = session.declare_subscriber(keys.status_all(), on_status)
    try:
        live = alive(session, keys)
        time.sleep(ns.wait)
    finally:
        sub.undeclare()
        session.close()
    rows = []
    for service, instance in live:
        st = statuses.get((service, instance))
        rows.append({
            "service": service, "instance": instance,
            "state": st.state if st else "?", "detail": st.detail if st else "",
            "counters": st.counters if st else {},
        })
    if ns.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("no live services")
        return 1
    print(f"{'SERVICE':<14} {'INSTANCE':<12} {'STATE':<10} {'MALFORMED':>9}  DETAIL")
    for r in rows:
        print(f"{r['service']:<14} {r['instance']:<12} {r['state']:<10} "
              f"{int(r['counters'].get('malformed', 0)):>9}  {r['detail']}")
    return 0


def _summarise(value: Any, depth: int = 0) -> Any:
    if isinstance(value, np.ndarray):
        if value.size <= 16 and value.dtype.kind == "f":
            return np.round(value.astype(np.float64), 4).tolist()
        if value.size <= 16:
            return value.tolist()
        return f"<{value.dtype.str} {list(value.shape)}>"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _summarise(getattr(value, f.name), depth + 1) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: _summarise(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_summarise(v, depth + 1) for v in value]
    return value


def format_message(msg: Message) -> str:
    body = _summarise(msg)
    return json.dumps({"schema": type(msg).SCHEMA, **body}, default=str)


class RateMeter:
    """``ros2 topic hz``: rate over a sliding window of arrival times."""

    def __init__(self, window: int = 100) -> None:
        self.times: deque[float] = deque(maxlen=window)

    def tick(self, t: float | None = None) -> None:
        self.times.append(time.monotonic() if t is None else t)

    def stats(self) -> dict[str, float] | None:
        if len(self.times) < 2:
            return None
        dt = np.diff(np.asarray(self.times))
        return {"rate": 1.0 / float(dt.mean()), "min": float(dt.min()), "max": float(dt.max()),
                "std": float(dt.std()), "window": float(len(dt))}


def echo_main(argv: list[str], prog: str = "covgs echo") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Print decoded messages on a key expression.")
    p.add_argument("key", help="key expression, e.g. 'covgs/sim/joint_state' or 'covgs/**'")
    p.add_argument("--hz", action="store_true", help="print the message rate instead")
    p.add_argument("--count", "-n", type=int, default=0, help="stop after N messages")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds")
    add_session_args(p, robot=False)
    ns = p.parse_args(argv)
    session = open_session(SessionArgs.from_namespace(ns))
    done = threading.Event()
    lock = threading.Lock()
    meters: dict[str, RateMeter] = {}
    state = {"n": 0, "malformed": 0}

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            msg = decode(sample.payload.to_bytes())
        except WireError as e:
            with lock:
                state["malformed"] += 1
            print(f"# {key}: malformed payload dropped: {e}", file=sys.stderr, flush=True)
            return
        with lock:
            state["n"] += 1
            if ns.hz:
                meters.setdefault(key, RateMeter()).tick()
            else:
                print(f"{key}: {format_message(msg)}", flush=True)
            if ns.count and state["n"] >= ns.count:
                done.set()

    sub = session.declare_subscriber(ns.key, on_sample)
    start = time.monotonic()
    try:
        while not done.wait(1.0 if ns.hz else 0.1):
            if ns.hz:
                with lock:
                    for key, m in sorted(meters.items()):
                        s = m.stats()
                        if s:
                            print(f"{key}: average rate: {s['rate']:.3f}\n"
                                  f"\tmin: {s['min']:.3f}s max: {s['max']:.3f}s "
                                  f"std dev: {s['std']:.5f}s window: {int(s['window'])}", flush=True)
            if ns.duration and time.monotonic() - start >= ns.duration:
                break
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
        session.close()
    return 0
