"""A chosen point moved to the centre of its blob (learn.blobs)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from covgs_perception.learn.blobs import blob_centre


def _disc(centre: tuple[int, int], radius: int, value: int, background: int = 90) -> np.ndarray:
    img = np.full((120, 160), background, np.uint8)
    cv2.circle(img, centre, radius, value, -1, lineType=cv2.LINE_AA)
    return img


def test_a_point_on_a_discs_rim_moves_to_its_centre() -> None:
    img = _disc((70, 50), 5, 220)
    rim = np.array([75.0, 48.0])  # where a corner detector would put it
    np.testing.assert_allclose(blob_centre(img, rim, 8.0), [70.0, 50.0], atol=1.0)


def test_dark_blobs_count_as_well_as_bright_ones() -> None:
    img = _disc((40, 80), 4, 10, background=200)
    np.testing.assert_allclose(blob_centre(img, np.array([37.0, 83.0]), 8.0), [40, 80], atol=1.0)


def test_the_search_stays_within_the_radius() -> None:
    # a strong blob 20 px away is out of reach of a 6 px search: the answer is within 6 px
    img = _disc((100, 60), 6, 255)
    p = np.array([80.0, 60.0])
    q = blob_centre(img, p, 6.0)
    assert np.linalg.norm(q - p) <= 6.0
    assert np.linalg.norm(blob_centre(img, p, 25.0) - [100, 60]) <= 1.0


def test_a_point_off_the_image_comes_back_unchanged_and_bad_input_is_named() -> None:
    img = _disc((70, 50), 5, 220)
    p = np.array([-500.0, 40.0])
    np.testing.assert_array_equal(blob_centre(img, p, 8.0), p)
    with pytest.raises(ValueError, match="gray"):
        blob_centre(np.zeros((4, 4, 3)), np.zeros(2), 8.0)
    with pytest.raises(ValueError, match="radius_px"):
        blob_centre(img, np.zeros(2), 0.0)


def test_a_flat_patch_leaves_the_point_where_it_was() -> None:
    p = np.array([60.3, 40.7])
    np.testing.assert_array_equal(blob_centre(np.full((100, 100), 128, np.uint8), p, 8.0), p)
