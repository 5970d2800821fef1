"""The correctness test of a selection against ground truth, on hand-placed geometry."""

from __future__ import annotations

import numpy as np
import pytest
from covgs_shared import judge
from covgs_shared.messages import Truth
from covgs_shared.task import load_task

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


def _truth() -> Truth:
    px = {"hammer.face_center": [100, 100, 1.0], "hammer.head_axis.from": [100, 100, 1.0],
          "hammer.head_axis.to": [100, 50, 1.0], "nail.top": [100, 110, 1.0],
          "nail.axis.from": [100, 110, 1.0], "nail.axis.to": [100, 160, 1.0]}
    return Truth(points_world={}, points_px={"c": {k: np.array(v, float) for k, v in px.items()}},
                 radii={"hammer.face_center": 0.02, "hammer.head_axis": 0.01, "nail.top": 0.01,
                        "nail.axis": 0.01})


def test_correctness_test_of_the_issue() -> None:
    pp, ll = load_task("hammering").constraints
    t = _truth()
    # face radius 0.02 m at 1 m -> 6 px + 4 margin = 10 px
    assert judge.correct(pp, np.array([[109, 100], [100, 112]]), t, "c", K)
    assert not judge.correct(pp, np.array([[111, 100], [100, 112]]), t, "c", K)
    assert not judge.correct(pp, np.array([[100, 112], [100, 100]]), t, "c", K)  # roles
    # tube radius 3 px + 4; direction within 10 degrees
    good = np.array([[102, 95], [101, 60], [99, 120], [101, 150]])
    assert judge.correct(ll, good, t, "c", K)
    tilted = good.copy()
    tilted[0], tilted[1] = [99, 98], [106, 60]  # inside the tube but 10.4 degrees off
    assert not judge.correct(ll, tilted, t, "c", K)
    outside = good.copy()
    outside[0] = [108, 95]
    assert not judge.correct(ll, outside, t, "c", K)
    assert not judge.correct(ll, np.full((4, 2), np.nan), t, "c", K)


def test_the_parts_are_judged_each_on_its_own() -> None:
    pp, ll = load_task("hammering").constraints
    t = _truth()
    assert judge.correct_parts(pp, np.array([[109, 100], [100, 112]]), t, "c", K) == (True, True)
    assert judge.correct_parts(pp, np.array([[111, 100], [100, 112]]), t, "c", K) == (False, True)
    assert judge.correct_parts(pp, np.array([[109, 100], [100, 130]]), t, "c", K) == (True, False)
    good = np.array([[102, 95], [101, 60], [99, 120], [101, 150]])
    target_off = good.copy()
    target_off[3] = [130, 150]  # the target line leaves the nail's tube
    assert judge.correct_parts(ll, target_off, t, "c", K) == (True, False)
    assert judge.correct_parts(ll, np.full((4, 2), np.nan), t, "c", K) == (False, False)


def test_how_far_each_part_lies_from_its_truth() -> None:
    pp, ll = load_task("hammering").constraints
    t = _truth()
    tilted = np.array([[99, 98], [106, 60], [99, 120], [101, 150]])
    m = judge.part_misses(ll, tilted, t, "c")
    # the head axis is vertical: atan(7 / 38); the nail's line atan(2 / 30)
    assert m == pytest.approx({"tool_angle_deg": np.degrees(np.arctan2(7, 38)),
                               "target_angle_deg": np.degrees(np.arctan2(2, 30))})
    # the face centre at (100, 100), the nail top at (100, 110)
    assert judge.part_misses(pp, np.array([[103, 104], [100, 112]]), t, "c") == pytest.approx(
        {"tool_offset_px": 5.0, "target_offset_px": 2.0})
    m = judge.part_misses(ll, np.full((4, 2), np.nan), t, "c")
    assert set(m) == {"tool_angle_deg", "target_angle_deg"} and all(np.isnan(list(m.values())))


def test_in_tube_is_the_segment_plus_radius_and_margin() -> None:
    t = _truth()
    # head axis x = 100, y from 50 to 100; radius 0.01 m at 1 m -> 3 px + 4 margin = 7 px
    y = np.array([[107, 75], [108, 75], [100, 43], [100, 42], [104, 104]])
    np.testing.assert_array_equal(judge.in_tube(y, t, "c", K, "hammer.head_axis"),
                                  [True, False, True, False, True])
