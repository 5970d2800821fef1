"""Capture thread + publish thread with a one-frame slot between them.

The capture thread drains the source as fast as it delivers (a device or stream that is not
read keeps queueing old frames in its driver buffer); the publish thread converts and sends the
newest frame it finds. Whenever publishing falls behind, the frames in between are dropped and
counted, so what reaches the bus is always current.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from covgs_shared.messages import Image

from covgs_camera_bridge.calibration import Calibration, opencv_to_covgs_K

log = logging.getLogger("covgs.camera_bridge")


@dataclass
class Frame:
    index: int
    stamp: float
    bgr: np.ndarray


class LatestFrame:
    """A slot holding only the newest frame; ``dropped`` counts frames overwritten unseen."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self.dropped = 0

    def put(self, frame: Frame) -> None:
        with self._cond:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self._cond.notify()

    def take(self, timeout: float) -> Frame | None:
        with self._cond:
            if self._frame is None:
                self._cond.wait(timeout)
            frame, self._frame = self._frame, None
            return frame


def parse_source(source: str) -> int | str:
    """A device index (``0``), or a path or URL handed to OpenCV as is."""
    return int(source) if source.isdigit() else source


@dataclass
class PipelineConfig:
    source: str
    camera: str
    calibration: Calibration
    undistort: bool = False
    jpeg: bool = False
    jpeg_quality: int = 90
    rate: float = 0.0  # 0: the file's frame rate, or as fast as a live source delivers
    loop: bool = False


class Pipeline:
    """Frames from ``VideoCapture`` to ``sink(Image)``; no bus in here, so it tests alone."""

    def __init__(self, cfg: PipelineConfig, sink: Callable[[Image], None]) -> None:
        self.cfg = cfg
        self.sink = sink
        self.slot = LatestFrame()
        self.captured = 0
        self.published = 0
        self.error: str | None = None
        self.finished = threading.Event()  # end of a file without --loop, or a fatal error
        self._stop = threading.Event()
        self._cap: cv2.VideoCapture | None = None
        self._src = parse_source(cfg.source)
        self._is_file = isinstance(self._src, str) and Path(self._src).is_file()
        self._capture_done = threading.Event()
        self._calib: Calibration | None = None
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self._K_bus: np.ndarray | None = None
        self._threads = [
            threading.Thread(target=self._capture_loop, daemon=True, name="capture"),
            threading.Thread(target=self._publish_loop, daemon=True, name="publish"),
        ]

    # ------------------------------------------------------------------ capture

    def open(self) -> None:
        cap = cv2.VideoCapture(self._src)
        if not cap.isOpened():
            raise OSError(f"cannot open video source {self.cfg.source!r}")
        self._cap = cap

    def _file_period(self) -> float:
        if self.cfg.rate > 0:
            return 1.0 / self.cfg.rate
        assert self._cap is not None
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        return 1.0 / fps if fps and 0 < fps < 1000 else 1.0 / 30.0

    def _capture_loop(self) -> None:
        assert self._cap is not None
        cap = self._cap
        period = self._file_period() if self._is_file else 0.0
        t_next = time.monotonic()
        backoff = 0.1
        try:
            while not self._stop.is_set():
                ok, bgr = cap.read()
                if not ok:
                    if self._is_file and self.cfg.loop and self.captured > 0:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                    if self._is_file:
                        log.info("end of %s after %d frames", self.cfg.source, self.captured)
                        return
                    # a camera unplugged or a stream dropped: keep trying, it may come back
                    log.warning("no frame from %s; reopening in %.1f s", self.cfg.source, backoff)
                    if self._stop.wait(backoff):
                        return
                    backoff = min(backoff * 2, 5.0)
                    cap.release()
                    cap = self._cap = cv2.VideoCapture(self._src)
                    continue
                backoff = 0.1
                self.slot.put(Frame(self.captured, time.time(), bgr))
                self.captured += 1
                if period:
                    # files read instantly: pace them like the camera that recorded them
                    t_next += period
                    delay = t_next - time.monotonic()
                    if delay < -period:
                        t_next = time.monotonic()
                    elif self._stop.wait(max(0.0, delay)):
                        return
        finally:
            self._capture_done.set()

    # ------------------------------------------------------------------ publish

    def _prepare(self, bgr: np.ndarray) -> None:
        h, w = bgr.shape[:2]
        calib = self.cfg.calibration.for_size(w, h)
        if self.cfg.undistort:
            calib, m1, m2 = calib.undistorted()
            self._maps = (m1, m2)
        self._calib = calib
        self._K_bus = opencv_to_covgs_K(calib.K)

    @property
    def published_calibration(self) -> Calibration | None:
        """The intrinsics of the frames as published (pinhole when undistorting)."""
        return self._calib

    def convert(self, frame: Frame) -> Image:
        if self._calib is None:
            self._prepare(frame.bgr)
        assert self._calib is not None and self._K_bus is not None
        bgr = frame.bgr
        if (bgr.shape[1], bgr.shape[0]) != (self._calib.width, self._calib.height):
            raise ValueError(f"frame size changed to {bgr.shape[1]}x{bgr.shape[0]}")
        if self._maps is not None:
            bgr = cv2.remap(bgr, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        if bgr.ndim == 2:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
        h, w = bgr.shape[:2]
        if self.cfg.jpeg:
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            if not ok:
                raise ValueError("jpeg encoding failed")
            data, encoding = buf.reshape(-1), "jpeg"
        else:
            data, encoding = np.ascontiguousarray(bgr[..., ::-1]), "rgb8"
        # the pose, when calibrated, lets perception check the views against each other
        return Image(camera=self.cfg.camera, width=w, height=h, encoding=encoding, data=data,
                     K=self._K_bus, T_world_cam=self._calib.T_world_cam,
                     dist=self._calib.image_dist(),
                     frame_id=frame.index, stamp=frame.stamp)

    def _publish_loop(self) -> None:
        min_period = 1.0 / self.cfg.rate if self.cfg.rate > 0 and not self._is_file else 0.0
        last = 0.0
        try:
            while not self._stop.is_set():
                frame = self.slot.take(timeout=0.1)
                if frame is None:
                    if self._capture_done.is_set():
                        return
                    continue
                if min_period and frame.stamp - last < 0.95 * min_period:
                    continue  # a live source faster than --rate
                last = frame.stamp
                try:
                    img = self.convert(frame)
                except ValueError as e:
                    self.error = str(e)
                    log.error("%s", e)
                    return
                self.sink(img)
                self.published += 1
        finally:
            self.finished.set()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        if self._cap is None:
            self.open()
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._cap is not None:
            self._cap.release()
