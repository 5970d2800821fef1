from __future__ import annotations

import numpy as np
import pytest
from covgs_perception.learn.features import FeatureExtractor, desc_bits, extract_patches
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


def test_grid_quota_spreads_keypoints_over_tiles() -> None:
    img = next(iter(SynthDataset("A", 1).frames(0))).images["cam0"]
    f = FeatureExtractor(max_keypoints=48, grid=(4, 3))(img)
    assert 0 < len(f) <= 48
    tiles = {(int(u * 4 // 320), int(v * 3 // 240)) for u, v in f.xy}
    assert len(tiles) >= 8
