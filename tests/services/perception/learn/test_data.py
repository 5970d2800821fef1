"""Preparation: the linear track pool agrees with tracking every keypoint on its own; the
cache is filled episode by episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from covgs_perception.learn import data
from covgs_perception.learn.features import FeatureExtractor
from synth import SynthDataset


def test_track_pool_matches_exact_tracking(monkeypatch: pytest.MonkeyPatch) -> None:
    ds = SynthDataset("A", 1, length=24, seed=3)
    images = [f.images["cam0"] for f in ds.frames(0)]
    cfg = data.PrepConfig(48, 16, 2, 2, (3, 2))
    ex = FeatureExtractor(48, 16, grid=(3, 2))
    monkeypatch.setattr(data, "EXACT_TRACKING_WORK", 10**9)
    exact = data.prepare_video(images, cfg, ex)
    monkeypatch.setattr(data, "EXACT_TRACKING_WORK", 0)
    pool = data.prepare_video(images, cfg, ex)
    valid = np.arange(48)[None, :] < exact["count"][:, None]
    for k in ("next", "final"):
        both = exact[f"ok_{k}"] & pool[f"ok_{k}"] & valid
        assert both.sum() >= 0.8 * exact[f"ok_{k}"][valid].sum()
        d = np.linalg.norm(exact[f"xy_{k}"] - pool[f"xy_{k}"], axis=-1)[both]
        assert np.percentile(d, 95) < 1.0, k


def test_episodes_are_prepared_one_by_one_into_the_cache(tmp_path: Path) -> None:
    od = data.open_dataset(SynthDataset("A", 2, length=12, seed=3))
    cfg = data.PrepConfig(48, 16, 2, 2, (4, 3))
    cache = tmp_path / "cache"
    assert not data.is_prepared(od, 0, cfg, cache)
    only = data.prepare_dataset(od, 0, cfg, cache, episodes=[1])
    assert [v.episode for v in only] == [1]
    assert data.is_prepared(od, 1, cfg, cache) and not data.is_prepared(od, 0, cfg, cache)
    every = data.prepare_dataset(od, 0, cfg, cache)
    assert [v.episode for v in every] == [0, 1]
    np.testing.assert_array_equal(every[1].xy, only[0].xy)


def test_nearest_within_equals_the_all_pairs_search() -> None:
    rng = np.random.default_rng(0)
    for trial in range(60):
        pts = rng.uniform(-5, 60, (int(rng.integers(1, 300)), 2)).astype(np.float32)
        xy = rng.uniform(-5, 60, (int(rng.integers(1, 200)), 2)).astype(np.float32)
        if trial % 2:  # on the grid's cell borders, and ties
            pts[: len(pts) // 2] = np.round(pts[: len(pts) // 2])
            xy = np.round(xy)
        radius = float(rng.choice([0.5, 1.0, 3.0]))
        d = np.linalg.norm(xy[:, None, :] - pts[None], axis=-1)
        j = np.argmin(d, axis=1)
        want = np.where(d[np.arange(len(xy)), j] <= radius, j, -1)
        np.testing.assert_array_equal(data.nearest_within(xy, pts, radius), want)
    assert (data.nearest_within(np.zeros((3, 2), np.float32), np.zeros((0, 2), np.float32),
                                1.0) == -1).all()


def test_npz_members_are_mapped_where_stored_and_read_where_compressed(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    arrays = {"patches": rng.integers(0, 255, (5, 7, 4, 4, 6), dtype=np.uint8),
              "xy": rng.normal(size=(5, 7, 2)).astype(np.float32),
              "fortran": np.asfortranarray(rng.normal(size=(3, 4))),
              "length": np.asarray(42), "empty": np.zeros((0, 2), np.int64)}
    stored, packed = tmp_path / "ep0000_cam0.npz", tmp_path / "ep0001_cam0.npz"
    np.savez(stored, **arrays)
    np.savez_compressed(packed, **arrays)
    for name, want in arrays.items():
        for path in (stored, packed):
            got = data.npz_member(path, name)
            assert got.shape == want.shape and got.dtype == want.dtype, (path.name, name)
            np.testing.assert_array_equal(got, want)
    mapped = data.npz_member(stored, "patches")
    assert isinstance(mapped, np.memmap) and not mapped.flags.writeable
    assert not isinstance(data.npz_member(packed, "patches"), np.memmap)
    with pytest.raises(KeyError):
        data.npz_member(stored, "missing")
