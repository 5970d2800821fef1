"""Child-process helpers shared by the launcher, the evaluation runners, benchmarks and tests."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def covgs_argv(*args: str) -> list[str]:
    """The ``covgs`` command run by this interpreter (no PATH lookup, unbuffered output)."""
    return [sys.executable, "-u", "-m", "covgs_shared.cli", *args]


def signal_group(pid: int, sig: int) -> None:
    """Signal a process group (started with ``start_new_session=True``); gone is fine."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


def stop(proc: subprocess.Popen[bytes] | subprocess.Popen[str], grace: float = 10.0,
         sig: int = signal.SIGTERM, group: bool = False) -> int:
    """Ask a child to stop (``sig``), kill it after ``grace`` seconds; returns its exit code."""
    if proc.poll() is None:
        if group:
            signal_group(proc.pid, sig)
        else:
            proc.send_signal(sig)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            if group:
                signal_group(proc.pid, signal.SIGKILL)
            else:
                proc.kill()
            proc.wait()
    return int(proc.returncode)


PARENT_PID_ENV = "COVGS_PARENT_PID"
"""Set by the launcher in each service's environment: the pid of the launcher itself."""


class StopSignal:
    """Runs ``callback`` (once, from a daemon thread) after SIGINT or SIGTERM, or when the
    launcher that started this process is gone. ``close()`` puts the old handlers back.

    Why not call it from the signal handler: Python runs a handler in the main thread between
    two bytecodes, possibly while that thread is inside ``threading.Event.wait`` and holds the
    event's non-reentrant lock; an ``Event.set()`` in the handler then waits for that lock
    forever and the process ignores every later signal (seen in session 14: the demo's
    launcher hung on SIGTERM until SIGKILL, and its services lived on as orphans). Here the
    handler only flips a flag, and the thread that polls it runs the callback.

    The launcher puts its pid in ``COVGS_PARENT_PID``. When this process started as its direct
    child and its parent pid later changes, the launcher died without stopping it (SIGKILL, a
    crash), and ``callback`` runs too. The variable is taken out of the environment so that
    this process's own children do not inherit it.

    Must be made in the main thread (a Python rule for ``signal.signal``).
    """

    def __init__(self, callback: Callable[[], None], poll: float = 0.05,
                 signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> None:
        self.received: list[int] = []
        self._closed = False
        self._old = {sig: signal.signal(sig, self._handler) for sig in signals}
        expected = os.environ.pop(PARENT_PID_ENV, "")
        self._parent = os.getppid()
        self._watch_parent = expected.isdigit() and int(expected) == self._parent
        self._thread = threading.Thread(target=self._watch, args=(callback, poll),
                                        name="stop-signal", daemon=True)
        self._thread.start()

    def _handler(self, signum: int, frame: object) -> None:
        self.received.append(signum)  # nothing that takes a lock

    @property
    def parent_gone(self) -> bool:
        return self._watch_parent and os.getppid() != self._parent

    def _watch(self, callback: Callable[[], None], poll: float) -> None:
        while not self._closed:
            if self.received or self.parent_gone:
                callback()
                return
            time.sleep(poll)

    def close(self) -> None:
        self._closed = True
        for sig, old in self._old.items():
            signal.signal(sig, old)
