"""The two views' joint choice: epipolar geometry by hand, and the MAP pair."""

from __future__ import annotations

import numpy as np
import pytest
from covgs_perception.learn.stereo import (
    CameraModel,
    epipolar_distance,
    fundamental,
    joint_pick,
    pair_distance,
    triangulate,
    undistort,
)

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _pose(R: np.ndarray, t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _project(cam: CameraModel, p_world: np.ndarray) -> np.ndarray:
    p = np.linalg.inv(cam.T_world_cam) @ np.append(p_world, 1.0)
    y = K @ p[:3]
    return y[:2] / y[2]


def test_a_rectified_pair_has_horizontal_epipolar_lines():
    # the right camera 0.2 m along the left's x: a pixel's twin is on its own row
    left, right = CameraModel(K, np.eye(4)), CameraModel(K, _pose(np.eye(3), [0.2, 0.0, 0.0]))
    F = fundamental(left, right)
    y_l = np.array([[100.0, 50.0], [300.0, 400.0]])
    # same rows: on the line, whatever the disparity; 7 px down: 7 px off in both images
    np.testing.assert_allclose(epipolar_distance(F, y_l, y_l + [[-40.0, 0.0], [5.0, 0.0]]),
                               0.0, atol=1e-9)
    np.testing.assert_allclose(epipolar_distance(F, y_l, y_l + [0.0, 7.0]), 7.0)


def test_a_general_pair_puts_every_points_twin_on_its_epipolar_line():
    rng = np.random.default_rng(0)
    c, s = np.cos(0.6), np.sin(0.6)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # turned 34 deg about y
    left = CameraModel(K, np.eye(4))
    right = CameraModel(K, _pose(R, [0.8, 0.05, 0.3]))
    F = fundamental(left, right)
    pts = rng.uniform([-0.2, -0.2, 1.5], [0.2, 0.2, 2.5], (20, 3))
    y_l = np.stack([_project(left, p) for p in pts])
    y_r = np.stack([_project(right, p) for p in pts])
    assert float(np.max(epipolar_distance(F, y_l, y_r))) < 1e-6
    # the same point 1 cm off in the right view is off its line
    y_off = np.stack([_project(right, p + [0.0, 0.01, 0.0]) for p in pts])
    assert float(np.min(epipolar_distance(F, y_l, y_off))) > 0.5
    with pytest.raises(ValueError, match="one place"):
        fundamental(left, CameraModel(K, np.eye(4)))
    with pytest.raises(ValueError, match="T_world_cam must be 4 x 4"):
        CameraModel(K, np.eye(3))


def test_a_lines_distance_does_not_depend_on_the_order_of_its_points():
    F = fundamental(CameraModel(K, np.eye(4)), CameraModel(K, _pose(np.eye(3), [0.2, 0, 0])))
    groups, sigmas = [(0, 1), (2, 3)], [2.0, 2.0]
    a = np.array([[[10.0, 10.0], [50.0, 90.0], [200.0, 100.0], [210.0, 160.0]]])
    b = a + [0.0, 4.0]  # every point 4 px down: 2 sigmas in both lines
    swapped = b[:, [1, 0, 3, 2]]
    np.testing.assert_allclose(pair_distance(F, a, b, groups, sigmas), [[4.0]])
    np.testing.assert_allclose(pair_distance(F, a, swapped, groups, sigmas), [[4.0]])
    # a primitive with sigma 0 is left out; all of them out: no penalty
    np.testing.assert_allclose(pair_distance(F, a, b, groups, [2.0, 0.0]), [[4.0]])
    np.testing.assert_allclose(pair_distance(F, a, b, groups, [0.0, 0.0]), [[0.0]])


def test_the_joint_pick_trades_a_views_score_for_consistency():
    # the left's favourite (0) fits none of the right's; its second (1) fits the right's best
    p_l, p_r = np.array([0.5, 0.4, 0.1]), np.array([0.7, 0.3])
    D = np.array([[25.0, 25.0], [0.1, 25.0], [25.0, 0.0]])
    assert joint_pick(p_l, p_r, D) == (1, 0)
    assert joint_pick(p_l, p_r, np.zeros((3, 2))) == (0, 0)  # no geometry: each its own best
    # nothing consistent: the cap leaves the scores to decide
    assert joint_pick(p_l, p_r, np.full((3, 2), 1e6)) == (0, 0)
    with pytest.raises(ValueError, match="3 x 2"):
        joint_pick(p_l, p_r, np.zeros((2, 3)))


def test_undistort_leaves_an_undistorted_cameras_points_and_moves_a_distorted_ones():
    y = np.array([[600.0, 450.0], [320.0, 240.0]])
    np.testing.assert_array_equal(undistort(CameraModel(K, np.eye(4)), y), y)
    np.testing.assert_array_equal(undistort(CameraModel(K, np.eye(4), np.zeros(5)), y), y)
    moved = undistort(CameraModel(K, np.eye(4), np.array([-0.3, 0.1, 0.0, 0.0, 0.0])), y)
    np.testing.assert_allclose(moved[1], y[1], atol=1e-6)  # the centre stays
    assert float(np.linalg.norm(moved[0] - y[0])) > 5.0  # barrel distortion undone at the rim


def test_triangulate_recovers_the_world_point_both_views_project():
    c, s = np.cos(0.6), np.sin(0.6)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    left, right = CameraModel(K, np.eye(4)), CameraModel(K, _pose(R, [0.8, 0.05, 0.3]))
    X = np.array([[0.0, 0.0, 2.0], [0.1, -0.15, 1.6], [-0.2, 0.1, 2.4]])
    y_l = np.stack([_project(left, p) for p in X])
    y_r = np.stack([_project(right, p) for p in X])
    np.testing.assert_allclose(triangulate(left, right, y_l, y_r), X, atol=1e-9)
    # leading dimensions are kept
    assert triangulate(left, right, y_l[None], y_r[None]).shape == (1, 3, 3)
    # 3 px off in one view at 2 m (f = 500 px) moves the point by about 3 px's footprint
    off = np.linalg.norm(triangulate(left, right, y_l[:1] + [3.0, 0.0], y_r[:1])[0] - X[0])
    assert 0.002 < off < 0.03
    assert np.isnan(triangulate(left, right, np.full((1, 2), np.nan), y_r[:1])).all()
    with pytest.raises(ValueError, match="one shape"):
        triangulate(left, right, np.zeros((2, 2)), np.zeros((3, 2)))
