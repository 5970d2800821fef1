"""A chosen line's direction refined to the image's edges around it.

The scorer's tool line is often a short segment near the striking face whose two keypoints
are corners of the head that do not lie along its axis: a diagonal across a box head, or a
face corner joined to a band's corner. Its place is right and its direction is not (on the
evaluation videos a wrong top-1 tool line lies a median 16-35 degrees off the head's axis,
perception README, session 28). The head's long edges run along the axis, and they pass
right by such a segment. So the direction is taken from the edges in a band around the
segment: the gradient orientations there, weighted by their magnitude, vote in a window of
directions around the segment's own, and the peak wins::

    theta* = argmax_{|theta| <= W}  (h * tri_5)(theta),
    h(theta) = sum_{p in band, |theta_p - theta| < 1/2 deg} |grad I(p)|

with ``theta_p`` the edge orientation at ``p`` (the gradient's plus 90 degrees) measured
from the segment's direction, wrapped to [-90, 90). When ``|theta*|`` is within ``keep_deg``
the segment stands as it is (a right line is already along an edge, and the vote's 1-degree
bins would only add noise); otherwise it turns about its midpoint to ``theta*``, keeping its
length. Only the direction enters a line-to-line error, and the place stays the scorer's.

A short, thin object's line (the nail: 26 px long, its shaft 3 px wide) needs a finer
estimate than a 1-degree histogram of a staircase's few edge pixels gives: there
:func:`mean_edge_direction` takes the magnitude-weighted mean of the orientations in the
window, in doubled angles (an orientation and its opposite are one)::

    theta* = 1/2 atan2( sum_p w_p sin 2 theta_p, sum_p w_p cos 2 theta_p ),
    w_p = |grad I(p)| [|theta_p| <= W]

Conventions: pixels (u, v) with v down, as the images; a band is ``band_px`` to either side
of the segment and reaches ``ext`` of its length beyond each end.
"""

from __future__ import annotations

import cv2
import numpy as np

#: histogram bins of the orientation vote, degrees
_BIN_DEG = 1.0
#: the vote's smoothing over neighbouring bins (a straight edge's orientations spread over a
#: few); triangular, so that one edge's peak stays where it is
_KERNEL = np.array([1.0, 2.0, 3.0, 2.0, 1.0]) / 9.0


def edge_direction(gray: np.ndarray, a: np.ndarray, b: np.ndarray, band_px: float,
                   window_deg: float, ext: float = 0.3) -> float | None:
    """The dominant edge orientation around the segment ``a -> b``, in degrees from its own
    direction (positive: turning from +u towards +v), within ``window_deg``; None when the
    band holds no edge (a flat patch, or a segment shorter than a pixel).

    Shapes: gray (H, W) uint8 or float; a, b (2,) pixels -> a float or None.
    """
    band = _band_orientations(gray, a, b, band_px, window_deg, ext)
    if band is None:
        return None
    rel, mag = band
    bins = np.arange(-window_deg, window_deg + 1e-9, _BIN_DEG)
    hist, _ = np.histogram(rel, bins=bins, weights=mag)
    hist = np.convolve(hist, _KERNEL, mode="same")
    k = int(np.argmax(hist))
    # the peak between bins: the parabola through it and its neighbours
    frac = 0.0
    if 0 < k < len(hist) - 1:
        lo, mid, hi = hist[k - 1], hist[k], hist[k + 1]
        den = lo - 2.0 * mid + hi
        frac = float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5)) if den < 0 else 0.0
    return float(bins[k] + (0.5 + frac) * _BIN_DEG)


def mean_edge_direction(gray: np.ndarray, a: np.ndarray, b: np.ndarray, band_px: float,
                        window_deg: float, ext: float = 0.3) -> float | None:
    """The magnitude-weighted mean edge orientation (doubled angles) around the segment
    ``a -> b`` within ``window_deg`` of its own, in degrees from its direction (positive:
    turning from +u towards +v); None when the band holds no edge. Unlike the histogram's
    peak of :func:`edge_direction` it is not held to 1-degree bins, which a thin line's few
    staircase pixels fill unevenly.

    Shapes: gray (H, W) uint8 or float; a, b (2,) pixels -> a float or None.
    """
    band = _band_orientations(gray, a, b, band_px, window_deg, ext)
    if band is None:
        return None
    rel, mag = np.radians(band[0]), band[1]
    return float(0.5 * np.degrees(np.arctan2(np.sum(mag * np.sin(2.0 * rel)),
                                             np.sum(mag * np.cos(2.0 * rel)))))


def _band_orientations(gray: np.ndarray, a: np.ndarray, b: np.ndarray, band_px: float,
                       window_deg: float, ext: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The edge orientations (degrees from the segment's direction, in [-window, window]) and
    gradient magnitudes of the band around ``a -> b``; None when it holds no edge there."""
    if gray.ndim != 2:
        raise ValueError(f"gray must be (H, W), got {gray.shape}")
    if band_px <= 0 or not 0 < window_deg < 90:
        raise ValueError("band_px must be > 0 and window_deg in (0, 90)")
    a, b = np.asarray(a, np.float64).reshape(2), np.asarray(b, np.float64).reshape(2)
    d = b - a
    length = float(np.hypot(*d))
    if length < 1.0 or not np.isfinite(length):
        return None
    u = d / length
    n = np.array([-u[1], u[0]])
    # the band's grid in the segment's frame, 1 px apart, and where it falls in the image
    s = np.arange(-ext * length, (1.0 + ext) * length + 0.5, 1.0)
    o = np.arange(-band_px, band_px + 0.5, 1.0)
    ss, oo = np.meshgrid(s, o)
    x = a[0] + ss * u[0] + oo * n[0]
    y = a[1] + ss * u[1] + oo * n[1]
    h, w = gray.shape
    inside = (x >= 1) & (y >= 1) & (x <= w - 2) & (y <= h - 2)
    if not inside.any():
        return None
    # the gradient of the band's bounding box only: a whole image per line would cost more
    # than the selection
    x0, y0 = int(max(0, np.floor(x[inside].min()) - 2)), int(max(0, np.floor(y[inside].min()) - 2))
    x1, y1 = int(min(w, np.ceil(x[inside].max()) + 3)), int(min(h, np.ceil(y[inside].max()) + 3))
    roi = cv2.GaussianBlur(np.asarray(gray[y0:y1, x0:x1], np.float32), (3, 3), 0)
    gx = np.asarray(cv2.Sobel(roi, cv2.CV_32F, 1, 0, ksize=3), np.float32) / np.float32(8.0)
    gy = np.asarray(cv2.Sobel(roi, cv2.CV_32F, 0, 1, ksize=3), np.float32) / np.float32(8.0)
    mx = (x[inside] - x0).astype(np.float32)[None]
    my = (y[inside] - y0).astype(np.float32)[None]
    ex = cv2.remap(gx, mx, my, cv2.INTER_LINEAR)[0]
    ey = cv2.remap(gy, mx, my, cv2.INTER_LINEAR)[0]
    mag = np.hypot(ex, ey)
    if not (mag > 1e-6).any():
        return None
    edge = np.degrees(np.arctan2(ey, ex)) + 90.0  # an edge runs across its gradient
    rel = (edge - np.degrees(np.arctan2(u[1], u[0])) + 90.0) % 180.0 - 90.0
    keep = (np.abs(rel) <= window_deg) & (mag > 1e-6)
    if not keep.any():
        return None
    return rel[keep], mag[keep]


def snap_line(gray: np.ndarray, a: np.ndarray, b: np.ndarray, band_px: float,
              window_deg: float, keep_deg: float, ext: float = 0.3, mean: bool = False
              ) -> tuple[np.ndarray, np.ndarray]:
    """The segment ``a -> b`` turned about its midpoint to :func:`edge_direction` (``mean``:
    :func:`mean_edge_direction`), or as it is when that lies within ``keep_deg`` of its own
    direction (or there is none). Its length and midpoint are kept.

    Shapes: gray (H, W); a, b (2,) pixels -> a', b' (2,) float64.
    """
    a, b = np.asarray(a, np.float64).reshape(2), np.asarray(b, np.float64).reshape(2)
    turn = (mean_edge_direction if mean else edge_direction)(gray, a, b, band_px, window_deg, ext)
    if turn is None or abs(turn) <= keep_deg:
        return a, b
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    c, s = np.cos(np.radians(turn)), np.sin(np.radians(turn))
    half = np.array([c * half[0] - s * half[1], s * half[0] + c * half[1]])
    return mid - half, mid + half
