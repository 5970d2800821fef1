"""Fixtures shared by the whole suite.

``router`` starts a real ``covgs router`` process on a free loopback port with multicast
scouting off, so that two test runs never cross; ``bus_args`` are the client flags that reach
it (as a :class:`SessionArgs`, and ``bus_args.to_argv()`` for child processes).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from covgs_shared.bus import SessionArgs, open_session
from covgs_shared.procs import free_port  # noqa: F401  (tests import it from here)

REPO = Path(__file__).resolve().parents[1]


def covgs_cmd(*args: str) -> list[str]:
    """The covgs CLI run by this interpreter (no PATH lookup)."""
    return [sys.executable, "-m", "covgs_shared.cli", *args]


def wait_until(pred: Any, timeout: float = 10.0, poll: float = 0.05, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


class RouterHandle:
    def __init__(self, port: int, root: str) -> None:
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.root = root
        self.proc = subprocess.Popen(
            covgs_cmd("router", "--listen", self.endpoint, "--no-multicast-scouting", "--root", root),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
        )

    def args(self, robot: str | None = None) -> SessionArgs:
        return SessionArgs(mode="client", connect=[self.endpoint], no_multicast_scouting=True,
                           root=self.root, robot=robot)

    def env(self) -> dict[str, str]:
        """Environment for child processes: same root, isolated from the default port."""
        return {**os.environ, "COVGS_ROOT": self.root}

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def router() -> Iterator[RouterHandle]:
    handle = RouterHandle(free_port(), root=f"t{uuid.uuid4().hex[:8]}")
    # ready when a client can connect
    deadline = time.monotonic() + 15
    while True:
        try:
            open_session(handle.args(), timeout=0.2).close()
            break
        except ConnectionError:
            if handle.proc.poll() is not None or time.monotonic() > deadline:
                out = handle.proc.stdout.read().decode() if handle.proc.stdout else ""
                raise RuntimeError(f"router did not start: {out}") from None
            time.sleep(0.05)
    yield handle
    handle.stop()


@pytest.fixture
def bus_args(router: RouterHandle) -> SessionArgs:
    return router.args()


@pytest.fixture(scope="session", autouse=True)
def _suite_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The suite's data preparations (and its child processes': they inherit the environment)
    go to a cache of its own: with the default, every run of the suite left its trainings'
    preparations in the user's ``~/.cache/covgs/learn``."""
    before = os.environ.get("COVGS_CACHE")
    os.environ["COVGS_CACHE"] = str(tmp_path_factory.mktemp("covgs-cache"))
    yield
    if before is None:
        os.environ.pop("COVGS_CACHE", None)
    else:
        os.environ["COVGS_CACHE"] = before
