"""Whether a selection is right, from the simulator's ground truth (for evaluation only).

A selected instance is *correct* (the test of the learning issue):

* point: the feature lies within the projected region of its truth point, the truth radius
  projected at the point's depth plus ``MARGIN_PX`` pixels;
* line: both points lie within the projected tube of the truth axis (the axis segment, radius
  projected at the axis' mean depth plus ``MARGIN_PX``), and the line's direction is within
  ``ANGLE_DEG`` degrees of the projected axis.

Used by the selection evaluation (``covgs eval selection``) and by the trial runner, which
reports how often the selection the controller servoed on was right.
"""

from __future__ import annotations

import numpy as np

from covgs_shared import geometry
from covgs_shared.messages import Truth
from covgs_shared.task import ConstraintSpec

MARGIN_PX = 4.0
ANGLE_DEG = 10.0

__all__ = ["ANGLE_DEG", "MARGIN_PX", "correct", "correct_parts", "in_tube", "line_ok",
           "part_misses", "point_ok", "truth_px"]


def truth_px(truth: Truth, cam: str, name: str) -> np.ndarray:
    """(u, v, depth) of the truth point ``name`` in camera ``cam``."""
    return np.asarray(truth.points_px[cam][name], np.float64)


def point_ok(y: np.ndarray, truth: Truth, cam: str, K: np.ndarray, name: str) -> bool:
    p = truth_px(truth, cam, name)
    r = float(geometry.projected_radius(K, truth.radii[name], p[2])) + MARGIN_PX
    return bool(np.linalg.norm(np.asarray(y, np.float64) - p[:2]) <= r)


def in_tube(y: np.ndarray, truth: Truth, cam: str, K: np.ndarray, name: str) -> np.ndarray:
    """Which of the points ``y`` (n, 2) lie within the projected tube of the truth axis
    ``name`` (its segment, radius at the axis' mean depth plus ``MARGIN_PX``). -> (n,) bool."""
    a = truth_px(truth, cam, f"{name}.from")
    b = truth_px(truth, cam, f"{name}.to")
    r = float(geometry.projected_radius(K, truth.radii[name], 0.5 * (a[2] + b[2]))) + MARGIN_PX
    d = geometry.point_to_segment_distance(np.asarray(y, np.float64).reshape(-1, 2), a[:2], b[:2])
    return np.asarray(d) <= r


def line_ok(ya: np.ndarray, yb: np.ndarray, truth: Truth, cam: str, K: np.ndarray,
            name: str) -> bool:
    a = truth_px(truth, cam, f"{name}.from")
    b = truth_px(truth, cam, f"{name}.to")
    ang = float(geometry.line_angle_deg(ya, yb, a[:2], b[:2]))
    return bool(in_tube(np.stack([ya, yb]), truth, cam, K, name).all() and ang <= ANGLE_DEG)


def correct_parts(spec: ConstraintSpec, pixels: np.ndarray, truth: Truth, cam: str,
                  K: np.ndarray) -> tuple[bool, bool]:
    """Whether the tool's part and the target's part of one instance's pixels (k, 2), in node
    order, are each right (the tests of the module doc). A trial's record keeps them apart
    because a selection that goes wrong at the nail can lose either side: the tool that moves,
    or the target that the tool then covers."""
    px = np.asarray(pixels, np.float64)
    if not np.isfinite(px).all():
        return False, False
    if spec.kind == "point_to_point":
        return (point_ok(px[0], truth, cam, K, spec.tool),
                point_ok(px[1], truth, cam, K, spec.target))
    if spec.kind == "point_to_line":
        return (point_ok(px[0], truth, cam, K, spec.tool),
                line_ok(px[1], px[2], truth, cam, K, spec.target))
    return (line_ok(px[0], px[1], truth, cam, K, spec.tool),
            line_ok(px[2], px[3], truth, cam, K, spec.target))


def part_misses(spec: ConstraintSpec, pixels: np.ndarray, truth: Truth, cam: str
                ) -> dict[str, float]:
    """How far each part of one instance's pixels (k, 2), in node order, lies from its truth:
    ``{tool,target}_angle_deg`` for a line part (its image angle to the projection of its truth
    axis, in [0, 90]) and ``{tool,target}_offset_px`` for a point part (its pixel distance to
    its truth point); NaN for non-finite pixels. Beside the pass/fail of
    :func:`correct_parts` they tell a choice a few degrees or pixels off, which the test
    passes, from one on its truth."""
    px = np.asarray(pixels, np.float64)

    def angle(ya: np.ndarray, yb: np.ndarray, name: str) -> float:
        if not (np.isfinite(ya).all() and np.isfinite(yb).all()):
            return float("nan")
        a = truth_px(truth, cam, f"{name}.from")
        b = truth_px(truth, cam, f"{name}.to")
        return float(geometry.line_angle_deg(ya, yb, a[:2], b[:2]))

    def offset(y: np.ndarray, name: str) -> float:
        if not np.isfinite(y).all():
            return float("nan")
        return float(np.linalg.norm(y - truth_px(truth, cam, name)[:2]))

    if spec.kind == "point_to_point":
        return {"tool_offset_px": offset(px[0], spec.tool),
                "target_offset_px": offset(px[1], spec.target)}
    if spec.kind == "point_to_line":
        return {"tool_offset_px": offset(px[0], spec.tool),
                "target_angle_deg": angle(px[1], px[2], spec.target)}
    return {"tool_angle_deg": angle(px[0], px[1], spec.tool),
            "target_angle_deg": angle(px[2], px[3], spec.target)}


def correct(spec: ConstraintSpec, pixels: np.ndarray, truth: Truth, cam: str, K: np.ndarray
            ) -> bool:
    """The correctness test of the module doc, for one instance's pixels (k, 2) in node order."""
    tool_ok, target_ok = correct_parts(spec, pixels, truth, cam, K)
    return tool_ok and target_ok
