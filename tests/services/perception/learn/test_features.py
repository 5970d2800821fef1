from __future__ import annotations

import numpy as np
import pytest
from covgs_perception.learn.features import (
    FeatureExtractor,
    desc_bits,
    extract_context,
    extract_patches,
    grid_order,
    motion_feature,
    positions_before,
)
from synth import SynthDataset


def test_orb_features_on_a_synthetic_frame() -> None:
    img = next(iter(SynthDataset("A", 1).frames(0))).images["cam0"]
    f = FeatureExtractor(max_keypoints=60, patch_size=16)(img)
    assert 10 < len(f) <= 60
    assert f.xy.shape == (len(f), 2) and f.desc.shape == (len(f), 32)
    assert f.patches.shape == (len(f), 16, 16, 3) and f.patches.dtype == np.uint8
    c = f.coords()
    assert (np.abs(c) <= 1).all()
    assert desc_bits(f.desc).shape == (len(f), 256)


def test_patches_are_centred_and_replicate_the_border() -> None:
    img = np.zeros((20, 30, 3), np.uint8)
    img[10, 15] = 255
    p = extract_patches(img, np.array([[15.0, 10.0], [0.0, 0.0]]), 4)
    assert p.shape == (2, 4, 4, 3)
    assert p[0, 2, 2, 0] == 255 and p[0].sum() == 255 * 3
    with pytest.raises(ValueError):
        FeatureExtractor(patch_size=5)
    with pytest.raises(ValueError, match="uint8 RGB"):
        FeatureExtractor()(np.zeros((10, 10), np.uint8))


def test_context_patch_sees_a_wider_square_around_the_keypoint() -> None:
    """A bright square 8-12 px right of a keypoint lies outside its 8 px patch but inside its
    context patch (3 x 8 = 24 px wide, at 1 / 3 resolution), on the right-hand side."""
    img = np.zeros((60, 90, 3), np.uint8)
    img[27:33, 54:60] = 255  # a 6 px square centred at (56.5, 29.5)
    xy = np.array([[47.0, 29.0]], np.float32)
    fine = extract_patches(img, xy, 8)
    ctx = extract_context(img, xy, 8, 3)
    assert fine.shape == ctx.shape == (1, 8, 8, 3)
    assert fine.sum() == 0
    cols = ctx[0, :, :, 0].sum(axis=0)
    assert cols[:4].sum() == 0 and cols[4:].sum() > 0
    # the square's left edge, 7 px right of the keypoint, is 2-3 context pixels right of the
    # centre (index 4): the last column
    assert int(np.argmax(cols)) == 7
    f = FeatureExtractor(max_keypoints=20, patch_size=8, context=3)
    feats = f(np.ascontiguousarray(np.repeat(np.repeat(img, 2, 0), 2, 1)))
    assert f.channels == 6 and feats.patches.shape[1:] == (8, 8, 6)
    with pytest.raises(ValueError, match="context"):
        FeatureExtractor(context=1)


def test_grid_quota_spreads_keypoints_over_tiles() -> None:
    img = next(iter(SynthDataset("A", 1).frames(0))).images["cam0"]
    f = FeatureExtractor(max_keypoints=48, grid=(4, 3))(img)
    assert 0 < len(f) <= 48
    tiles = {(int(u * 4 // 320), int(v * 3 // 240)) for u, v in f.xy}
    assert len(tiles) >= 8


def test_fine_tiles_add_a_corner_where_a_coarse_tile_spent_its_quota_elsewhere() -> None:
    """One coarse tile, quota 8: a textured patch takes it all; the half-size tile holding a
    plain square gets the square's corner only with ``fine``."""
    rng = np.random.default_rng(0)
    img = np.full((96, 128, 3), 120, np.uint8)
    img[8:24, 8:24] = rng.integers(0, 255, (16, 16, 1), np.uint8)  # strong texture, top left
    img[70:90, 100:120] = 160  # one plain square, bottom right
    coarse = FeatureExtractor(max_keypoints=8, grid=(1, 1))(img)
    fine_ex = FeatureExtractor(max_keypoints=8, grid=(1, 1), fine=True)
    fine = fine_ex(img)
    assert len(coarse) == 8 and (coarse.xy < 48).all()
    assert 8 < len(fine) <= fine_ex.capacity == 12
    assert np.any((fine.xy[:, 0] > 90) & (fine.xy[:, 1] > 60)), "the square's corner"


def test_motion_feature_agrees_across_frame_rates_and_resolutions() -> None:
    d = np.array([0.0, 4.0, np.nan])
    m = motion_feature(d, 0.1, (640, 480))
    np.testing.assert_allclose(m, [0.0, np.log1p(4.0), 0.0], rtol=1e-6)
    # the same speed seen at 20 fps (half the displacement per frame), and at half the size
    np.testing.assert_allclose(motion_feature(d / 2, 0.05, (640, 480)), m, rtol=1e-6)
    np.testing.assert_allclose(motion_feature(d / 2, 0.1, (320, 240)), m, rtol=1e-6)
    with pytest.raises(ValueError):
        motion_feature(d, 0.0, (640, 480))


def test_positions_before_follow_the_scene_into_the_previous_image() -> None:
    img = next(iter(SynthDataset("A", 1).frames(0))).images["cam0"]
    gray = np.ascontiguousarray(img.mean(axis=2).astype(np.uint8))
    xy = FeatureExtractor(max_keypoints=40)(img).xy
    still = positions_before(gray, gray, xy)
    ok = np.isfinite(still).all(axis=1)
    assert ok.mean() > 0.9 and np.abs(still[ok] - xy[ok]).max() < 0.05
    moved = np.roll(gray, 3, axis=1)  # the scene moved 3 px right since the previous image
    inner = (xy[:, 0] > 10) & (xy[:, 0] < gray.shape[1] - 10)
    now = xy[inner] + np.array([3.0, 0.0], np.float32)
    before = positions_before(gray, moved, now)
    ok = np.isfinite(before).all(axis=1)
    assert ok.mean() > 0.8
    np.testing.assert_allclose(np.median(now[ok] - before[ok], axis=0), [3.0, 0.0], atol=0.2)


def test_no_keypoint_on_the_excluded_pixels_and_the_budget_goes_elsewhere() -> None:
    img = next(iter(SynthDataset("A", 1).frames(0))).images["cam0"]
    ex = FeatureExtractor(max_keypoints=48, grid=(4, 3))
    plain = ex(img)
    h, w = img.shape[:2]
    exclude = np.zeros((h, w), bool)
    exclude[:, : w // 2] = True  # the left half is the robot's
    masked = ex(img, exclude)
    assert (plain.xy[:, 0] < w // 2).sum() > 5  # there was something to exclude
    assert (masked.xy[:, 0] >= w // 2 - 0.5).all()
    assert len(masked) > (plain.xy[:, 0] >= w // 2).sum()  # the left half's quota moved right
    with pytest.raises(ValueError, match="exclude"):
        ex(img, np.zeros((h, w + 1), bool))


def _grid_order_by_loop(xy: np.ndarray, resp: np.ndarray, size: tuple[int, int],
                        grid: tuple[int, int], k: int, fill: bool = True) -> np.ndarray:
    """grid_order as its definition reads: walk the keypoints strongest first, counting per
    tile (the vectorised one must give the same indices, ties included)."""
    (w, h), (gx, gy) = size, grid
    per = max(1, k // (gx * gy))
    seen: dict[tuple[int, int], int] = {}
    first, rest = [], []
    for i in np.argsort(-resp, kind="stable"):
        t = (min(int(xy[i, 1] * gy // h), gy - 1), min(int(xy[i, 0] * gx // w), gx - 1))
        (first if seen.get(t, 0) < per else rest).append(int(i))
        seen[t] = seen.get(t, 0) + 1
    return np.array((first + rest) if fill else first, np.int64)[:k]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_grid_order_equals_the_per_keypoint_walk(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 3000
    xy = (rng.random((n, 2)) * [640, 480]).astype(np.float32)
    xy[:10] = [[639.9, 479.9]] * 10  # on the last tile's far edge
    resp = rng.integers(0, 40, n).astype(np.float32)  # many ties
    for grid, k, fill in (((16, 12), 800, True), ((32, 24), 768, False), ((1, 1), 5, True),
                          ((7, 5), 10_000, True)):
        got = grid_order(xy, resp, (640, 480), grid, k, fill=fill)
        assert np.array_equal(got, _grid_order_by_loop(xy, resp, (640, 480), grid, k, fill))


def test_patches_equal_pixel_by_pixel_indexing_at_the_borders() -> None:
    """The windowed gather against indexing each pixel of the replicated-border image, for
    colour and grey images and keypoints on and past the image's edges."""
    rng = np.random.default_rng(3)
    for shape in ((37, 53, 3), (37, 53), (20, 30, 6)):
        img = rng.integers(0, 255, shape, np.uint8)
        xy = np.concatenate([rng.random((40, 2)) * [53, 37],
                             [[0, 0], [52.6, 36.6], [-4, 10], [60, -2]]]).astype(np.float32)
        for size in (4, 16):
            got = extract_patches(img, xy, size)
            h, w = shape[:2]
            c = np.rint(xy).astype(int)
            off = np.arange(size) - size // 2
            rows = np.clip(np.clip(c[:, 1], 0, h - 1)[:, None] + off, 0, h - 1)
            cols = np.clip(np.clip(c[:, 0], 0, w - 1)[:, None] + off, 0, w - 1)
            want = img[rows[:, :, None], cols[:, None, :]]
            assert got.shape == (len(xy), size, size, *shape[2:])
            assert np.array_equal(got, want) and got.flags.c_contiguous
    assert extract_patches(img, np.zeros((0, 2), np.float32), 4).shape == (0, 4, 4, 6)
