"""Camera calibration files as OpenCV's calibration writes them (``cv2.FileStorage`` YAML).

Keys read: ``camera_matrix`` (3x3), ``distortion_coefficients`` (1xN or Nx1, N in 4/5/8/12/14),
``image_width``, ``image_height``, and optionally ``T_world_cam`` (4x4 rigid: camera-frame points
to the world, OpenCV camera frame), which ``covgs camera-extrinsics`` adds (``extrinsics.py``).

OpenCV (and ROS) put pixel centres at integer coordinates; covgs puts the origin at the
top-left pixel's *corner* (``messages.py``), so a K handed to the bus has 0.5 added to ``cx``
and ``cy`` (:func:`opencv_to_covgs_K`). The distortion model is OpenCV's and is unaffected.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

_DIST_SIZES = (4, 5, 8, 12, 14)


class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class Calibration:
    """Intrinsics in OpenCV's convention (pixel centres at integers), for one image size."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    T_world_cam: np.ndarray | None = None  # 4x4 rigid, when the camera's pose is known

    def image_dist(self) -> np.ndarray | None:
        """``Image.dist`` for frames with this calibration: the coefficients of a raw lens,
        nil for a pinhole one (nil on the bus means the image is undistorted)."""
        return self.dist if np.any(self.dist) else None

    def for_size(self, width: int, height: int) -> Calibration:
        """The same lens at another resolution of the same aspect ratio (a scaled stream)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            raise CalibrationError(
                f"frames are {width}x{height} but the calibration is for "
                f"{self.width}x{self.height}, a different aspect ratio: recalibrate")
        # scaling is exact in corner coordinates, hence the round trip through them
        K = opencv_to_covgs_K(self.K)
        K[0, :] *= sx
        K[1, :] *= sy
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return Calibration(K=K, dist=self.dist, width=width, height=height,
                           T_world_cam=self.T_world_cam)

    def undistorted(self, alpha: float = 0.0) -> tuple[Calibration, np.ndarray, np.ndarray]:
        """The pinhole calibration after undistortion, and the remap tables that produce it.

        ``alpha=0`` keeps only valid pixels (no black borders), as a perception model wants.
        """
        size = (self.width, self.height)
        new_K, _ = cv2.getOptimalNewCameraMatrix(self.K, self.dist, size, alpha, size)
        map1, map2 = cv2.initUndistortRectifyMap(self.K, self.dist, None, new_K, size,
                                                 cv2.CV_16SC2)
        # no rectifying rotation (R = None): the undistorted camera has the raw one's pose
        pinhole = Calibration(K=np.asarray(new_K, dtype=np.float64),
                              dist=np.zeros_like(self.dist), width=self.width,
                              height=self.height, T_world_cam=self.T_world_cam)
        return pinhole, map1, map2


def opencv_to_covgs_K(K: np.ndarray) -> np.ndarray:
    out = np.array(K, dtype=np.float64, copy=True).reshape(3, 3)
    out[0, 2] += 0.5
    out[1, 2] += 0.5
    return out


def load_calibration(path: str | Path) -> Calibration:
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"no calibration file at {path}")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise CalibrationError(f"{path} is not an OpenCV FileStorage file")
    try:
        def node(name: str) -> cv2.FileNode:
            n = fs.getNode(name)
            if n.empty():
                raise CalibrationError(f"{path}: no {name!r}")
            return n

        K = node("camera_matrix").mat()
        dist = node("distortion_coefficients").mat()
        width = int(node("image_width").real())
        height = int(node("image_height").real())
        pose = fs.getNode("T_world_cam")
        T_world_cam = None if pose.empty() else pose.mat()
    finally:
        fs.release()
    if K is None or K.shape != (3, 3):
        raise CalibrationError(f"{path}: camera_matrix must be 3x3")
    if dist is None or dist.size not in _DIST_SIZES:
        raise CalibrationError(f"{path}: distortion_coefficients must have one of "
                               f"{_DIST_SIZES} entries")
    if width <= 0 or height <= 0:
        raise CalibrationError(f"{path}: image size {width}x{height}")
    K = np.asarray(K, dtype=np.float64)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise CalibrationError(f"{path}: camera_matrix is not a pinhole matrix")
    if T_world_cam is not None:
        try:
            T_world_cam = check_rigid(T_world_cam)
        except ValueError as e:
            raise CalibrationError(f"{path}: T_world_cam {e}") from e
    return Calibration(K=K, dist=np.asarray(dist, dtype=np.float64).reshape(-1),
                       width=width, height=height, T_world_cam=T_world_cam)


def check_rigid(T: np.ndarray | None, tol: float = 1e-5) -> np.ndarray:
    """T as a float64 (4, 4) rigid transform, or ValueError saying what is wrong with it.

    A pose that is not rigid (a scaled or sheared rotation, a projective last row) would make
    every epipolar line computed from it wrong without any other sign, hence the check.
    """
    if T is None:
        raise ValueError("must be a 4x4 matrix")
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"must be 4x4, got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("has non-finite entries")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise ValueError(f"last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=tol) or np.linalg.det(R) <= 0:
        raise ValueError("rotation part is not a rotation (R^T R != I or det R <= 0)")
    return T


def save_calibration(calib: Calibration, path: str | Path, **extra: float | str) -> Path:
    """Write ``calib`` in the layout :func:`load_calibration` reads (and OpenCV's sample writes),
    with ``T_world_cam`` when known and ``extra`` scalars (``extrinsics_rms_px=0.2``)."""
    path = Path(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CalibrationError(f"cannot write {path}")
    try:
        fs.write("image_width", int(calib.width))
        fs.write("image_height", int(calib.height))
        fs.write("camera_matrix", np.asarray(calib.K, np.float64))
        fs.write("distortion_coefficients", np.asarray(calib.dist, np.float64).reshape(1, -1))
        if calib.T_world_cam is not None:
            fs.write("T_world_cam", np.asarray(calib.T_world_cam, np.float64))
        for name, value in extra.items():
            fs.write(name, value)
    finally:
        fs.release()
    return path
