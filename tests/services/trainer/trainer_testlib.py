"""Helpers of the trainer tests: a real ``covgs trainer`` process and job waiting."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path
from typing import Any

import httpx
from covgs_trainer.client import TrainerClient

from tests.conftest import covgs_cmd, free_port, wait_until

HERE = Path(__file__).resolve().parent
FAKE_RUNNER = "trainer_fake_runner:train"
TERMINAL = ("SUCCEEDED", "FAILED", "STOPPED")


class TrainerProc:
    """``covgs trainer`` in a subprocess, serving HTTP with uvicorn on a free port."""

    def __init__(self, data_dir: Path, workers: int = 2, token: str | None = None,
                 bus_argv: list[str] | None = None, runner: str | None = FAKE_RUNNER,
                 env: dict[str, str] | None = None, port: int | None = None) -> None:
        self.data_dir = data_dir
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.token = token
        self.argv = covgs_cmd("trainer", "--port", str(self.port), "--data-dir", str(data_dir),
                              "--workers", str(workers), "--stop-grace", "20",
                              *(bus_argv if bus_argv is not None else ["--no-bus"]))
        if token:
            self.argv += ["--token", token]
        base = dict(env or os.environ)
        base["PYTHONPATH"] = os.pathsep.join(p for p in (str(HERE), base.get("PYTHONPATH")) if p)
        if runner:
            base["COVGS_TRAINER_RUNNER"] = runner
        else:
            base.pop("COVGS_TRAINER_RUNNER", None)
        self.env = base
        self.proc: subprocess.Popen[bytes] | None = None
        self._out_path = data_dir.parent / f"trainer-{self.port}.out"

    def start(self, timeout: float = 30.0) -> TrainerProc:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        out = open(self._out_path, "ab")  # noqa: SIM115 - the child keeps it
        self.proc = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT,
                                     env=self.env, start_new_session=True)
        out.close()
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}

        def up() -> bool:
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise AssertionError(f"trainer exited {self.proc.returncode}:\n{self.output()}")
            try:
                r = httpx.get(f"{self.url}/healthz", headers=headers, timeout=1.0)
            except httpx.TransportError:
                return False
            return r.status_code == 200 and bool(r.json()["ready"])

        wait_until(up, timeout=timeout, poll=0.1, what="the trainer to serve")
        return self

    def output(self) -> str:
        return self._out_path.read_text(errors="replace") if self._out_path.exists() else ""

    def client(self, token: str | None = None) -> TrainerClient:
        return TrainerClient(self.url, token if token is not None else self.token)

    def kill(self) -> None:
        """SIGKILL the server alone (its workers notice and checkpoint)."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def wait_job(client: TrainerClient, job_id: str, pred: Any = None, timeout: float = 30.0,
             what: str = "") -> dict[str, Any]:
    """The job once ``pred(job)`` holds (default: it has finished)."""
    check = pred or (lambda j: j["status"] in TERMINAL)
    last: dict[str, Any] = {}

    def ok() -> dict[str, Any] | None:
        nonlocal last
        last = client.job(job_id)
        return last if check(last) else None

    try:
        return wait_until(ok, timeout=timeout, poll=0.05, what=what or f"job {job_id}")  # type: ignore[no-any-return]
    except AssertionError as e:
        raise AssertionError(f"{e}; last seen: {last}") from None


def make_dataset(root: Path, name: str = "ds", hammer: str = "A") -> Path:
    """A minimal demonstration dataset (one camera of 16x16 pixels, two frames): the real
    format, enough for the fake runner, which reads nothing of it."""
    import numpy as np
    from covgs_shared.dataset import DatasetWriter
    from covgs_shared.messages import CameraInfo, Truth

    d = root / name
    cam = CameraInfo(name="cam", width=16, height=16, K=np.eye(3))
    with DatasetWriter(d, fps=10, cameras=[cam], info={"task": "hammering"}) as w:
        for i in range(2):
            w.add_frame({"cam": np.full((16, 16, 3), 40 * i, np.uint8)},
                        Truth(points_world={}, points_px={}, frame_id=i))
        w.end_episode({"hammer": hammer, "kind": "human"})
    return d
