"""Image features: ORB keypoints and the patches around them.

A feature ``f_i = (x_i, y_i)`` is a descriptor part ``x_i`` (here the image patch, later encoded
by a learnable CNN, and the 256-bit ORB descriptor) and its pixel coordinates ``y_i = (u, v)``
(u right, v down; the convention of :mod:`covgs_shared.geometry`).

Shapes:
    xy      (N, 2) float32 pixels
    desc    (N, 32) uint8, the ORB descriptor bytes (256 bits)
    patches (N, P, P, 3) uint8 RGB, centred on the keypoint (border pixels replicated)
"""

from __future__ import annotations

from dataclasses import dataclass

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

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def subset(self, idx: np.ndarray) -> Features:
        return Features(self.xy[idx], self.desc[idx], self.patches[idx], self.size)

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
                 oversample: float = 1.5, grid: tuple[int, int] | None = None) -> None:
        if max_keypoints < 2:
            raise ValueError("max_keypoints must be at least 2")
        if patch_size < 4 or patch_size % 2:
            raise ValueError("patch_size must be even and at least 4")
        self.max_keypoints = max_keypoints
        self.patch_size = patch_size
        self.grid = grid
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

    def __call__(self, image_rgb: np.ndarray) -> Features:
        """One HxWx3 uint8 RGB image -> its :class:`Features` (at most ``max_keypoints``)."""
        img = np.ascontiguousarray(image_rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"expected an HxWx3 uint8 RGB image, got {img.shape} {img.dtype}")
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        kps, desc = self._orb.detectAndCompute(gray, None)
        h, w = gray.shape
        if desc is None or not kps:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8),
                            np.zeros((0, self.patch_size, self.patch_size, 3), np.uint8), (w, h))
        resp = np.array([k.response for k in kps], np.float32)
        if self.grid is None:
            order = np.argsort(-resp, kind="stable")[: self.max_keypoints]
        else:
            pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
            order = grid_order(pts, resp, (w, h), self.grid, self.max_keypoints)
        xy = np.array([kps[i].pt for i in order], np.float32).reshape(-1, 2)
        return Features(xy, desc[order], extract_patches(img, xy, self.patch_size), (w, h))


def grid_order(xy: np.ndarray, resp: np.ndarray, size: tuple[int, int], grid: tuple[int, int],
               k: int) -> np.ndarray:
    """Up to ``k`` keypoint indices: the strongest ``k / tiles`` of every tile of a
    ``grid = (columns, rows)`` partition, then the strongest of the rest. (N, 2), (N,) -> (<=k,)."""
    w, h = size
    gx, gy = grid
    tile = (np.minimum(xy[:, 1] * gy // h, gy - 1) * gx
            + np.minimum(xy[:, 0] * gx // w, gx - 1)).astype(np.int64)
    per = max(1, k // (gx * gy))
    by_resp = np.argsort(-resp, kind="stable")
    rank_in_tile = np.zeros(len(resp), np.int64)
    seen: dict[int, int] = {}
    for i in by_resp:
        t = int(tile[i])
        rank_in_tile[i] = seen.get(t, 0)
        seen[t] = rank_in_tile[i] + 1
    first = by_resp[rank_in_tile[by_resp] < per]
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
    off = np.arange(size) - half
    rows = (cv[:, None] + half + off[None, :])[:, :, None]
    cols = (cu[:, None] + half + off[None, :])[:, None, :]
    return np.ascontiguousarray(pad[rows, cols])


def desc_bits(desc: np.ndarray) -> np.ndarray:
    """ORB bytes -> bits in {-1, 1}: (N, 32) uint8 -> (N, 256) float32."""
    return np.unpackbits(desc, axis=1).astype(np.float32) * 2.0 - 1.0
