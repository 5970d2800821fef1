"""The perception service: camera images in, the learned task function's GeometricError out.

Flow: every camera's Image arrives on ``covgs/<robot>/camera/*/image``; images with the same
``frame_id`` form a *frame set*; a complete set (every expected camera) goes into a one-slot
mailbox, so that when selection is slower than the cameras the service works on the newest set and
counts the ones it skipped (``dropped``); a worker runs the task functions of the loaded model on
it and publishes one GeometricError on ``covgs/<robot>/perception/error``.

Models: from a file (``--model``), from the trainer over HTTP (``--trainer-url``: the newest
SUCCEEDED job of the task), and, while running, from each JobStatus SUCCEEDED of the same task on
``covgs/trainer/jobs/*/status``: the new model loads in the background and replaces the old one
between two frames, so the error stream has no gap.
"""

from __future__ import annotations

import logging
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import quote

import numpy as np
from covgs_shared.bus import LatestSlot, Node
from covgs_shared.messages import ConstraintBlock, GeometricError, Image, JobStatus
from covgs_shared.task import TaskSpec

from covgs_perception.learn.stereo import CameraModel

log = logging.getLogger("covgs.perception")


class Selector(Protocol):
    """What the service needs of a model (``covgs_perception.learn.model.TaskModel``)."""

    task: TaskSpec
    info: dict[str, Any]

    def select(self, images: dict[str, np.ndarray], top_p: int = 1,
               stamp: float | None = None,
               self_masks: dict[str, np.ndarray] | None = None,
               cameras: dict[str, CameraModel] | None = None) -> list[ConstraintBlock]: ...

    # optional: ``reset_motion()``, forget the image history (called when the episode changes)


ModelLoader = Callable[[str], Selector]


def default_loader(path: str) -> Selector:
    from covgs_perception.learn.model import load_model

    return load_model(path)


def model_id(model: Selector) -> str:
    return str(model.info.get("model_id") or model.info.get("id") or "")


@dataclass
class FrameSet:
    frame_id: int
    stamp: float
    images: dict[str, Image] = field(default_factory=dict)
    episode: int = 0
    received: float = field(default_factory=time.time)  # wall clock of the first image


class FrameAssembler:
    """Groups images by ``frame_id`` until every expected camera has reported.

    The expected cameras are given, or learned from the first ``settle`` seconds of traffic.
    Sets older than the newest complete one are abandoned (counted in ``incomplete``).
    """

    def __init__(self, cameras: list[str] | None = None, settle: float = 0.5,
                 max_pending: int = 8) -> None:
        self.cameras = set(cameras or [])
        self._fixed = bool(cameras)
        self._settle = settle
        self._first_seen: float | None = None
        self._pending: dict[int, FrameSet] = {}
        self._max_pending = max_pending
        self._lock = threading.Lock()
        self.incomplete = 0

    def add(self, img: Image) -> FrameSet | None:
        with self._lock:
            now = time.monotonic()
            settling = False
            if not self._fixed:
                if self._first_seen is None:
                    self._first_seen = now
                self.cameras.add(img.camera)
                settling = now - self._first_seen < self._settle
            elif img.camera not in self.cameras:
                return None
            fs = self._pending.setdefault(img.frame_id, FrameSet(img.frame_id, img.stamp,
                                                                       episode=img.episode))
            fs.images[img.camera] = img
            fs.stamp = min(fs.stamp, img.stamp)
            # while the camera set is still being learned, keep the sets (do not drop them)
            if not settling and set(fs.images) >= self.cameras:
                del self._pending[img.frame_id]
                stale = [k for k in self._pending if k < img.frame_id]
                for k in stale:
                    del self._pending[k]
                self.incomplete += len(stale)
                return fs
            while len(self._pending) > self._max_pending:
                del self._pending[min(self._pending)]
                self.incomplete += 1
            return None


def fetch_artifact(location: str, token: str | None = None) -> str:
    """A model path from a JobStatus ``artifact``: a local path, or an http(s) URL to download."""
    if location.startswith(("http://", "https://")):
        import httpx

        r = httpx.get(location, headers=_auth(token), timeout=60.0, follow_redirects=True)
        r.raise_for_status()
        fd, tmp = tempfile.mkstemp(prefix="covgs-model-", suffix=".pt")
        with open(fd, "wb") as f:
            f.write(r.content)
        return tmp
    if not Path(location).exists():
        raise FileNotFoundError(f"no model at {location}")
    return location


def newest_job(url: str, task: str, token: str | None = None) -> tuple[str, str] | None:
    """(job id, model URL) of the newest SUCCEEDED job of ``task`` on a trainer, or None.

    The trainer answers ``GET /api/jobs`` with ``{"jobs": [JobInfo...]}``; a JobInfo's
    ``artifact`` is the model's file name among the job's artifacts, served at
    ``/api/jobs/{id}/artifacts/{name}`` (``/api/jobs/{id}/model`` serves the same file).
    """
    import httpx

    base = url.rstrip("/")
    r = httpx.get(f"{base}/api/jobs", params={"status": "SUCCEEDED"},
                  headers=_auth(token), timeout=10.0)
    r.raise_for_status()
    body = r.json()
    jobs = body["jobs"] if isinstance(body, dict) else body
    done = [j for j in jobs if j.get("status") == "SUCCEEDED" and j.get("task") == task]
    if not done:
        return None
    newest = max(done, key=lambda j: j.get("ended") or j.get("created") or 0)
    return str(newest["job_id"]), model_url(base, str(newest["job_id"]), newest.get("artifact") or "")


def newest_from_trainer(url: str, task: str, token: str | None = None) -> str | None:
    """The model URL of the newest SUCCEEDED job of ``task`` on a trainer, or None."""
    found = newest_job(url, task, token)
    return found[1] if found else None


def model_url(trainer_url: str, job_id: str, artifact: str = "") -> str:
    """Where a trainer serves a job's model: the named artifact, or the job's model."""
    base = f"{trainer_url.rstrip('/')}/api/jobs/{quote(job_id, safe='')}"
    return f"{base}/artifacts/{quote(artifact)}" if artifact else f"{base}/model"


def _auth(token: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"} if token else {}


def draw_overlay(rgb: np.ndarray, blocks: list[ConstraintBlock]) -> np.ndarray:
    """The image with the selected features (dots) and lines drawn, for people to watch."""
    import cv2

    out = np.ascontiguousarray(rgb).copy()
    colours = {"point_to_point": (255, 60, 60), "line_to_line": (60, 220, 60),
               "point_to_line": (60, 120, 255)}
    for b in blocks:
        if not np.all(np.isfinite(b.pixels)):
            continue  # no instance on this camera (too few features): nothing to draw
        c = colours.get(b.kind, (255, 255, 0))
        pts = [tuple(int(round(x)) for x in p) for p in b.pixels]
        if b.kind == "line_to_line" and len(pts) == 4:
            cv2.line(out, pts[0], pts[1], c, 2)
            cv2.line(out, pts[2], pts[3], c, 2)
        elif b.kind == "point_to_line" and len(pts) == 3:
            cv2.line(out, pts[1], pts[2], c, 2)
        for p in pts:
            cv2.circle(out, p, 5, c, 2)
    return out


class PerceptionService:
    def __init__(self, node: Node, task: str, model: Selector | None = None,
                 loader: ModelLoader = default_loader, cameras: list[str] | None = None,
                 overlay: bool = False, follow_jobs: bool = True, top_p: int = 1,
                 token: str | None = None, trainer_url: str | None = None) -> None:
        self.node = node
        self.task_name = task
        self._loader = loader
        self._model = model
        self._model_lock = threading.Lock()
        self._assembler = FrameAssembler(cameras)
        self._slot: LatestSlot[FrameSet] = LatestSlot()
        self._overlay = overlay
        self._top_p = top_p
        self._token = token
        self._trainer_url = trainer_url
        # the job whose model is served (or being loaded), and the newest load asked for: an
        # older load that finishes after a newer one was asked for is thrown away
        self._job_id = ""
        self._load_seq = 0
        self._episode: int | None = None  # of the last frame set processed
        self._warned_poses = False  # the missing camera poses are logged once
        self._stop = threading.Event()
        self._overlay_pubs: dict[str, Any] = {}
        self.latencies: list[float] = []
        self._pub = node.publisher(node.keys.perception_error, GeometricError)
        node.subscribe(node.keys.images(), Image, self._on_image)
        if follow_jobs:
            node.subscribe(node.keys.job_statuses(), JobStatus, self._on_job)
        self._worker = threading.Thread(target=self._run, daemon=True, name="perception-worker")

    # -- models
    @property
    def model(self) -> Selector | None:
        with self._model_lock:
            return self._model

    def swap(self, model: Selector, seq: int | None = None) -> bool:
        """Serve ``model`` from the next frame set on. With ``seq`` (a load's number), only if
        no newer load was asked for meanwhile; says whether it swapped."""
        if model.task.name != self.task_name:
            raise ValueError(f"model is for task {model.task.name!r}, not {self.task_name!r}")
        with self._model_lock:
            if seq is not None and seq != self._load_seq:
                log.info("a newer model was announced meanwhile; not serving %s", model_id(model))
                return False
            self._model = model
        self.node.counters.inc("model_swaps")
        self.node.detail = f"model {model_id(model)}"
        log.info("serving model %s", model_id(model))
        return True

    def load(self, location: str, job_id: str = "") -> None:
        """Load the model at ``location`` (a path or URL) and serve it."""
        with self._model_lock:
            self._load_seq += 1
            seq = self._load_seq
            if job_id:
                self._job_id = job_id
        self._load(location, seq)

    def _load(self, location: str, seq: int) -> None:
        path = fetch_artifact(location, self._token)
        try:
            model = self._loader(path)
        finally:
            if path != location:  # downloaded to a temporary file
                Path(path).unlink(missing_ok=True)
        self.swap(model, seq)

    def _location(self, st: JobStatus) -> str:
        """Where to fetch the model of a job: its ``artifact`` when it is a URL or a path seen
        here, else (a trainer on another machine) the trainer's URL for the job's model."""
        loc = st.artifact
        if (self._trainer_url and not loc.startswith(("http://", "https://"))
                and not Path(loc).exists()):
            return model_url(self._trainer_url, st.job_id)
        return loc

    def _on_job(self, st: JobStatus, key: str) -> None:
        if st.status != "SUCCEEDED" or st.task != self.task_name or not st.artifact:
            return
        with self._model_lock:
            if st.job_id and st.job_id == self._job_id:
                return  # the model of this job is served or being loaded already
            self._job_id = st.job_id
            self._load_seq += 1
            seq = self._load_seq
        location = self._location(st)

        def load_in_background() -> None:
            try:
                self._load(location, seq)
            except Exception:
                with self._model_lock:
                    if self._load_seq == seq:  # let a later announcement of the job retry
                        self._job_id = ""
                self.node.counters.inc("model_load_errors")
                log.exception("could not load the model of job %s from %s", st.job_id, location)

        threading.Thread(target=load_in_background, daemon=True, name="model-loader").start()

    # -- frames
    def _on_image(self, img: Image, key: str) -> None:
        self.node.counters.inc("images")
        fs = self._assembler.add(img)
        if fs is not None:
            self._slot.put(fs)

    def process(self, fs: FrameSet) -> GeometricError | None:
        model = self.model
        if model is None:
            self.node.counters.inc("frames_without_model")
            return None
        rgb = {cam: np.ascontiguousarray(img.rgb()) for cam, img in fs.images.items()}
        if self._episode is not None and fs.episode != self._episode:
            # a reset (a new grasp, a new hammer): the images before it are another scene, and
            # tracking the last choice into this one would carry a stale pick
            reset = getattr(model, "reset_motion", None)
            if reset is not None:
                reset()
            self.node.counters.inc("episodes")
        self._episode = fs.episode
        # the stamp gives a motion-aware model the time since the previous frame set
        masks = {cam: m for cam, img in fs.images.items()
                 if (m := img.self_mask_array()) is not None}
        # what the two views' joint choice needs (the model's stereo settings; off by default)
        cameras = {cam: CameraModel(np.asarray(img.K, np.float64),
                                    np.asarray(img.T_world_cam, np.float64),
                                    None if img.dist is None else np.asarray(img.dist))
                   for cam, img in fs.images.items()
                   if img.K is not None and img.T_world_cam is not None}
        if len(fs.images) > 1 and len(cameras) < len(fs.images):
            # the views are then chosen apart; a real rig gets its poses from
            # `covgs camera-extrinsics`, and this count says the rig has not
            self.node.counters.inc("frames_without_camera_poses")
            if not self._warned_poses:
                self._warned_poses = True
                log.warning("images of %s carry no T_world_cam: the views are chosen apart "
                            "(stereo needs the cameras' poses)",
                            ", ".join(sorted(set(fs.images) - set(cameras))))
        blocks = model.select(rgb, top_p=self._top_p, stamp=fs.stamp, self_masks=masks or None,
                              cameras=cameras or None)
        msg = GeometricError(
            task=self.task_name, error=GeometricError.stack(blocks), blocks=blocks,
            image_seq=fs.frame_id, image_stamp=fs.stamp, source="learned", model=model_id(model),
            episode=fs.episode,
        )
        # The error carries the images' stamp (the scene it describes). Latency is from that
        # stamp when it is wall-clock time; a lockstep sim stamps simulated time, and then the
        # arrival of the first image is the best start we have.
        now = time.time()
        start = fs.stamp if abs(now - fs.stamp) < 3600.0 else fs.received
        msg.latency = max(0.0, now - start)
        msg.stamp = fs.stamp if fs.stamp > 0 else now
        self._pub.put(msg)
        self.latencies.append(msg.latency)
        del self.latencies[:-1000]
        self.node.counters.inc("errors_published")
        self.node.counters.set("latency_ms", 1000.0 * msg.latency)
        if self._overlay:
            self._publish_overlay(fs, blocks, rgb)
        return msg

    def _publish_overlay(self, fs: FrameSet, blocks: list[ConstraintBlock],
                         rgb: dict[str, np.ndarray]) -> None:
        for cam, img in fs.images.items():
            pub = self._overlay_pubs.get(cam)
            if pub is None:
                # every camera's overlay of a frame set is wanted (a viewer shows them side
                # by side): the second large image of a burst must not be dropped
                pub = self.node.publisher(self.node.keys.overlay(cam), Image, block=True)
                self._overlay_pubs[cam] = pub
            drawn = draw_overlay(rgb[cam], [b for b in blocks if b.camera == cam])
            pub.put(Image(camera=cam, width=img.width, height=img.height, encoding="rgb8",
                          data=drawn, K=img.K, T_world_cam=img.T_world_cam, frame_id=img.frame_id,
                          stamp=img.stamp))

    def _run(self) -> None:
        while not self._stop.is_set():
            item = self._slot.take(timeout=0.2)
            if item is None:
                continue
            try:
                self.process(item[0])
            except Exception:
                self.node.counters.inc("process_errors")
                log.exception("selection failed on frame %d", item[0].frame_id)
            self.node.counters.set("dropped", self._slot.dropped)
            self.node.counters.set("incomplete", self._assembler.incomplete)

    def start(self) -> None:
        self._worker.start()

    def stop(self) -> None:
        self._stop.set()
        self._worker.join(timeout=5.0)
