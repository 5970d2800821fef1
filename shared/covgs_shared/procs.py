"""Child-process helpers shared by the launcher, the evaluation runners, benchmarks and tests."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys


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
