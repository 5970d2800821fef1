"""Two views' picks chosen together: the epipolar consistency of a stereo pair.

Each camera's scorer ranks its own image's instances, and its top-1 is often a near-tie
with the right one (hammer C: the right point-to-point instance is among a camera's top 16
in over 90% of the evaluation frames, its top-1 in 72%). The two views see the same scene,
so a right pair of picks is the same physical points seen twice, and a pixel in one image
lies on the epipolar line of its twin in the other. The pair chosen is the MAP one, the
two views' selection probabilities times a Gaussian likelihood of their epipolar distance::

    (i*, j*) = argmin_{i, j}  -log p_L(i) - log p_R(j) + 1/2 min(D_ij, D_max)

    D_ij = 1 / |G| sum_{g in G} (d_g(i, j) / sigma_g)^2

over the top instances ``i`` of the left view and ``j`` of the right, ``G`` the instance's
primitives (a point, a line) that have a ``sigma_g > 0``. ``d_g`` is a point's symmetric
epipolar distance (pixels), and for a line the mean over its two endpoints, paired the way
that gives the smaller one (a line's points are interchangeable, and the views list them
each in their own order). ``D_max`` caps the penalty: when no pair is consistent (an
occluded view) the scores decide alone. Edges of a hammer's head are its silhouette, which
the two views see at different points of the head, so a line's distance is looser than a
point's (the tool line's median distance when both views are right: 10-14 px, a point's 3-5).

Conventions: ``T_world_cam`` is the camera-to-world transform of an OpenCV camera frame (x
right, y down, z forward), ``K`` its intrinsics; ``F_right_left`` takes a left pixel to its
epipolar line in the right image, ``x_R^T F_right_left x_L = 0`` on homogeneous pixels.
Images carry undistorted pixels here (``dist`` nil or zero): points of a distorted image
are undistorted first (:func:`undistort`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

D_MAX = 25.0  # the cap of D: five sigmas, 12.5 nats


@dataclass(frozen=True)
class CameraModel:
    """What the epipolar geometry needs of a camera. K (3, 3); T_world_cam (4, 4); dist
    (k,) OpenCV distortion coefficients or None (undistorted)."""

    K: np.ndarray
    T_world_cam: np.ndarray
    dist: np.ndarray | None = None

    def __post_init__(self) -> None:
        if np.shape(self.K) != (3, 3):
            raise ValueError(f"K must be 3 x 3, got {np.shape(self.K)}")
        if np.shape(self.T_world_cam) != (4, 4):
            raise ValueError(f"T_world_cam must be 4 x 4, got {np.shape(self.T_world_cam)}")

    @property
    def distorted(self) -> bool:
        return self.dist is not None and bool(np.any(np.asarray(self.dist) != 0))


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def fundamental(left: CameraModel, right: CameraModel) -> np.ndarray:
    """``F_right_left = K_R^-T [t]_x R K_L^-1`` with ``(R, t) = T_right_left``, the left
    camera's frame in the right's. Shapes: -> (3, 3)."""
    T_right_left = np.linalg.inv(np.asarray(right.T_world_cam, np.float64)) \
        @ np.asarray(left.T_world_cam, np.float64)
    R, t = T_right_left[:3, :3], T_right_left[:3, 3]
    if float(np.linalg.norm(t)) < 1e-9:
        raise ValueError("the two cameras are at one place: no epipolar geometry")
    E = _skew(t) @ R
    return np.linalg.inv(np.asarray(right.K, np.float64)).T @ E \
        @ np.linalg.inv(np.asarray(left.K, np.float64))


def undistort(cam: CameraModel, y: np.ndarray) -> np.ndarray:
    """Pixels ``y`` (..., 2) of a distorted image as the undistorted image would have them
    (the same K); unchanged for an undistorted camera."""
    y = np.asarray(y, np.float64)
    if not cam.distorted or y.size == 0:
        return y
    out = cv2.undistortPoints(y.reshape(-1, 1, 2), np.asarray(cam.K, np.float64),
                              np.asarray(cam.dist, np.float64), P=np.asarray(cam.K, np.float64))
    return out.reshape(y.shape)


def triangulate(left: CameraModel, right: CameraModel, y_left: np.ndarray,
                y_right: np.ndarray) -> np.ndarray:
    """The world point seen at pixel ``y_left`` in ``left`` and ``y_right`` in ``right``: the
    linear (DLT) least-squares solution of ``y ~ K [R | t] X`` in both views, with
    ``[R | t] = T_cam_world``, the pixels undistorted first. Non-finite pixels give NaN.

    Shapes: y_left, y_right (..., 2) -> (..., 3) metres in the world frame."""
    yl = np.asarray(y_left, np.float64)
    yr = np.asarray(y_right, np.float64)
    if yl.shape != yr.shape or yl.shape[-1:] != (2,):
        raise ValueError(f"triangulate needs two (..., 2) pixel arrays of one shape, got "
                         f"{yl.shape} and {yr.shape}")
    lead = yl.shape[:-1]
    yl, yr = yl.reshape(-1, 2), yr.reshape(-1, 2)
    finite = np.isfinite(yl).all(-1) & np.isfinite(yr).all(-1)
    out = np.full((len(yl), 3), np.nan)
    if finite.any():
        rows = []
        for cam, y in ((left, undistort(left, yl[finite])), (right, undistort(right, yr[finite]))):
            P = np.asarray(cam.K, np.float64) @ np.linalg.inv(
                np.asarray(cam.T_world_cam, np.float64))[:3]
            rows += [y[:, :1] * P[2] - P[0], y[:, 1:] * P[2] - P[1]]
        A = np.stack(rows, axis=1)  # (n, 4, 4): A X = 0 for homogeneous X
        X = np.linalg.svd(A)[2][:, -1]
        out[finite] = X[:, :3] / X[:, 3:]
    return out.reshape(*lead, 3)


def epipolar_distance(F_right_left: np.ndarray, y_left: np.ndarray, y_right: np.ndarray
                      ) -> np.ndarray:
    """Symmetric epipolar distance (pixels): the mean of the right point's distance from the
    left point's epipolar line and the left point's from the right's.

    Shapes: y_left, y_right (..., 2) -> (...)."""
    F = np.asarray(F_right_left, np.float64)
    hl = np.concatenate([y_left, np.ones_like(y_left[..., :1])], axis=-1)
    hr = np.concatenate([y_right, np.ones_like(y_right[..., :1])], axis=-1)
    l_r = hl @ F.T  # the left points' lines in the right image
    l_l = hr @ F  # the right points' lines in the left image
    alg = np.abs((l_r * hr).sum(-1))
    d_r = alg / np.maximum(np.hypot(l_r[..., 0], l_r[..., 1]), 1e-12)
    d_l = alg / np.maximum(np.hypot(l_l[..., 0], l_l[..., 1]), 1e-12)
    return 0.5 * (d_r + d_l)


def pair_distance(F_right_left: np.ndarray, px_left: np.ndarray, px_right: np.ndarray,
                  groups: Sequence[Sequence[int]], sigmas: Sequence[float]) -> np.ndarray:
    """``D`` of the module doc for every pair of a left and a right instance.

    Shapes: px_left (p, k, 2), px_right (q, k, 2) node pixels; groups the primitives' node
    indices (a point one, a line two), sigmas one per group (px; 0: left out) -> (p, q).
    All zeros when every sigma is 0."""
    pl = np.asarray(px_left, np.float64)[:, None]  # (p, 1, k, 2)
    pr = np.asarray(px_right, np.float64)[None]  # (1, q, k, 2)
    total = np.zeros((pl.shape[0], pr.shape[1]))
    used = 0
    for g, s in zip(groups, sigmas, strict=True):
        if s <= 0:
            continue
        g = list(g)
        if len(g) == 1:
            d = epipolar_distance(F_right_left, pl[..., g[0], :], pr[..., g[0], :])
        elif len(g) == 2:
            a, b = g
            same = 0.5 * (epipolar_distance(F_right_left, pl[..., a, :], pr[..., a, :])
                          + epipolar_distance(F_right_left, pl[..., b, :], pr[..., b, :]))
            swap = 0.5 * (epipolar_distance(F_right_left, pl[..., a, :], pr[..., b, :])
                          + epipolar_distance(F_right_left, pl[..., b, :], pr[..., a, :]))
            d = np.minimum(same, swap)
        else:
            raise ValueError(f"a primitive has one node or two, got {len(g)}")
        total += (d / s) ** 2
        used += 1
    return total / max(used, 1)


def joint_pick(probs_left: np.ndarray, probs_right: np.ndarray, D: np.ndarray,
               d_max: float = D_MAX) -> tuple[int, int]:
    """The pair ``(i, j)`` of least ``-log p_L(i) - log p_R(j) + min(D_ij, d_max) / 2``; the
    first in row-major order on a tie (with D all zero: each view's own top-1).

    Shapes: probs_left (p,), probs_right (q,), D (p, q)."""
    pl = np.log(np.maximum(np.asarray(probs_left, np.float64), 1e-30))
    pr = np.log(np.maximum(np.asarray(probs_right, np.float64), 1e-30))
    D = np.asarray(D, np.float64)
    if D.shape != (len(pl), len(pr)):
        raise ValueError(f"D must be {len(pl)} x {len(pr)}, got {D.shape}")
    cost = -pl[:, None] - pr[None, :] + 0.5 * np.minimum(D, d_max)
    i, j = np.unravel_index(int(np.argmin(cost)), cost.shape)
    return int(i), int(j)
