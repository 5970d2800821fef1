"""Image features: ORB keypoints and the patches around them.

A feature ``f_i = (x_i, y_i)`` is a descriptor part ``x_i`` (here the image patch, later encoded
by a learnable CNN, and the 256-bit ORB descriptor) and its pixel coordinates ``y_i = (u, v)``
(u right, v down; the convention of :mod:`covgs_shared.geometry`).

Shapes:
    xy      (N, 2) float32 pixels
    desc    (N, 32) uint8, the ORB descriptor bytes (256 bits)
    patches (N, P, P, 3) uint8 RGB, centred on the keypoint (border pixels replicated); with a
            context scale c > 0, (N, P, P, 6): the patch, then the c P x c P square around
            it at 1 / c resolution (:func:`extract_context`)
    motion  (N,) float32, :func:`motion_feature` of each keypoint (0 without a previous image)
    line_image (H / 2, W / 2, 3) uint8, :func:`line_image` (for scorers that read along lines)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np


@dataclass
class Features:
    """The keypoints of one camera image.

    ``size`` is the (width, height) of the image, used to normalise coordinates to [-1, 1].
    """

    xy: np.ndarray
    desc: np.ndarray
    patches: np.ndarray
    size: tuple[int, int]
    motion: np.ndarray | None = None
    xy_before: np.ndarray | None = None  # (N, 2) in the camera's previous image, NaN if lost
    line_image: np.ndarray | None = None  # the image at half resolution (line_image())
    gray: np.ndarray | None = None  # (H, W) uint8, the image itself (a line's edges: learn.edges)

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def subset(self, idx: np.ndarray) -> Features:
        m = None if self.motion is None else self.motion[idx]
        b = None if self.xy_before is None else self.xy_before[idx]
        return Features(self.xy[idx], self.desc[idx], self.patches[idx], self.size, m, b,
                        self.line_image, self.gray)

    def motion_or_zero(self) -> np.ndarray:
        return np.zeros(len(self), np.float32) if self.motion is None else self.motion

    def coords(self) -> np.ndarray:
        """Normalised coordinates in [-1, 1]: (N, 2) float32."""
        w, h = self.size
        return (self.xy / np.array([w, h], np.float32) * 2.0 - 1.0).astype(np.float32)


class FeatureExtractor:
    """ORB keypoints (OpenCV) and patches.

    ORB's Harris ranking keeps the ``max_keypoints`` strongest corners; the detector itself is
    asked for more than that (``oversample``) because its per-level quotas otherwise leave small
    bright structures such as a nail head without a keypoint at high N.
    """

    def __init__(self, max_keypoints: int = 200, patch_size: int = 16, fast_threshold: int = 12,
                 oversample: float = 1.5, grid: tuple[int, int] | None = None,
                 fine: bool = False, context: int = 0) -> None:
        if max_keypoints < 2:
            raise ValueError("max_keypoints must be at least 2")
        if patch_size < 4 or patch_size % 2:
            raise ValueError("patch_size must be even and at least 4")
        if context < 0 or context == 1:
            raise ValueError("context must be 0 (off) or a scale >= 2")
        self.max_keypoints = max_keypoints
        self.patch_size = patch_size
        self.context = int(context)
        self.channels = 6 if self.context else 3
        self.grid = grid
        # fine: also the strongest corner of every tile of the grid halved, when not already
        # taken. A tile's quota goes to its strongest corners, which crowd around one structure
        # (a nail's head and the wood beside it); a half-size tile holds the nail's shaft alone
        # and gives it a corner. The extras are capped at half of max_keypoints (the weakest
        # dropped; the sim's views use about a quarter), so ``capacity`` bounds every image.
        self.fine = bool(fine) and grid is not None
        self.capacity = max_keypoints + (max_keypoints // 2 if self.fine else 0)
        if grid is not None:
            # a quota per image tile: a strongly textured background (sand, clutter) otherwise
            # takes every keypoint of the budget and small objects such as a nail head get none
            self._orb = cv2.ORB.create(
                nfeatures=int(max_keypoints * 8), scaleFactor=1.3, nlevels=3, edgeThreshold=8,
                patchSize=15, fastThreshold=min(fast_threshold, 5))
        else:
            self._orb = cv2.ORB.create(
                nfeatures=int(max_keypoints * oversample), scaleFactor=1.3, nlevels=4,
                edgeThreshold=15, patchSize=15, fastThreshold=fast_threshold,
            )

    def __call__(self, image_rgb: np.ndarray, exclude: np.ndarray | None = None) -> Features:
        """One HxWx3 uint8 RGB image -> its :class:`Features` (at most ``max_keypoints``).
        ``exclude`` (H, W) bool: pixels where no keypoint may lie (the robot's own body, from
        the source's self mask); the budget goes to the rest of the image."""
        img = np.ascontiguousarray(image_rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"expected an HxWx3 uint8 RGB image, got {img.shape} {img.dtype}")
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        allowed = None
        if exclude is not None:
            if exclude.shape != gray.shape:
                raise ValueError(f"exclude must be {gray.shape}, got {exclude.shape}")
            allowed = np.where(exclude, 0, 255).astype(np.uint8)
        kps, desc = self._orb.detectAndCompute(gray, allowed)
        h, w = gray.shape
        if desc is None or not kps:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8),
                            np.zeros((0, self.patch_size, self.patch_size, self.channels),
                                     np.uint8), (w, h))
        resp = np.array([k.response for k in kps], np.float32)
        pts = np.asarray(cv2.KeyPoint.convert(kps), np.float32).reshape(-1, 2)
        if self.grid is None:
            order = np.argsort(-resp, kind="stable")[: self.max_keypoints]
        else:
            order = grid_order(pts, resp, (w, h), self.grid, self.max_keypoints)
            if self.fine:
                gx, gy = self.grid
                extra = grid_order(pts, resp, (w, h), (2 * gx, 2 * gy), 4 * gx * gy, fill=False)
                extra = extra[~np.isin(extra, order)][: self.capacity - len(order)]
                order = np.concatenate([order, extra])
        xy = np.ascontiguousarray(pts[order])
        patches = extract_patches(img, xy, self.patch_size)
        if self.context:
            ctx = extract_context(img, xy, self.patch_size, self.context)
            patches = np.ascontiguousarray(np.concatenate([patches, ctx], axis=-1))
        return Features(xy, desc[order], patches, (w, h))


def grid_order(xy: np.ndarray, resp: np.ndarray, size: tuple[int, int], grid: tuple[int, int],
               k: int, fill: bool = True) -> np.ndarray:
    """Up to ``k`` keypoint indices: the strongest ``k / tiles`` of every tile of a
    ``grid = (columns, rows)`` partition, then (``fill``) the strongest of the rest.
    (N, 2), (N,) -> (<=k,)."""
    w, h = size
    gx, gy = grid
    tile = (np.minimum(xy[:, 1] * gy // h, gy - 1) * gx
            + np.minimum(xy[:, 0] * gx // w, gx - 1)).astype(np.int64)
    per = max(1, k // (gx * gy))
    by_resp = np.argsort(-resp, kind="stable")
    # a keypoint's rank among the stronger ones of its tile: the strength order grouped by
    # tile (stable, so each group stays in strength order), then the place within its group
    # (a loop over the detector's thousands of keypoints took 5 ms an image)
    grouped = by_resp[np.argsort(tile[by_resp], kind="stable")]
    starts = np.flatnonzero(np.r_[True, np.diff(tile[grouped]) != 0])
    group_start = np.repeat(starts, np.diff(np.r_[starts, len(grouped)]))
    rank_in_tile = np.empty(len(resp), np.int64)
    rank_in_tile[grouped] = np.arange(len(grouped)) - group_start
    first = by_resp[rank_in_tile[by_resp] < per]
    if not fill:
        return first[:k]
    rest = by_resp[rank_in_tile[by_resp] >= per]
    return np.concatenate([first, rest])[:k]


def extract_patches(image: np.ndarray, xy: np.ndarray, size: int) -> np.ndarray:
    """Square patches centred on ``xy`` (nearest pixel), edges replicated.

    Shapes: image (H, W, C), xy (N, 2) -> (N, size, size, C).
    """
    half = size // 2
    pad = cv2.copyMakeBorder(image, half, half, half, half, cv2.BORDER_REPLICATE)
    c = np.rint(xy).astype(np.int64)
    h, w = image.shape[:2]
    cu = np.clip(c[:, 0], 0, w - 1)
    cv = np.clip(c[:, 1], 0, h - 1)
    n_ch = pad.shape[2] if pad.ndim == 3 else 1
    # every window of the padded image as a view, each of its rows ``size * C`` contiguous
    # bytes, so the gather copies rows, not pixels (10x faster than indexing every pixel)
    rows = pad.reshape(pad.shape[0], -1)
    win = np.lib.stride_tricks.sliding_window_view(rows, (size, size * n_ch))[:, ::n_ch]
    out = win[cv, cu].reshape(len(c), size, size, *image.shape[2:])
    return np.ascontiguousarray(out)


def extract_context(image: np.ndarray, xy: np.ndarray, size: int, scale: int) -> np.ndarray:
    """What lies around each keypoint: the ``scale * size`` square centred on it, area-averaged
    down to ``size x size`` (from the image at ``1 / scale`` resolution).

    A 16 px patch at the bottom rim of a hammer's head looks like the top rim; which end the
    handle is nearer, and so which one strikes, shows only at a few times that width.

    Shapes: image (H, W, C), xy (N, 2) pixels -> (N, size, size, C).
    """
    h, w = image.shape[:2]
    small = cv2.resize(np.ascontiguousarray(image), (max(1, w // scale), max(1, h // scale)),
                       interpolation=cv2.INTER_AREA)
    # pixel centres: x in the image is (x + 0.5) / scale - 0.5 in the small one
    return extract_patches(small, (np.asarray(xy, np.float32) + 0.5) / scale - 0.5, size)


def line_image(image_rgb: np.ndarray) -> np.ndarray:
    """The image the line scorer samples along lines: half the resolution (area-averaged),
    which is plenty for colours along a line of 12 px or more, and a quarter of the memory
    when a training frame keeps one. (H, W, 3) uint8 -> (H // 2, W // 2, 3) uint8."""
    h, w = image_rgb.shape[:2]
    return cv2.resize(np.ascontiguousarray(image_rgb), (max(1, w // 2), max(1, h // 2)),
                      interpolation=cv2.INTER_AREA)


def desc_bits(desc: np.ndarray) -> np.ndarray:
    """ORB bytes -> bits in {-1, 1}: (N, 32) uint8 -> (N, 256) float32."""
    return np.unpackbits(desc, axis=1).astype(np.float32) * 2.0 - 1.0


#: the time base of :func:`motion_feature`: a feature's displacement over this many seconds
MOTION_DT = 0.1


def motion_feature(disp_px: np.ndarray, dt: float, size: tuple[int, int]) -> np.ndarray:
    """How fast features move, as the network sees it: ``log(1 + d)`` with ``d`` the
    displacement over :data:`MOTION_DT` seconds in pixels of a 640 x 480 view of the scene
    (so a demonstration at 20 fps and a robot stream at 10 Hz, or another resolution, agree).
    Non-finite displacements (lost tracks) count as still.

    Shapes: disp_px (N,) pixels over ``dt`` seconds -> (N,) float32.
    """
    if dt <= 0:
        raise ValueError("dt must be positive")
    scale = float(np.hypot(*size)) / 800.0
    d = np.where(np.isfinite(disp_px), np.abs(disp_px), 0.0) * (MOTION_DT / dt) / scale
    return np.log1p(d).astype(np.float32)


_LK: dict[str, Any] = {"winSize": (21, 21), "maxLevel": 3,
                       "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)}


def track_checked(g0: np.ndarray, g1: np.ndarray, pts: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade from ``g0`` to ``g1`` with a forward-backward check: a point is
    kept when the track back from ``g1`` lands within 1 px of where it started. (The
    demonstrations' tracks and the run-time motion input both use it, so they agree.)

    Shapes: g0, g1 (H, W) uint8; pts (N, 2) pixels -> positions in g1 (N, 2) float32, ok (N,).
    """
    p0 = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
    if len(p0) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, **_LK)
    bwd, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, fwd, None, **_LK)
    ok = (st1[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((bwd - p0)[:, 0], axis=-1) < 1.0)
    return fwd[:, 0], ok


def positions_before(prev_gray: np.ndarray, gray: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Where each keypoint of ``gray`` was in ``prev_gray``: :func:`track_checked` from the
    current image back to the previous one, NaN where the track is lost.

    Shapes: prev_gray, gray (H, W) uint8; xy (N, 2) pixels -> (N, 2) pixels.
    """
    back, ok = track_checked(gray, prev_gray, xy)
    return np.where(ok[:, None], back, np.nan).astype(np.float32)

