"""StopSignal: a stop signal that cannot deadlock the main thread, and the watch on the launcher."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

from covgs_shared.procs import PARENT_PID_ENV, StopSignal


def test_a_signal_while_the_main_thread_holds_the_events_lock_still_stops():
    # The handler runs in the main thread; inside Event.wait that thread may hold the
    # event's non-reentrant lock. A handler calling Event.set() itself hangs here forever.
    ev = threading.Event()
    stop = StopSignal(ev.set)
    try:
        with ev._cond:  # type: ignore[attr-defined]  # what Event.wait holds
            os.kill(os.getpid(), signal.SIGTERM)
            deadline = time.monotonic() + 5.0
            while not stop.received and time.monotonic() < deadline:
                time.sleep(0.01)  # the handler runs here, in this thread, between two sleeps
            assert stop.received == [signal.SIGTERM]
            assert not ev.is_set()  # the callback waits for the lock, in its own thread
        assert ev.wait(5.0)
    finally:
        stop.close()
    assert signal.getsignal(signal.SIGTERM) is not stop._handler  # the old handler is back


def test_close_without_a_signal_never_runs_the_callback():
    calls: list[int] = []
    stop = StopSignal(lambda: calls.append(1), poll=0.01)
    stop.close()
    time.sleep(0.1)
    assert calls == []


CHILD = textwrap.dedent("""
    import os, sys, threading
    from covgs_shared.procs import PARENT_PID_ENV, StopSignal
    done = threading.Event()
    StopSignal(done.set, poll=0.02)
    print(os.environ.get(PARENT_PID_ENV, "popped"), flush=True)
    done.wait(float(sys.argv[1]))
    print("stopped" if done.is_set() else "timed out", flush=True)
""")

PARENT = textwrap.dedent("""
    import os, subprocess, sys, time
    env = dict(os.environ, {key}=sys.argv[1] or str(os.getpid()))
    child = subprocess.Popen([sys.executable, "-c", sys.argv[2], sys.argv[3]], env=env,
                             stdout=sys.stdout)
    print(child.pid, flush=True)
    time.sleep(60)
""")


def _parent(pid_value: str, child_wait: float) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", PARENT.format(key=PARENT_PID_ENV), pid_value, CHILD, str(child_wait)],
        stdout=subprocess.PIPE, text=True)


def test_a_child_of_the_launcher_stops_when_the_launcher_is_killed():
    parent = _parent("", 30.0)
    try:
        assert parent.stdout is not None
        int(parent.stdout.readline())
        assert parent.stdout.readline().strip() == "popped"  # its own children won't inherit it
        parent.kill()  # SIGKILL: no chance to stop the child
        t0 = time.monotonic()
        assert parent.stdout.readline().strip() == "stopped"
        assert time.monotonic() - t0 < 5.0
    finally:
        parent.kill()
        parent.wait()


def test_an_inherited_parent_pid_that_is_not_the_parent_is_ignored():
    # the variable names some other process (a grandparent's launcher): not a reason to stop
    parent = _parent(str(os.getpid()), 1.5)
    try:
        assert parent.stdout is not None
        int(parent.stdout.readline())
        parent.stdout.readline()
        parent.kill()
        assert parent.stdout.readline().strip() == "timed out"
    finally:
        parent.kill()
        parent.wait()

