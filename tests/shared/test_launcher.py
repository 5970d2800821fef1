"""`covgs up` against real processes: restart policy with back-off, readiness, clean stop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from covgs_shared.launcher import ComposeError, load_compose
from covgs_shared.procs import signal_group

from ..conftest import covgs_cmd, free_port, wait_until


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "compose.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_restart_on_failure_backs_off_doubling_and_gives_up(tmp_path):
    starts = tmp_path / "starts.txt"
    compose = write(tmp_path, f"""
        services:
          flaky:
            command: [{sys.executable!r}, -c, "import time,sys; open({str(starts)!r},'a').write(f'{{time.monotonic()}}\\\\n'); sys.exit(3)"]
            ready: started
            restart: on-failure
            max_restarts: 3
            backoff: 0.2
    """)
    out = subprocess.run(covgs_cmd("up", str(compose)), capture_output=True, text=True, timeout=60)
    times = [float(x) for x in starts.read_text().split()]
    assert len(times) == 4, out.stdout  # the first run and three restarts
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    assert gaps[0] >= 0.2 and gaps[1] >= 0.4 and gaps[2] >= 0.8, gaps
    assert gaps[0] < gaps[1] < gaps[2]
    assert "restart 1/3 in 0.20s" in out.stdout and "restart 3/3 in 0.80s" in out.stdout
    assert "gave up after 3 restarts" in out.stdout
    assert "flaky" in out.stdout.splitlines()[-1] and "failed" in out.stdout.splitlines()[-1]
    assert out.returncode == 3


def test_never_policy_does_not_restart_and_output_is_prefixed(tmp_path):
    compose = write(tmp_path, f"""
        services:
          once:
            command: [{sys.executable!r}, -c, "print('hello from once')"]
            ready: started
    """)
    out = subprocess.run(covgs_cmd("up", str(compose)), capture_output=True, text=True, timeout=30)
    assert "once | hello from once" in out.stdout
    assert "restart" not in out.stdout
    assert out.returncode == 0


def test_dependency_order_waits_for_liveliness_and_sigterm_leaves_no_process(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    root = f"t{port}"
    pidfile = tmp_path / "child.pid"
    peer = Path(__file__).with_name("echo_peer.py")
    # the worker's background child ignores SIGINT (non-interactive bash) and outlives its
    # parent: the case that leaves orphans in launchers that only signal the leader
    compose = write(tmp_path, f"""
        root: {root}
        grace: 1.0
        zenoh: {{connect: [{endpoint}], no_multicast_scouting: true}}
        services:
          worker:
            command: [bash, -c, "sleep 300 & echo $! > {pidfile}; wait"]
            depends_on: [echo]
            ready: started
          router:
            command: covgs router --listen {endpoint} --no-multicast-scouting --root {root}
          echo:
            command: [{sys.executable!r}, {str(peer)!r}, any, --connect, {endpoint}, --no-multicast-scouting, --root, {root}]
            depends_on: [router]
    """)
    spec = load_compose(compose)
    assert [s.name for s in spec.services] == ["router", "echo", "worker"]
    proc = subprocess.Popen(covgs_cmd("up", str(compose)), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    try:
        child = int(wait_until(lambda: pidfile.exists() and pidfile.read_text().strip(), timeout=60,
                               what="worker child pid"))
        assert pid_alive(child)
        time.sleep(0.2)  # let the status table print
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        lines = out.splitlines()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    text = "\n".join(lines)
    # readiness: echo became ready (token up) before the worker was started
    assert text.index("echo   | ready") < text.index("worker | started")
    assert text.index("router | ready") < text.index("echo   | started")
    # reverse order stop
    assert text.index("worker | stopping") < text.index("echo   | stopping") < text.index("router | stopping")
    wait_until(lambda: not pid_alive(child), timeout=5, what="the orphan to be gone")
    for line in lines:
        if "started pid" in line:
            pid = int(line.split("started pid ")[1].split(":")[0])
            assert not pid_alive(pid), line


def test_a_killed_launcher_leaves_no_service_behind(tmp_path):
    # SIGKILL gives the launcher no chance to stop anything; the services notice on their own
    pidfile = tmp_path / "svc.pid"
    service = ("import os, threading; from covgs_shared.procs import StopSignal; "
               "e = threading.Event(); StopSignal(e.set); "
               f"open({str(pidfile)!r}, 'w').write(str(os.getpid())); e.wait()")
    compose = write(tmp_path, f"""
        services:
          svc:
            command: [{sys.executable!r}, -c, {service!r}]
            ready: started
    """)
    proc = subprocess.Popen(covgs_cmd("up", str(compose)), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        pid = int(wait_until(lambda: pidfile.exists() and pidfile.read_text().strip(), timeout=30,
                             what="the service's pid"))
        proc.kill()
        proc.wait()
        wait_until(lambda: not pid_alive(pid), timeout=10, what="the service to stop by itself")
    finally:
        signal_group(proc.pid, signal.SIGKILL)


@pytest.mark.parametrize("body, field", [
    ("services: {a: {command: x, restart: sometimes}}", "services.a.restart"),
    ("services: {a: {command: x, depends_on: [b]}}", "services.a.depends_on"),
    ("services: {a: {command: x, depends_on: [b]}, b: {command: y, depends_on: [a]}}", "cycle"),
    ("services: {a: {module: m, command: x}}", "services.a"),
    ("services: {a: {command: x, colour: red}}", "unknown field"),
    ("services: [a]", "services must be a dict"),
])
def test_bad_compose_files_name_the_field(tmp_path, body, field):
    p = tmp_path / "c.yaml"
    p.write_text(body)
    with pytest.raises(ComposeError, match=field):
        load_compose(p)


def test_shipped_compose_files_validate():
    root = Path(__file__).resolve().parents[2] / "compose"
    files = sorted(root.glob("*.yaml"))
    assert files
    for f in files:
        assert load_compose(f).services, f
