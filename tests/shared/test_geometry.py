"""psi functions and projection on hand-computed geometry."""

from __future__ import annotations

import numpy as np
import pytest
from covgs_shared import geometry as g


def test_point_to_point_is_target_minus_tool():
    np.testing.assert_allclose(g.psi_point_to_point([10, 20], [13, 16]), [3, -4])
    batch = g.psi_point_to_point(np.zeros((5, 2)), np.ones((5, 2)))
    assert batch.shape == (5, 2)


def test_point_to_line_is_signed_pixel_distance():
    # line u = 0 through (0, 0) and (0, 10), oriented down: (a, b) = (-1, 0)
    assert g.psi_point_to_line([3, 5], [0, 0], [0, 10])[0] == pytest.approx(-3.0)
    assert g.psi_point_to_line([-3, 5], [0, 0], [0, 10])[0] == pytest.approx(3.0)
    # listing the line's points the other way keeps the sign
    assert g.psi_point_to_line([3, 5], [0, 10], [0, 0])[0] == pytest.approx(-3.0)
    # 3-4-5: distance of (3, 4) to the line through the origin along (4, -3)... = 5 * sin
    assert abs(g.psi_point_to_line([0, 5], [0, 0], [4, 3])[0]) == pytest.approx(4.0)


def test_parallel_is_sine_of_the_angle_and_scale_free():
    # a vertical tool line and a target line tilted by 30 degrees
    t = np.radians(30)
    tgt_a, tgt_b = np.array([100.0, 0.0]), np.array([100 + np.sin(t) * 50, np.cos(t) * 50])
    e = g.psi_parallel([0, 0], [0, 10], tgt_a, tgt_b)[0]
    assert abs(e) == pytest.approx(0.5)
    # scale-free: longer segments, same error
    assert g.psi_parallel([0, 0], [0, 1000], tgt_a, tgt_a + 7 * (tgt_b - tgt_a))[0] == pytest.approx(e)
    # parallel lines give zero wherever they are
    assert g.psi_parallel([0, 0], [3, 4], [50, 70], [53, 74])[0] == pytest.approx(0.0, abs=1e-12)


def test_parallel_equals_third_coordinate_of_the_meeting_point():
    rng = np.random.default_rng(3)
    y = rng.uniform(0, 640, size=(20, 4, 2))
    e = g.psi_parallel(y[:, 0], y[:, 1], y[:, 2], y[:, 3])[:, 0]
    h = g.homogeneous(y)
    l1 = np.cross(h[:, 0], h[:, 1])
    l2 = np.cross(h[:, 2], h[:, 3])
    l1 /= np.linalg.norm(l1[:, :2], axis=1, keepdims=True)
    l2 /= np.linalg.norm(l2[:, :2], axis=1, keepdims=True)
    m_w = np.cross(l1, l2)[:, 2]
    np.testing.assert_allclose(np.abs(e), np.abs(m_w), atol=1e-12)


def test_parallel_sign_does_not_depend_on_point_order():
    rng = np.random.default_rng(4)
    y = rng.uniform(0, 640, size=(50, 4, 2))
    ref = g.psi_parallel(y[:, 0], y[:, 1], y[:, 2], y[:, 3])
    for order in ([1, 0, 2, 3], [0, 1, 3, 2], [1, 0, 3, 2]):
        np.testing.assert_allclose(g.psi_parallel(*(y[:, i] for i in order)), ref, atol=1e-12)


def test_collinear_distances_of_target_points_to_tool_line():
    e = g.psi_collinear([0, 0], [0, 10], [2, 3], [-1, 8])
    np.testing.assert_allclose(np.abs(e), [2, 1])
    np.testing.assert_allclose(g.psi_collinear([0, 0], [0, 10], [0, 30], [0, 40]), [0, 0], atol=1e-12)


def test_line_angle_and_segment_distance():
    assert g.line_angle_deg([0, 0], [1, 0], [0, 0], [0, -5]) == pytest.approx(90)
    assert g.line_angle_deg([0, 0], [1, 1], [5, 5], [0, 0]) == pytest.approx(0, abs=1e-6)
    assert g.point_to_segment_distance([5, 3], [0, 0], [10, 0]) == pytest.approx(3)
    assert g.point_to_segment_distance([13, 4], [0, 0], [10, 0]) == pytest.approx(5)


def test_projection_pinhole_convention():
    K = np.array([[500.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    T_world_cam = np.eye(4)
    T_world_cam[:3, 3] = [1.0, 2.0, 0.0]
    uvd = g.project(K, T_world_cam, np.array([[1.0, 2.0, 2.0], [1.2, 1.9, 4.0]]))
    np.testing.assert_allclose(uvd[0], [320, 240, 2])
    np.testing.assert_allclose(uvd[1], [320 + 500 * 0.2 / 4, 240 - 400 * 0.1 / 4, 4])
    # rotate the camera 90 degrees about its z axis: camera x points along world y
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T_world_cam[:3, :3] = R
    u, v, d = g.project(K, T_world_cam, np.array([1.0, 2.1, 2.0]))
    assert (u, v, d) == pytest.approx((320 + 500 * 0.1 / 2, 240, 2))
    assert g.projected_radius(K, 0.01, 2.0) == pytest.approx(450 * 0.01 / 2)
    with pytest.raises(ValueError):
        g.project(np.eye(4), T_world_cam, np.zeros(3))
