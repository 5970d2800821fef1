"""A chosen point moved to the centre of the blob it sits on.

ORB keypoints are corners: a point feature of a small round part (the nail's head) lands on
its outline, a few pixels from the centre a point-to-point constraint means (the nail's top).
Per camera the miss is small, but the two views' misses need not agree: on the hammering
scene the target keypoints sit 4.6 px right of the top in one view and 7.5 px to its left in
the other, which puts the point the robot is driven to 15 mm from the nail's top in 3-D, most
of a 20 mm striking face's radius (session 36). A blob's centre is where the scale-normalised
Laplacian of Gaussian peaks (Lindeberg's scale-space blob detector)::

    q* = argmax_{|q - p| <= R, sigma in S}  sigma^2 |(nabla^2 G_sigma * I)(q)|

over the pixels ``q`` within ``R`` of the chosen point ``p`` and the scales ``S``; bright and
dark blobs alike (the absolute response). Only worth it for a point that stands still: a
moving tool's point is on a part seen from every side, whose blob is not its centre (on the
evaluation videos it moved the face centre's pick further off, session 36).

Conventions: pixels (u, v) with v down, as the images; ``R`` and ``S`` in pixels of the
image given.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

#: the blob scales tried, in px of a 640 x 480 view: the nail's head is 10 px across there
SIGMAS_PX = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
#: a response this small is no blob (grey levels 0-255; the nail's head gives 35-45)
_FLAT = 1e-3


def blob_centre(gray: np.ndarray, p: np.ndarray, radius_px: float,
                sigmas_px: Sequence[float] = SIGMAS_PX) -> np.ndarray:
    """The centre of the strongest blob within ``radius_px`` of ``p``.

    Shapes: gray (H, W) any dtype, p (2,) -> (2,) float64, a pixel centre. With no pixel of
    the image within the radius (``p`` far outside it) or no blob there (a flat patch) ``p``
    comes back as it was.
    """
    gray = np.asarray(gray)
    p = np.asarray(p, np.float64)
    if gray.ndim != 2 or p.shape != (2,):
        raise ValueError(f"blob_centre needs gray (H, W) and p (2,), got {gray.shape}, {p.shape}")
    if radius_px <= 0 or not sigmas_px:
        raise ValueError(f"blob_centre needs radius_px > 0 and scales, got {radius_px}, "
                         f"{list(sigmas_px)}")
    h, w = gray.shape
    # the crop reaches 3 sigma beyond the search disc so that the blur sees the whole blob
    m = int(np.ceil(radius_px + 3 * max(sigmas_px))) + 1
    x0, y0 = int(round(p[0])), int(round(p[1]))
    xa, xb, ya, yb = max(0, x0 - m), min(w, x0 + m + 1), max(0, y0 - m), min(h, y0 + m + 1)
    if xa >= xb or ya >= yb:
        return p.copy()
    crop = gray[ya:yb, xa:xb].astype(np.float32)
    vv, uu = np.mgrid[ya:yb, xa:xb]
    inside = (uu - p[0]) ** 2 + (vv - p[1]) ** 2 <= radius_px ** 2
    if not inside.any():
        return p.copy()
    best, out = -1.0, p.copy()
    for s in sigmas_px:
        blurred = cv2.GaussianBlur(crop, (0, 0), float(s), borderType=cv2.BORDER_REFLECT)
        response = np.where(inside, float(s) ** 2 * np.abs(cv2.Laplacian(blurred, cv2.CV_32F)),
                            -1.0)
        i = np.unravel_index(int(np.argmax(response)), response.shape)
        if response[i] > best:
            best, out = float(response[i]), np.array([uu[i], vv[i]], np.float64)
    return out if best > _FLAT else p.copy()
