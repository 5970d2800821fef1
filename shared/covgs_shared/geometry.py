"""Image geometry shared by perception (the learned errors), the oracle and evaluation.

Pure numpy; every function takes batches: leading dimensions ``...`` broadcast.

Convention (all functions):
    Pixel coordinates ``y = (u, v)``: u to the right, v down. Homogeneous ``(u, v, 1)``.
    A line ``l = (a, b, c)`` with ``a u + b v + c = 0``, normalised so that ``a^2 + b^2 = 1``;
    ``l . (u, v, 1)`` is then the signed pixel distance of a point to the line.
    The direction of the line through ``y1`` then ``y2`` is ``d = y2 - y1``, and
    ``l = y1 x y2 / |d|`` has ``(a, b) = (-d_v, d_u) / |d|``.
    Lines in errors are *unoriented* features (the two points of a line are interchangeable),
    so every psi here first orients its lines canonically, which keeps the sign of the error
    stable when a selector lists a line's points the other way round.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9


def homogeneous(y: np.ndarray) -> np.ndarray:
    """(..., 2) pixels -> (..., 3) homogeneous ``(u, v, 1)``."""
    y = np.asarray(y, dtype=np.float64)
    if y.shape[-1] != 2:
        raise ValueError(f"expected (..., 2) pixel coordinates, got {y.shape}")
    return np.concatenate([y, np.ones((*y.shape[:-1], 1))], axis=-1)


def orient_down(y1: np.ndarray, y2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order each pair so that the direction ``y2 - y1`` points down the image (+v), ties +u.

    Shapes: y1, y2 (..., 2) -> same.
    """
    y1 = np.asarray(y1, dtype=np.float64)
    y2 = np.asarray(y2, dtype=np.float64)
    d = y2 - y1
    flip = (d[..., 1] < 0) | ((d[..., 1] == 0) & (d[..., 0] < 0))
    f = flip[..., None]
    return np.where(f, y2, y1), np.where(f, y1, y2)


def line_through(y1: np.ndarray, y2: np.ndarray) -> np.ndarray:
    """The normalised line ``y1 x y2`` through two pixels.

    Shapes: y1, y2 (..., 2) -> (..., 3). Coincident points give a zero line.
    """
    l = np.cross(homogeneous(y1), homogeneous(y2))
    n = np.linalg.norm(l[..., :2], axis=-1, keepdims=True)
    return l / np.maximum(n, _EPS)


def psi_point_to_point(y_tool: np.ndarray, y_target: np.ndarray) -> np.ndarray:
    """Point-to-point error ``e = y_target - y_tool`` in pixels.

    Shapes: (..., 2), (..., 2) -> (..., 2).
    """
    return np.asarray(y_target, dtype=np.float64) - np.asarray(y_tool, dtype=np.float64)


def psi_point_to_line(y: np.ndarray, ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
    """Signed pixel distance of ``y`` to the line through ``ya, yb`` (oriented down).

    Shapes: (..., 2) x3 -> (..., 1).
    """
    ya, yb = orient_down(ya, yb)
    l = line_through(ya, yb)
    return np.sum(l * homogeneous(y), axis=-1, keepdims=True)


def psi_parallel(y1: np.ndarray, y2: np.ndarray, y3: np.ndarray, y4: np.ndarray) -> np.ndarray:
    """Line-to-line parallelism ``m_w`` of the tool line (y1, y2) and the target line (y3, y4).

    With both lines normalised, their meeting point ``m = l1 x l2`` has third coordinate
    ``m_w = a1 b2 - b1 a2 = sin(angle from the tool line to the target line)``: zero when the
    lines are parallel, scale-free. The target line is oriented down the image and the tool
    line so that it points along the target line, so ``m_w`` is continuous in (-1, 1) and its
    sign does not depend on the order the points are listed in.

    Shapes: (..., 2) x4 -> (..., 1).
    """
    y3, y4 = orient_down(y3, y4)
    y1 = np.asarray(y1, dtype=np.float64)
    y2 = np.asarray(y2, dtype=np.float64)
    d_tool = y2 - y1
    d_target = y4 - y3
    flip = (np.sum(d_tool * d_target, axis=-1) < 0)[..., None]
    y1, y2 = np.where(flip, y2, y1), np.where(flip, y1, y2)
    l1 = line_through(y1, y2)
    l2 = line_through(y3, y4)
    m_w = l1[..., 0] * l2[..., 1] - l1[..., 1] * l2[..., 0]
    return m_w[..., None]


def psi_collinear(y1: np.ndarray, y2: np.ndarray, y3: np.ndarray, y4: np.ndarray) -> np.ndarray:
    """Collinearity ``[l1 . y3, l1 . y4]``: pixel distances of the target line's points to the
    tool line (oriented down). Shapes: (..., 2) x4 -> (..., 2)."""
    y1, y2 = orient_down(y1, y2)
    y3, y4 = orient_down(y3, y4)
    l1 = line_through(y1, y2)[..., None, :]
    pts = homogeneous(np.stack([y3, y4], axis=-2))
    return np.sum(l1 * pts, axis=-1)


def line_angle_deg(y1: np.ndarray, y2: np.ndarray, y3: np.ndarray, y4: np.ndarray) -> np.ndarray:
    """Unsigned angle in degrees in [0, 90] between two unoriented image lines. (...,2)x4 -> (...)."""
    d1 = np.asarray(y2, dtype=np.float64) - np.asarray(y1, dtype=np.float64)
    d2 = np.asarray(y4, dtype=np.float64) - np.asarray(y3, dtype=np.float64)
    # atan2 of |cross| and |dot| stays accurate near 0 degrees, where arccos does not
    cross = np.abs(d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0])
    dot = np.abs(np.sum(d1 * d2, axis=-1))
    return np.degrees(np.arctan2(cross, dot))


def point_to_segment_distance(y: np.ndarray, ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
    """Pixel distance of ``y`` to the segment [ya, yb]. (..., 2) x3 -> (...)."""
    y = np.asarray(y, dtype=np.float64)
    ya = np.asarray(ya, dtype=np.float64)
    yb = np.asarray(yb, dtype=np.float64)
    d = yb - ya
    t = np.sum((y - ya) * d, axis=-1) / np.maximum(np.sum(d * d, axis=-1), _EPS)
    t = np.clip(t, 0.0, 1.0)[..., None]
    return np.linalg.norm(y - (ya + t * d), axis=-1)


def project(K: np.ndarray, T_world_cam: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """Pinhole projection of world points into a camera.

    Convention: ``T_world_cam`` maps camera-frame points to the world (OpenCV camera frame:
    x right, y down, z forward); returns ``(u, v, depth)`` with depth the camera-frame z.

    Shapes: K (3, 3), T_world_cam (4, 4), p_world (..., 3) -> (..., 3).
    """
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_world_cam (4, 4); got {K.shape}, {T.shape}")
    p = np.asarray(p_world, dtype=np.float64)
    R_cam_world = T[:3, :3].T
    p_cam = (p - T[:3, 3]) @ R_cam_world.T
    z = p_cam[..., 2:3]
    uv = (p_cam @ K.T)[..., :2] / np.where(np.abs(z) < _EPS, _EPS, z)
    return np.concatenate([uv, z], axis=-1)


def projected_radius(K: np.ndarray, radius_m: float, depth_m: np.ndarray) -> np.ndarray:
    """A sphere radius at a depth, in pixels (mean focal length). -> (...)."""
    f = 0.5 * (float(K[0, 0]) + float(K[1, 1]))
    return f * radius_m / np.maximum(np.asarray(depth_m, dtype=np.float64), _EPS)
