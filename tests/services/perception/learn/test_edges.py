"""The chosen line's direction refined to the image's edges (learn.edges)."""

from __future__ import annotations

import numpy as np
import pytest
from covgs_perception.learn import edges


def _bar() -> np.ndarray:
    """A dark vertical bar (x 90-109, y 50-149) on a light ground: a head's two long edges."""
    gray = np.full((200, 200), 200, np.uint8)
    gray[50:150, 90:110] = 40
    return gray


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    return float(np.degrees(np.arctan2(d[1], d[0])))


@pytest.mark.parametrize("tool", [((92.0, 130.0), (108.0, 110.0)),  # 51 deg: across the bar
                                  ((95.0, 140.0), (105.0, 100.0))])  # 14 deg off its edges
def test_a_line_across_a_bar_turns_to_its_edges_about_its_midpoint(tool: tuple) -> None:
    a, b = np.array(tool[0]), np.array(tool[1])
    a2, b2 = edges.snap_line(_bar(), a, b, band_px=15, window_deg=45, keep_deg=5)
    assert abs(abs(_angle_deg(a2, b2)) - 90.0) < 0.6  # vertical, as the bar's edges
    np.testing.assert_allclose(0.5 * (a2 + b2), 0.5 * (a + b))  # the place stays the scorer's
    assert np.linalg.norm(b2 - a2) == pytest.approx(np.linalg.norm(b - a))


def test_the_turn_is_the_same_whichever_way_the_line_is_listed() -> None:
    a, b, gray = np.array([92.0, 130.0]), np.array([108.0, 110.0]), _bar()
    turn = edges.edge_direction(gray, a, b, 15, 45)
    assert turn is not None and turn == pytest.approx(edges.edge_direction(gray, b, a, 15, 45))
    # 51.3 degrees up the image, the edges at 90: a turn of -38.7 (towards -v)
    assert turn == pytest.approx(-38.66, abs=0.5)


def test_a_line_along_an_edge_or_on_a_flat_patch_stays_as_it_is() -> None:
    a, b = np.array([90.3, 140.0]), np.array([91.0, 100.0])  # 1 degree off the left edge
    a2, b2 = edges.snap_line(_bar(), a, b, 15, 45, keep_deg=5)
    assert np.array_equal(a2, a) and np.array_equal(b2, b)
    flat = np.full((200, 200), 90, np.uint8)
    assert edges.edge_direction(flat, a, b, 15, 45) is None
    a3, b3 = edges.snap_line(flat, a, b, 15, 45, 5)
    assert np.array_equal(a3, a) and np.array_equal(b3, b)


def test_edges_outside_the_window_or_the_band_are_not_taken() -> None:
    # horizontal, across the bar: its long edges lie 90 degrees off, beyond any window, and
    # its ends are out of the band (which reaches 30% of the length beyond each end)
    a, b = np.array([60.0, 100.0]), np.array([140.0, 100.0])
    assert edges.edge_direction(_bar(), a, b, 5, 45) is None
    a2, b2 = edges.snap_line(_bar(), a, b, 5, 45, 5)
    assert np.array_equal(a2, a) and np.array_equal(b2, b)
    # a line 40 px to the right of the bar with a narrow band sees no edge at all
    far_a, far_b = np.array([150.0, 140.0]), np.array([160.0, 100.0])
    assert edges.edge_direction(_bar(), far_a, far_b, 5, 45) is None


def test_a_line_off_the_image_or_too_short_has_no_edge_direction() -> None:
    gray = _bar()
    assert edges.edge_direction(gray, np.array([500.0, 500.0]), np.array([520.0, 540.0]),
                                15, 45) is None
    assert edges.edge_direction(gray, np.array([95.0, 120.0]), np.array([95.2, 120.3]),
                                15, 45) is None


def test_bad_arguments_are_refused() -> None:
    a, b = np.array([92.0, 130.0]), np.array([108.0, 110.0])
    with pytest.raises(ValueError, match=r"gray must be \(H, W\)"):
        edges.edge_direction(np.zeros((20, 20, 3), np.uint8), a, b, 15, 45)
    with pytest.raises(ValueError, match="band_px"):
        edges.edge_direction(_bar(), a, b, 0, 45)
    with pytest.raises(ValueError, match="window_deg"):
        edges.edge_direction(_bar(), a, b, 15, 90)


def _nail(tilt_deg: float) -> np.ndarray:
    """A thin dark shaft, 3 px wide and 40 long, tilted ``tilt_deg`` from the vertical (+u at
    the bottom), drawn without anti-aliasing: a staircase of a few steps, as rendered."""
    gray = np.full((120, 120), 190, np.uint8)
    t = np.radians(tilt_deg)
    for y in range(40, 80):
        x = 60.0 + (y - 40) * np.tan(t)
        gray[y, int(round(x - 1.5)):int(round(x + 1.5))] = 60
    return gray


@pytest.mark.parametrize("tilt", [0.0, 3.0, 5.0])
def test_the_mean_direction_finds_a_thin_shaft_the_histograms_peak_misses(tilt: float) -> None:
    gray = _nail(tilt)
    # a pick from one side of the shaft's top to the other side lower down: 8.5-13 degrees off
    x0 = 60.0 - 1.5
    a, b = np.array([x0, 40.0]), np.array([x0 + 3.0 + 20 * np.tan(np.radians(tilt)), 60.0])

    def tilt_of(p: np.ndarray, q: np.ndarray) -> float:
        d = q - p
        return float(np.degrees(np.arctan2(d[0], d[1])))  # from +v towards +u, as the tilt

    a2, b2 = edges.snap_line(gray, a, b, band_px=3, window_deg=20, keep_deg=0, mean=True)
    # the staircase holds the shaft's own direction to about a degree (3 degrees over its
    # 40 rows is a step of 2 px)
    assert tilt_of(a2, b2) == pytest.approx(tilt, abs=1.0)
    np.testing.assert_allclose(0.5 * (a2 + b2), 0.5 * (a + b))
    if tilt > 0:  # the histogram's peak is the staircase's vertical runs
        a3, b3 = edges.snap_line(gray, a, b, band_px=3, window_deg=20, keep_deg=0)
        assert abs(tilt_of(a3, b3) - tilt) > 2.0 * abs(tilt_of(a2, b2) - tilt)
    turn = edges.mean_edge_direction(gray, a, b, 3, 20)
    back = edges.mean_edge_direction(gray, b, a, 3, 20)
    assert turn is not None and back is not None and turn == pytest.approx(back, abs=0.3)  # the grid starts at the first end
    assert edges.mean_edge_direction(np.full_like(gray, 90), a, b, 3, 20) is None
