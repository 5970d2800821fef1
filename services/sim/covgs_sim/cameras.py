"""Camera files: intrinsics and world poses of the fixed (eye-to-hand) cameras.

A camera file is YAML::

    near: 0.05            # clipping planes of the renderer, metres (optional)
    far: 4.0
    cameras:
      - name: left
        width: 640
        height: 480
        K: [[600, 0, 320], [0, 600, 240], [0, 0, 1]]   # or fx, fy, cx, cy
        rate_hz: 10                                    # optional, the service's default otherwise
        look_at: {eye: [0.95, 0.6, 0.6], target: [0.5, 0.0, 0.1], up: [0, 0, 1]}
        # or T_world_cam: 4x4 nested list (camera-to-world, OpenCV camera frame)

Conventions: OpenCV pinhole camera, x right, y down, z forward; pixel (u, v) with the origin
at the top-left corner of the top-left pixel, so the centre of pixel (col, row) is at
(col + 0.5, row + 0.5). ``T_world_cam`` takes camera-frame points to the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from covgs_shared.messages import CameraInfo

from covgs_sim import ASSETS

CAMERAS_DIR = ASSETS / "cameras"
DEFAULT_CAMERAS = CAMERAS_DIR / "stereo.yaml"

# OpenCV camera frame -> OpenGL camera frame (x right, y up, z backward): flip y and z.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


class CameraFileError(ValueError):
    pass


@dataclass(frozen=True)
class CameraRig:
    """The cameras of a file, with the renderer's clipping planes."""

    cameras: tuple[CameraInfo, ...]
    near: float = 0.05
    far: float = 4.0
    source: Path | None = None

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def resized(self, width: int | None, height: int | None) -> CameraRig:
        """Every camera at another resolution; K scales with it (same field of view)."""
        if width is None and height is None:
            return self
        cams = []
        for c in self.cameras:
            w = width or round(c.width * (height or c.height) / c.height)
            h = height or round(c.height * w / c.width)
            sx, sy = w / c.width, h / c.height
            K = np.array(c.K, dtype=np.float64)
            K[0, :] *= sx
            K[1, :] *= sy
            cams.append(replace(c, width=int(w), height=int(h), K=K))
        return replace(self, cameras=tuple(cams))


def look_at(eye: Any, target: Any, up: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam (4x4) of a camera at ``eye`` whose optical axis (+z) points at ``target``."""
    eye_w, target_w, up_w = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target_w - eye_w
    z /= np.linalg.norm(z)
    x = np.cross(z, up_w)  # image right: forward x up, so that y (down) = z x x points down
    if np.linalg.norm(x) < 1e-9:
        raise CameraFileError("look_at: up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye_w
    return T


def _K(c: dict[str, Any], where: str) -> np.ndarray:
    if "K" in c:
        K = np.asarray(c["K"], dtype=np.float64)
        if K.shape != (3, 3):
            raise CameraFileError(f"{where}: K must be 3x3")
        return K
    try:
        fx, fy, cx, cy = (float(c[k]) for k in ("fx", "fy", "cx", "cy"))
    except KeyError as e:
        raise CameraFileError(f"{where}: needs K or fx, fy, cx, cy (missing {e})") from None
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def load_cameras(path: str | Path | None = None) -> CameraRig:
    """Read a camera file (default: the shipped stereo pair)."""
    p = Path(path) if path else DEFAULT_CAMERAS
    if not p.is_file() and (CAMERAS_DIR / f"{p}.yaml").is_file():
        p = CAMERAS_DIR / f"{p}.yaml"  # a shipped rig by name: stereo, mono
    try:
        doc = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise CameraFileError(f"cannot read camera file {p}: {e}") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), list) or not doc["cameras"]:
        raise CameraFileError(f"{p}: needs a non-empty 'cameras' list")
    cams = []
    seen = set()
    for i, c in enumerate(doc["cameras"]):
        where = f"{p}: cameras[{i}]"
        if not isinstance(c, dict) or "name" not in c:
            raise CameraFileError(f"{where}: needs a name")
        name = str(c["name"])
        if name in seen:
            raise CameraFileError(f"{where}: camera {name!r} listed twice")
        seen.add(name)
        if "T_world_cam" in c:
            T = np.asarray(c["T_world_cam"], dtype=np.float64)
            if T.shape != (4, 4):
                raise CameraFileError(f"{where}: T_world_cam must be 4x4")
        elif "look_at" in c:
            la = c["look_at"]
            T = look_at(la["eye"], la["target"], la.get("up", (0.0, 0.0, 1.0)))
        else:
            raise CameraFileError(f"{where}: needs T_world_cam or look_at")
        cams.append(CameraInfo(name=name, width=int(c.get("width", 640)),
                               height=int(c.get("height", 480)), K=_K(c, where),
                               T_world_cam=T, rate_hz=float(c.get("rate_hz", 0.0))))
    return CameraRig(tuple(cams), near=float(doc.get("near", 0.05)),
                     far=float(doc.get("far", 4.0)), source=p.resolve())


def gl_view_matrix(T_world_cam: np.ndarray) -> list[float]:
    """PyBullet's view matrix (column-major 16 floats) for an OpenCV-frame camera pose."""
    T_world_gl = T_world_cam @ _CV_TO_GL
    view = np.linalg.inv(T_world_gl)
    return [float(v) for v in view.T.reshape(-1)]


def gl_projection_matrix(K: np.ndarray, width: int, height: int, near: float,
                         far: float) -> list[float]:
    """PyBullet's projection matrix (column-major) reproducing the pinhole K exactly.

    Derivation: with clip-space w = Z (depth), x_ndc = 2u/W - 1 and y_ndc = 1 - 2v/H, where
    u = fx X/Z + cx, v = fy Y/Z + cy, and the GL camera has (x, y, z) = (X, -Y, -Z).
    """
    fx, fy = K[0, 0], K[1, 1]
    # PyBullet's tiny renderer samples pixel (col, row) at screen x = col and, rows flipped,
    # y = H - 1 - row, i.e. at u = col and v = row + 1 of an unshifted pinhole; moving the
    # principal point by half a pixel puts its samples at the OpenCV pixel centres
    # (col + 0.5, row + 0.5) so that rendered pixels and projected truth agree exactly.
    cx, cy = K[0, 2] - 0.5, K[1, 2] + 0.5
    P = np.array([
        [2 * fx / width, -2 * K[0, 1] / width, 1 - 2 * cx / width, 0.0],
        [0.0, 2 * fy / height, 2 * cy / height - 1, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])
    return [float(v) for v in P.T.reshape(-1)]


def project(K: np.ndarray, T_world_cam: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """(u, v, depth) of world points. Shapes: p_world (3,) or (n, 3) -> same leading shape + (3,).

    Depth is the camera-frame z (along the optical axis); points behind the camera get a
    negative depth and meaningless (u, v).
    """
    p = np.asarray(p_world, dtype=np.float64)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    p_cam = (p - t) @ R  # R^T (p - t), row-wise
    z = p_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = p_cam @ K.T
        u = uvw[..., 0] / z
        v = uvw[..., 1] / z
    return np.stack([u, v, z], axis=-1)
