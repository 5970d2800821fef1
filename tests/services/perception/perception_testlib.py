"""Helpers of the perception service tests: the service and a trainer as real processes, and
a test-side bus client that publishes camera frame sets and records what comes back."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import zenoh
from covgs_shared.bus import alive, open_session
from covgs_shared.messages import GeometricError, Image, JobStatus, Status
from covgs_shared.wire import WireError, decode_as, encode
from perception_runner import make_model

from tests.conftest import RouterHandle, covgs_cmd, free_port, wait_until

__all__ = ["HERE", "CAMERAS", "K", "Bus", "PerceptionProc", "TrainerProc", "make_model", "make_dataset",
           "textured"]

HERE = Path(__file__).resolve().parent
CAMERAS = ("a", "b")
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])


def textured(width: int = 160, height: int = 120, seed: int = 0) -> np.ndarray:
    """An RGB image with plenty of ORB corners: noise and a few solid rectangles."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    for _ in range(6):
        x, y = int(rng.integers(0, width - 20)), int(rng.integers(0, height - 20))
        img[y:y + 20, x:x + 20] = rng.integers(0, 256, 3, dtype=np.uint8)
    return img


class Bus:
    """The test's own Zenoh client: publishes frame sets and records errors, overlays and the
    perception service's Status."""

    def __init__(self, router: RouterHandle, cameras: tuple[str, ...] = CAMERAS,
                 width: int = 160, height: int = 120) -> None:
        self.args = router.args()
        self.keys = self.args.keys()
        self.session = open_session(self.args)
        self.cameras = cameras
        self.width, self.height = width, height
        self.pixels = {c: textured(width, height, seed=i) for i, c in enumerate(cameras)}
        self._lock = threading.Lock()
        #: (receipt wall time, message), in arrival order
        self.errors: list[tuple[float, GeometricError]] = []
        self.overlays: list[Image] = []
        self.statuses: dict[str, Status] = {}
        #: frame id -> wall time its set was published (= the images' stamp)
        self.published: dict[int, float] = {}
        self._pubs = {c: self.session.declare_publisher(
            self.keys.image(c), congestion_control=zenoh.CongestionControl.BLOCK)
            for c in cameras}
        self._subs = [
            self.session.declare_subscriber(self.keys.perception_error, self._on_error),
            self.session.declare_subscriber(f"{self.keys.root}/{self.keys.robot}/camera/*/overlay",
                                            self._on_overlay),
            self.session.declare_subscriber(f"{self.keys.root}/status/perception/*", self._on_status),
        ]

    # -- receiving
    def _on_error(self, sample: zenoh.Sample) -> None:
        now = time.time()
        msg = decode_as(GeometricError, sample.payload.to_bytes())
        with self._lock:
            self.errors.append((now, msg))

    def _on_overlay(self, sample: zenoh.Sample) -> None:
        msg = decode_as(Image, sample.payload.to_bytes())
        with self._lock:
            self.overlays.append(msg)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode_as(Status, sample.payload.to_bytes())
        except WireError:
            return
        with self._lock:
            self.statuses[msg.instance] = msg

    def received(self) -> list[tuple[float, GeometricError]]:
        with self._lock:
            return list(self.errors)

    def error_of(self, frame_id: int) -> GeometricError | None:
        with self._lock:
            return next((m for _, m in self.errors if m.image_seq == frame_id), None)

    def wait_error(self, frame_id: int, timeout: float = 20.0) -> GeometricError:
        msg: GeometricError = wait_until(lambda: self.error_of(frame_id), timeout=timeout,
                                         what=f"the error of frame {frame_id}")
        return msg

    def counters(self, instance: str) -> dict[str, float]:
        with self._lock:
            st = self.statuses.get(instance)
            return dict(st.counters) if st else {}

    def overlays_of(self, frame_id: int) -> dict[str, Image]:
        with self._lock:
            return {o.camera: o for o in self.overlays if o.frame_id == frame_id}

    # -- publishing
    def publish_set(self, frame_id: int, pixels: dict[str, np.ndarray] | None = None,
                    episode: int = 0, self_masks: dict[str, np.ndarray] | None = None,
                    poses: dict[str, np.ndarray] | None = None) -> float:
        """One image per camera with this frame id and the same (wall-clock) stamp
        (``self_masks``: camera -> (H, W) bool, sent as the image's self mask; ``poses``:
        camera -> its T_world_cam, else none is sent)."""
        stamp = time.time()
        with self._lock:
            self.published[frame_id] = stamp
        for cam in self.cameras:
            data = (pixels or {}).get(cam, self.pixels[cam])
            mask = (self_masks or {}).get(cam)
            self._pubs[cam].put(encode(Image(
                camera=cam, width=self.width, height=self.height, encoding="rgb8", data=data,
                K=K, T_world_cam=(poses or {}).get(cam), frame_id=frame_id, episode=episode,
                stamp=stamp,
                self_mask=None if mask is None else Image.pack_mask(mask))))
        return stamp

    def put_raw(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def announce_job(self, job_id: str, artifact: str, task: str = "hammering") -> None:
        msg = JobStatus(job_id=job_id, status="SUCCEEDED", task=task, artifact=artifact,
                        message=f"model at {artifact}", stamp=time.time())
        self.put_raw(self.keys.job_status(job_id), encode(msg))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for p in self._pubs.values():
            p.undeclare()
        self.session.close()


class PerceptionProc:
    """``covgs perception ARGS`` in a subprocess on the test router, with a known instance id."""

    def __init__(self, router: RouterHandle, args: list[str], out_dir: Path) -> None:
        self.instance = f"p{uuid.uuid4().hex[:8]}"
        self.out_path = out_dir / f"perception-{self.instance}.out"
        env = {**router.env(), "COVGS_INSTANCE": self.instance}
        out = open(self.out_path, "wb")  # noqa: SIM115 - the child keeps it
        self.proc = subprocess.Popen(covgs_cmd("perception", *args, *router.args().to_argv()),
                                     stdout=out, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)
        out.close()
        self.router = router

    def output(self) -> str:
        return self.out_path.read_text(errors="replace") if self.out_path.exists() else ""

    def running(self) -> bool:
        return self.proc.poll() is None

    def wait_ready(self, bus: Bus, timeout: float = 60.0) -> PerceptionProc:
        """Until its liveliness token is up (a model loaded, the worker running)."""
        def up() -> bool:
            if self.proc.poll() is not None:
                raise AssertionError(f"perception exited {self.proc.returncode}:\n{self.output()}")
            return ("perception", self.instance) in alive(bus.session, bus.keys, "perception",
                                                          timeout=0.5)

        wait_until(up, timeout=timeout, poll=0.1, what="the perception service to be ready")
        return self

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def make_dataset(root: Path, name: str = "ds") -> Path:
    """A minimal demonstration dataset in the real format (the runner reads nothing of it)."""
    from covgs_shared.dataset import DatasetWriter
    from covgs_shared.messages import CameraInfo, Truth

    d = root / name
    cam = CameraInfo(name="cam", width=16, height=16, K=np.eye(3))
    with DatasetWriter(d, fps=10, cameras=[cam], info={"task": "hammering"}) as w:
        for i in range(2):
            w.add_frame({"cam": np.full((16, 16, 3), 40 * i, np.uint8)},
                        Truth(points_world={}, points_px={}, frame_id=i))
        w.end_episode({"hammer": "A", "kind": "human"})
    return d


class TrainerProc:
    """``covgs trainer --no-bus`` whose runner writes a real untrained model at once."""

    def __init__(self, data_dir: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.out_path = data_dir.parent / f"trainer-{self.port}.out"
        data_dir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(HERE), env.get("PYTHONPATH")) if p)
        env["COVGS_TRAINER_RUNNER"] = "perception_runner:train"
        out = open(self.out_path, "wb")  # noqa: SIM115 - the child keeps it
        self.proc = subprocess.Popen(
            covgs_cmd("trainer", "--no-bus", "--port", str(self.port), "--data-dir", str(data_dir),
                      "--workers", "1"),
            stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        out.close()

    def output(self) -> str:
        return self.out_path.read_text(errors="replace") if self.out_path.exists() else ""

    def wait_ready(self, timeout: float = 60.0) -> TrainerProc:
        def up() -> bool:
            if self.proc.poll() is not None:
                raise AssertionError(f"trainer exited {self.proc.returncode}:\n{self.output()}")
            try:
                r = httpx.get(f"{self.url}/healthz", timeout=1.0)
            except httpx.TransportError:
                return False
            return r.status_code == 200 and bool(r.json()["ready"])

        wait_until(up, timeout=timeout, poll=0.1, what="the trainer to serve")
        return self

    def submit(self, dataset: Path, **hyperparameters: Any) -> str:
        r = httpx.post(f"{self.url}/api/jobs", json={
            "task": "hammering", "datasets": [str(dataset)], "hyperparameters": hyperparameters},
            timeout=10.0)
        assert r.status_code == 201, r.text
        return str(r.json()["job_id"])

    def job(self, job_id: str) -> dict[str, Any]:
        r = httpx.get(f"{self.url}/api/jobs/{job_id}", timeout=5.0)
        r.raise_for_status()
        return dict(r.json())

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
