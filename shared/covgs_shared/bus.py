"""Zenoh session helpers: the shared command-line flags, a service ``Node``, typed pub/sub.

Session flags follow zenoh-python's own examples::

    --mode {peer,client,router}  --connect ENDPOINT...  --listen ENDPOINT...
    --no-multicast-scouting      --config FILE (or the ZENOH_CONFIG variable)

With no flags a service is a *client* of the router at :data:`keys.DEFAULT_ENDPOINT`
(``covgs router`` serves it; ``compose/sim.yaml`` starts one), so any Zenoh client that connects
there sees every stream.

A :class:`Node` owns one session, holds the liveliness token ``covgs/alive/<service>/<id>``,
publishes its :class:`~covgs_shared.messages.Status` once a second, and wraps subscribers so
that a malformed payload is counted, logged and dropped: it never reaches user code and never
kills the service.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import zenoh

from covgs_shared import keys as keys_mod
from covgs_shared.messages import Status
from covgs_shared.wire import Message, WireError, decode_as, encode

log = logging.getLogger("covgs.bus")

M = TypeVar("M", bound=Message)


# ---------------------------------------------------------------------------- config


@dataclass
class SessionArgs:
    """What the shared flags say; see :func:`add_session_args`."""

    mode: str = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    no_multicast_scouting: bool = False
    config: str | None = None
    root: str | None = None
    robot: str | None = None

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> SessionArgs:
        return cls(
            mode=ns.mode,
            connect=list(ns.connect or []),
            listen=list(ns.listen or []),
            no_multicast_scouting=ns.no_multicast_scouting,
            config=ns.config,
            root=ns.root,
            robot=getattr(ns, "robot", None),
        )

    def to_argv(self) -> list[str]:
        """Flags that reproduce these arguments in a child process."""
        argv = ["--mode", self.mode]
        for e in self.connect:
            argv += ["--connect", e]
        for e in self.listen:
            argv += ["--listen", e]
        if self.no_multicast_scouting:
            argv.append("--no-multicast-scouting")
        if self.config:
            argv += ["--config", self.config]
        if self.root:
            argv += ["--root", self.root]
        if self.robot:
            argv += ["--robot", self.robot]
        return argv

    def keys(self) -> keys_mod.Keys:
        return keys_mod.Keys.from_env(robot=self.robot, root=self.root)


def add_session_args(parser: argparse.ArgumentParser, robot: bool = True) -> None:
    g = parser.add_argument_group("zenoh session")
    g.add_argument(
        "--mode", choices=("peer", "client", "router"), default="client",
        help="zenoh session mode (default: client of the router at --connect)",
    )
    g.add_argument(
        "--connect", "-e", action="append", metavar="ENDPOINT",
        help=f"endpoint to connect to (default {keys_mod.DEFAULT_ENDPOINT} for clients)",
    )
    g.add_argument("--listen", "-l", action="append", metavar="ENDPOINT", help="endpoint to listen on")
    g.add_argument(
        "--no-multicast-scouting", action="store_true", default=False,
        help="disable multicast scouting (find peers only through --connect)",
    )
    g.add_argument("--config", "-c", default=None, help="zenoh JSON5 config file (or $ZENOH_CONFIG)")
    g.add_argument("--root", default=None, help="key root of this deployment (default $COVGS_ROOT or covgs)")
    if robot:
        g.add_argument("--robot", default=None, help="robot name in keys (default $COVGS_ROBOT or sim)")


def make_config(args: SessionArgs) -> zenoh.Config:
    """Build a zenoh config: the file (``--config`` or ``$ZENOH_CONFIG``), then the flags."""
    path = args.config or os.environ.get("ZENOH_CONFIG")
    conf = zenoh.Config.from_file(path) if path else zenoh.Config()
    conf.insert_json5("mode", f'"{args.mode}"')
    connect = list(args.connect)
    if not connect and not path and args.mode == "client":
        connect = [keys_mod.DEFAULT_ENDPOINT]
    if connect:
        conf.insert_json5("connect/endpoints", _json_list(connect))
    if args.listen:
        conf.insert_json5("listen/endpoints", _json_list(args.listen))
    if args.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _json_list(items: Sequence[str]) -> str:
    return "[" + ",".join(f'"{i}"' for i in items) + "]"


def open_session(args: SessionArgs, timeout: float = 15.0) -> zenoh.Session:
    """Open a session, retrying while the router is not up yet (clients fail fast otherwise)."""
    deadline = time.monotonic() + timeout
    delay = 0.05
    while True:
        try:
            return zenoh.open(make_config(args))
        except zenoh.ZError as e:
            if time.monotonic() >= deadline:
                raise ConnectionError(
                    f"cannot open a zenoh session ({args.mode}, connect={args.connect or 'default'}): {e}"
                ) from e
            time.sleep(delay)
            delay = min(delay * 2, 0.5)


# ---------------------------------------------------------------------------- pub/sub


class Counters:
    """Thread-safe named counters, reported in Status messages."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: dict[str, float] = {}

    def inc(self, name: str, by: float = 1.0) -> None:
        with self._lock:
            self._c[name] = self._c.get(name, 0.0) + by

    def set(self, name: str, value: float) -> None:
        with self._lock:
            self._c[name] = value

    def get(self, name: str) -> float:
        with self._lock:
            return self._c.get(name, 0.0)

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            return dict(self._c)


class TypedPublisher(Generic[M]):
    """Publishes messages of one type; fills ``seq`` (and ``stamp`` when left at 0)."""

    def __init__(self, session: zenoh.Session, key: str, cls: type[M], counters: Counters,
                 express: bool = False, block: bool = False) -> None:
        self.key = key
        self.cls = cls
        self._counters = counters
        # DROP: a stream's newest sample matters, not every one; BLOCK for streams whose every
        # sample is wanted (two large images in a row otherwise lose the second one when the
        # queue is full)
        self._pub = session.declare_publisher(
            key,
            congestion_control=(zenoh.CongestionControl.BLOCK if block
                                else zenoh.CongestionControl.DROP),
            express=express,
        )
        self._seq = 0
        self._lock = threading.Lock()

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.cls):
            raise TypeError(f"{self.key} carries {self.cls.__name__}, not {type(msg).__name__}")
        with self._lock:
            msg.seq = self._seq
            self._seq += 1
        if msg.stamp == 0.0:
            msg.stamp = time.time()
        self._pub.put(encode(msg))
        self._counters.inc(f"pub.{self.cls.__name__}")

    def undeclare(self) -> None:
        self._pub.undeclare()


class TypedSubscriber(Generic[M]):
    """Decodes each sample as ``cls`` and hands it to ``callback(msg, key)``.

    A payload that does not decode is counted in ``malformed`` (and per reason), logged (rate
    limited) and dropped. An exception in the callback is counted in ``callback_errors``.
    """

    def __init__(self, session: zenoh.Session, key: str, cls: type[M],
                 callback: Callable[[M, str], None], counters: Counters) -> None:
        self.key = key
        self.cls = cls
        self.received = 0
        self.malformed = 0
        self.callback_errors = 0
        self._callback = callback
        self._counters = counters
        self._last_log = 0.0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = decode_as(self.cls, sample.payload.to_bytes())
        except WireError as e:
            self.malformed += 1
            self._counters.inc("malformed")
            self._counters.inc(f"malformed.{e.reason}")
            self._log_rate_limited(f"dropped malformed payload on {key}: {e}")
            return
        self.received += 1
        self._counters.inc(f"sub.{self.cls.__name__}")
        try:
            self._callback(msg, key)
        except Exception:  # a bad message must not kill the subscriber thread
            self.callback_errors += 1
            self._counters.inc("callback_errors")
            log.exception("callback for %s failed", key)

    def _log_rate_limited(self, text: str) -> None:
        now = time.monotonic()
        if now - self._last_log > 1.0:
            self._last_log = now
            log.warning("%s (%d malformed so far)", text, self.malformed)

    def undeclare(self) -> None:
        self._sub.undeclare()


class LatestSlot(Generic[M]):
    """Keeps only the newest message; counts how many were overwritten before being taken.

    A subscriber callback calls :meth:`put`; a worker calls :meth:`take`, which blocks until
    there is something new. This is how a slow consumer stays current instead of queuing.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: tuple[M, str] | None = None
        self.dropped = 0

    def put(self, msg: M, key: str = "") -> None:
        with self._cond:
            if self._item is not None:
                self.dropped += 1
            self._item = (msg, key)
            self._cond.notify()

    def take(self, timeout: float | None = None) -> tuple[M, str] | None:
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item


# ---------------------------------------------------------------------------- node


class Node:
    """One running service on the bus: session, liveliness token, status heartbeat."""

    def __init__(self, service: str, args: SessionArgs | None = None, instance: str | None = None,
                 status_period: float = 1.0) -> None:
        self.args = args or SessionArgs()
        self.keys = self.args.keys()
        self.service = keys_mod.check_chunk(service, "service")
        self.instance = keys_mod.check_chunk(
            instance or os.environ.get("COVGS_INSTANCE") or uuid.uuid4().hex[:8], "instance"
        )
        self.counters = Counters()
        self.state = "starting"
        self.detail = ""
        self.session = open_session(self.args)
        self._closed = threading.Event()
        self._subs: list[Any] = []
        self._status_pub = TypedPublisher(
            self.session, self.keys.status(self.service, self.instance), Status, self.counters
        )
        self._token: Any = None
        self._status_period = status_period
        self._status_thread = threading.Thread(target=self._status_loop, daemon=True,
                                               name=f"{service}-status")
        self._status_thread.start()

    # readiness: the token goes up when the service says it is ready, not at construction
    def ready(self, detail: str = "") -> None:
        self.state = "ready"
        self.detail = detail
        if self._token is None:
            self._token = self.session.liveliness().declare_token(
                self.keys.alive(self.service, self.instance)
            )
        self.publish_status()

    def publisher(self, key: str, cls: type[M], express: bool = False,
                  block: bool = False) -> TypedPublisher[M]:
        return TypedPublisher(self.session, key, cls, self.counters, express=express, block=block)

    def subscribe(self, key: str, cls: type[M], callback: Callable[[M, str], None]) -> TypedSubscriber[M]:
        sub = TypedSubscriber(self.session, key, cls, callback, self.counters)
        self._subs.append(sub)
        return sub

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> Any:
        def safe(query: zenoh.Query) -> None:
            try:
                handler(query)
            except Exception as e:
                self.counters.inc("query_errors")
                log.exception("queryable %s failed", key)
                query.reply_err(str(e).encode())

        q = self.session.declare_queryable(key, safe)
        self._subs.append(q)
        return q

    def query(self, key: str, cls: type[M], timeout: float = 2.0) -> list[M]:
        return query(self.session, key, cls, timeout)

    def publish_status(self) -> None:
        self._status_pub.put(Status(service=self.service, instance=self.instance, state=self.state,
                                    detail=self.detail, counters=self.counters.snapshot()))

    def _status_loop(self) -> None:
        while not self._closed.wait(self._status_period):
            try:
                self.publish_status()
            except Exception:  # the session may be closing under us
                if not self._closed.is_set():
                    log.exception("status publication failed")

    def wait_closed(self, timeout: float | None = None) -> bool:
        return self._closed.wait(timeout)

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._status_thread.join(timeout=2.0)
        try:
            if self._token is not None:
                self._token.undeclare()
            self.session.close()
        except zenoh.ZError:
            pass

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def query(session: zenoh.Session, key: str, cls: type[M], timeout: float = 2.0) -> list[M]:
    """Query ``key`` and decode every good reply as ``cls`` (bad replies are logged, skipped)."""
    out: list[M] = []
    for reply in session.get(key, timeout=timeout):
        if reply.ok is None:
            continue
        try:
            out.append(decode_as(cls, reply.ok.payload.to_bytes()))
        except WireError as e:
            log.warning("bad reply on %s: %s", key, e)
    return out


def alive(session: zenoh.Session, keys: keys_mod.Keys, service: str | None = None,
          timeout: float = 1.0) -> list[tuple[str, str]]:
    """(service, instance) of every live token, optionally of one service."""
    out = []
    for reply in session.liveliness().get(keys.alive_all(service), timeout=timeout):
        if reply.ok is not None:
            out.append(keys.parse_alive(str(reply.ok.key_expr)))
    return sorted(out)


def wait_alive(session: zenoh.Session, keys: keys_mod.Keys, service: str, timeout: float = 30.0,
               poll: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if alive(session, keys, service, timeout=min(1.0, poll * 5)):
            return True
        time.sleep(poll)
    return False


def run_forever(node: Node, stop: threading.Event | None = None,
                before_close: Callable[[], None] | None = None) -> None:
    """Block until SIGINT/SIGTERM (or ``stop``), call ``before_close``, then close the node."""
    from covgs_shared.procs import StopSignal

    ev = stop or threading.Event()
    stop_signal = StopSignal(ev.set)
    try:
        while not ev.wait(0.2):
            pass
    finally:
        stop_signal.close()
        try:
            if before_close is not None:
                before_close()
        finally:
            node.close()


def iter_samples(session: zenoh.Session, key: str, cls: type[M]) -> Iterator[M]:
    """Blocking iterator over decoded messages (malformed ones skipped); for scripts."""
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(256))
    try:
        for sample in sub:
            try:
                yield decode_as(cls, sample.payload.to_bytes())
            except WireError as e:
                log.warning("skipped malformed sample on %s: %s", key, e)
    finally:
        sub.undeclare()
