"""``covgs up``: a process launcher for the covgs services, driven by a compose YAML file.

File format (``compose/sim.yaml`` is the default deployment)::

    root: covgs                       # key root (optional)
    zenoh:                            # how the launcher reaches the bus, to check readiness
      connect: [tcp/127.0.0.1:7447]
      no_multicast_scouting: true
    exit_with: demo                   # optional: when this service exits, stop all, return its code
    services:
      router:
        command: covgs router --listen tcp/127.0.0.1:7447 --no-multicast-scouting
      sim:
        module: covgs_sim             # run as `python -m covgs_sim`
        args: [--clock, realtime]
        env: {COVGS_ROBOT: sim}
        depends_on: [router]          # started after router's liveliness token is up
        restart: on-failure           # never | on-failure | always
        max_restarts: 5
        backoff: 0.5                  # seconds before the first restart; doubles each time
        ready: alive                  # alive (token covgs/alive/<alive_as>/*) | started
        alive_as: sim                 # service name in the token (default: the entry's name)
        ready_timeout: 60

Each service runs in its own process group; its output lines are prefixed with its name. On
Ctrl-C or SIGTERM the services stop in reverse start order: SIGINT to each group, SIGKILL
after ``grace`` seconds, so nothing is left behind. Each service gets the launcher's pid in
``COVGS_PARENT_PID``; a covgs service (``procs.StopSignal``) stops by itself when its launcher
dies without stopping it.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml

from covgs_shared.procs import PARENT_PID_ENV, StopSignal, signal_group

RESTART_POLICIES = ("never", "on-failure", "always")
READY_MODES = ("alive", "started")
_COLOURS = ["36", "33", "35", "32", "34", "31", "96", "93"]


class ComposeError(ValueError):
    """A compose file that does not validate; the message names the field."""


@dataclass
class ServiceSpec:
    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    depends_on: list[str] = field(default_factory=list)
    restart: str = "never"
    max_restarts: int = 3
    backoff: float = 0.5
    ready: str = "alive"
    alive_as: str = ""
    ready_timeout: float = 60.0
    cwd: str | None = None

    def __post_init__(self) -> None:
        where = f"services.{self.name}"
        if self.restart not in RESTART_POLICIES:
            raise ComposeError(f"{where}.restart must be one of {RESTART_POLICIES}, got {self.restart!r}")
        if self.ready not in READY_MODES:
            raise ComposeError(f"{where}.ready must be one of {READY_MODES}, got {self.ready!r}")
        if self.max_restarts < 0:
            raise ComposeError(f"{where}.max_restarts must be >= 0")
        if self.backoff < 0:
            raise ComposeError(f"{where}.backoff must be >= 0")
        if not self.argv:
            raise ComposeError(f"{where}: needs command or module")
        self.alive_as = self.alive_as or self.name


@dataclass
class ComposeSpec:
    services: list[ServiceSpec]  # in start order
    root: str | None = None
    connect: list[str] = field(default_factory=list)
    no_multicast_scouting: bool = True
    exit_with: str | None = None
    grace: float = 5.0
    path: str = ""


def _expect(obj: Any, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(obj, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ComposeError(f"{where} must be a {names}, got {type(obj).__name__}")
    return obj


def _service(name: str, raw: dict[str, Any], base_dir: Path) -> ServiceSpec:
    where = f"services.{name}"
    known = {"command", "module", "args", "env", "depends_on", "restart", "max_restarts", "backoff",
             "ready", "alive_as", "ready_timeout", "cwd"}
    unknown = set(raw) - known
    if unknown:
        raise ComposeError(f"{where}: unknown field(s) {sorted(unknown)}")
    if ("command" in raw) == ("module" in raw):
        raise ComposeError(f"{where}: give exactly one of command or module")
    if "command" in raw:
        cmd = raw["command"]
        if isinstance(cmd, str):
            argv = shlex.split(cmd)
        else:
            argv = [str(c) for c in _expect(cmd, list, f"{where}.command")]
        if argv and argv[0] == "covgs":
            # the launcher's own interpreter, so a venv need not be on PATH
            argv = [sys.executable, "-m", "covgs_shared.cli", *argv[1:]]
    else:
        argv = [sys.executable, "-u", "-m", str(_expect(raw["module"], str, f"{where}.module"))]
    args = raw.get("args", [])
    argv += [str(a) for a in _expect(args, list, f"{where}.args")]
    env = {str(k): str(v) for k, v in _expect(raw.get("env", {}), dict, f"{where}.env").items()}
    deps = [str(d) for d in _expect(raw.get("depends_on", []), list, f"{where}.depends_on")]
    cwd = raw.get("cwd")
    try:
        return ServiceSpec(
            name=name, argv=argv, env=env, depends_on=deps,
            restart=str(raw.get("restart", "never")),
            max_restarts=int(raw.get("max_restarts", 3)),
            backoff=float(raw.get("backoff", 0.5)),
            ready=str(raw.get("ready", "alive")),
            alive_as=str(raw.get("alive_as", "")),
            ready_timeout=float(raw.get("ready_timeout", 60.0)),
            cwd=str((base_dir / cwd).resolve()) if cwd else None,
        )
    except (TypeError, ValueError) as e:
        if isinstance(e, ComposeError):
            raise
        raise ComposeError(f"{where}: {e}") from e


def _order(specs: dict[str, ServiceSpec]) -> list[ServiceSpec]:
    """Dependency order (stable with respect to the file's order); rejects cycles."""
    out: list[ServiceSpec] = []
    state: dict[str, int] = {}

    def visit(name: str, chain: list[str]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            raise ComposeError(f"depends_on cycle: {' -> '.join([*chain, name])}")
        state[name] = 1
        for dep in specs[name].depends_on:
            if dep not in specs:
                raise ComposeError(f"services.{name}.depends_on names unknown service {dep!r}")
            visit(dep, [*chain, name])
        state[name] = 2
        out.append(specs[name])

    for name in specs:
        visit(name, [])
    return out


def load_compose(path: str | os.PathLike[str]) -> ComposeSpec:
    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text())
    except FileNotFoundError as e:
        raise ComposeError(f"no compose file at {p}") from e
    except yaml.YAMLError as e:
        raise ComposeError(f"{p}: not valid YAML: {e}") from e
    raw = _expect(raw, dict, "the compose file")
    services_raw = _expect(raw.get("services"), dict, "services")
    specs = {str(n): _service(str(n), _expect(s, dict, f"services.{n}"), p.parent)
             for n, s in services_raw.items()}
    z = _expect(raw.get("zenoh", {}), dict, "zenoh")
    exit_with = raw.get("exit_with")
    if exit_with is not None and exit_with not in specs:
        raise ComposeError(f"exit_with names unknown service {exit_with!r}")
    return ComposeSpec(
        services=_order(specs),
        root=raw.get("root"),
        connect=[str(e) for e in _expect(z.get("connect", []), list, "zenoh.connect")],
        no_multicast_scouting=bool(z.get("no_multicast_scouting", True)),
        exit_with=exit_with,
        grace=float(raw.get("grace", 5.0)),
        path=str(p),
    )


# ---------------------------------------------------------------------------- running


@dataclass
class Proc:
    spec: ServiceSpec
    colour: str
    popen: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    state: str = "pending"  # pending | starting | ready | exited | failed | restarting | stopped
    last_rc: int | None = None
    next_start: float = 0.0
    started_at: float = 0.0
    pump: threading.Thread | None = None


class Launcher:
    """Starts, watches, restarts and stops the services of one compose spec."""

    def __init__(self, spec: ComposeSpec, out: IO[str] | None = None,
                 ready_probe: Callable[[ServiceSpec], bool] | None = None) -> None:
        self.spec = spec
        self.out = out or sys.stdout
        self.procs = [Proc(s, _COLOURS[i % len(_COLOURS)]) for i, s in enumerate(spec.services)]
        self._by_name = {p.spec.name: p for p in self.procs}
        self._stop = threading.Event()
        self._print_lock = threading.Lock()
        self._ready_probe = ready_probe
        self._session: Any = None
        self._colour = self.out.isatty() if hasattr(self.out, "isatty") else False
        self.exit_code = 0

    # -- output
    def say(self, name: str, line: str, colour: str = "0") -> None:
        width = max(len(p.spec.name) for p in self.procs)
        tag = f"{name:<{width}} |"
        if self._colour:
            tag = f"\x1b[{colour}m{tag}\x1b[0m"
        with self._print_lock:
            self.out.write(f"{tag} {line}\n")
            self.out.flush()

    def _pump(self, proc: Proc, stream: IO[bytes]) -> None:
        for raw in iter(stream.readline, b""):
            self.say(proc.spec.name, raw.decode(errors="replace").rstrip("\n"), proc.colour)
        stream.close()

    def status_table(self) -> str:
        lines = [f"{'SERVICE':<14} {'STATE':<11} {'PID':>7} {'RESTARTS':>8} {'LAST RC':>7}"]
        for p in self.procs:
            pid = str(p.popen.pid) if p.popen and p.popen.poll() is None else "-"
            rc = "-" if p.last_rc is None else str(p.last_rc)
            lines.append(f"{p.spec.name:<14} {p.state:<11} {pid:>7} {p.restarts:>8} {rc:>7}")
        return "\n".join(lines)

    def print_status(self) -> None:
        with self._print_lock:
            self.out.write(self.status_table() + "\n")
            self.out.flush()

    # -- readiness
    def _probe(self, spec: ServiceSpec) -> bool:
        if self._ready_probe is not None:
            return self._ready_probe(spec)
        from covgs_shared import bus

        if self._session is None:
            args = bus.SessionArgs(mode="client", connect=self.spec.connect,
                                   no_multicast_scouting=self.spec.no_multicast_scouting,
                                   root=self.spec.root)
            try:
                self._session = bus.open_session(args, timeout=0.5)
            except ConnectionError:
                return False
        keys = bus.SessionArgs(root=self.spec.root).keys()
        return bool(bus.alive(self._session, keys, spec.alive_as, timeout=0.5))

    def _wait_ready(self, proc: Proc) -> bool:
        if proc.spec.ready == "started":
            proc.state = "ready"
            return True
        deadline = time.monotonic() + proc.spec.ready_timeout
        while not self._stop.is_set() and time.monotonic() < deadline:
            if proc.popen is None or proc.popen.poll() is not None:
                return False
            if self._probe(proc.spec):
                proc.state = "ready"
                self.say(proc.spec.name, f"ready ({time.monotonic() - proc.started_at:.1f}s)", proc.colour)
                return True
            time.sleep(0.1)
        return False

    # -- lifecycle
    def _spawn(self, proc: Proc) -> None:
        env = dict(os.environ)
        env.update(proc.spec.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[PARENT_PID_ENV] = str(os.getpid())  # a service outlives no launcher (StopSignal)
        if self.spec.root:
            env.setdefault("COVGS_ROOT", self.spec.root)
        proc.popen = subprocess.Popen(
            proc.spec.argv, env=env, cwd=proc.spec.cwd, stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
        )
        proc.started_at = time.monotonic()
        proc.state = "starting"
        assert proc.popen.stdout is not None
        proc.pump = threading.Thread(target=self._pump, args=(proc, proc.popen.stdout), daemon=True)
        proc.pump.start()
        self.say(proc.spec.name, f"started pid {proc.popen.pid}: {shlex.join(proc.spec.argv)}", proc.colour)

    def start_all(self) -> bool:
        for proc in self.procs:
            if self._stop.is_set():
                return False
            self._spawn(proc)
            needed = any(proc.spec.name in p.spec.depends_on for p in self.procs)
            if needed and not self._wait_ready(proc):
                self.say(proc.spec.name, "did not become ready; stopping", proc.colour)
                self.exit_code = 1
                return False
            if not needed and proc.spec.ready == "started":
                proc.state = "ready"
        self.print_status()
        return True

    def _on_exit(self, proc: Proc, rc: int) -> None:
        proc.last_rc = rc
        if proc.pump:
            proc.pump.join(timeout=1.0)
        self.say(proc.spec.name, f"exited with code {rc}", proc.colour)
        if self.spec.exit_with == proc.spec.name:
            proc.state = "exited"
            self.exit_code = rc
            self._stop.set()
            return
        policy = proc.spec.restart
        wants = policy == "always" or (policy == "on-failure" and rc != 0)
        if not wants:
            proc.state = "exited" if rc == 0 else "failed"
            self.print_status()
            return
        if proc.restarts >= proc.spec.max_restarts:
            proc.state = "failed"
            self.say(proc.spec.name, f"gave up after {proc.restarts} restarts", proc.colour)
            self.print_status()
            return
        delay = proc.spec.backoff * (2 ** proc.restarts)
        proc.restarts += 1
        proc.state = "restarting"
        proc.next_start = time.monotonic() + delay
        self.say(proc.spec.name, f"restart {proc.restarts}/{proc.spec.max_restarts} in {delay:.2f}s",
                 proc.colour)

    def watch(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            for proc in self.procs:
                if proc.state in ("starting", "ready") and proc.popen is not None:
                    rc = proc.popen.poll()
                    if rc is not None:
                        self._on_exit(proc, rc)
                elif proc.state == "restarting" and now >= proc.next_start:
                    self._spawn(proc)
                    if proc.spec.ready == "started":
                        proc.state = "ready"
                    self.print_status()
            if self._stop.wait(0.05):
                break
            if all(p.state in ("exited", "failed") for p in self.procs):
                self.exit_code = max((p.last_rc or 0) for p in self.procs) if any(
                    p.state == "failed" for p in self.procs) else 0
                break

    def stop_all(self) -> None:
        self._stop.set()
        for proc in reversed(self.procs):
            p = proc.popen
            if p is None or p.poll() is not None:
                continue
            self.say(proc.spec.name, "stopping (SIGINT)", proc.colour)
            signal_group(p.pid, signal.SIGINT)
        deadline = time.monotonic() + self.spec.grace
        for proc in reversed(self.procs):
            p = proc.popen
            if p is None:
                continue
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.say(proc.spec.name, "did not stop in time (SIGKILL)", proc.colour)
            # the group may hold children even after the leader exited
            signal_group(p.pid, signal.SIGKILL)
            p.wait()
            if proc.state not in ("exited", "failed"):
                proc.state = "stopped"
                proc.last_rc = p.returncode
            if proc.pump:
                proc.pump.join(timeout=1.0)
        if self._session is not None:
            self._session.close()
            self._session = None

    def request_stop(self) -> None:
        self._stop.set()

    def run(self) -> int:
        stop_signal = StopSignal(self.request_stop)
        try:
            if self.start_all():
                self.watch()
        finally:
            self.stop_all()
            self.print_status()
            stop_signal.close()
        return self.exit_code


def default_compose() -> Path:
    """``compose/sim.yaml`` of the checkout (or $COVGS_COMPOSE)."""
    env = os.environ.get("COVGS_COMPOSE")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "compose" / "sim.yaml"
        if candidate.exists():
            return candidate
    return Path("compose/sim.yaml")


def main(argv: list[str], prog: str = "covgs up") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Start the services of a compose file.")
    p.add_argument("file", nargs="?", default=None, help="compose YAML (default compose/sim.yaml)")
    p.add_argument("--check", action="store_true", help="validate the file and print the start order")
    ns = p.parse_args(argv)
    try:
        spec = load_compose(ns.file or default_compose())
    except ComposeError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    if ns.check:
        for s in spec.services:
            print(f"{s.name}: {shlex.join(s.argv)}")
        return 0
    return Launcher(spec).run()
