"""Datasets for training: open, prepare once (cached), sample frames.

Preparation of one (episode, camera) video, kept every ``frame_stride`` frames:

* ORB keypoints, descriptors and patches (:mod:`covgs_perception.learn.features`);
* where each frame's keypoints are ``track_delta`` frames later and at the last frame of the
  video, by chaining pyramidal Lucas-Kanade from frame to frame (forward-backward checked).

The tracks are what makes the errors of an instance comparable over time: features change
from frame to frame, so "the error of instance i at t + Delta" only has a meaning for the same
physical points, found by tracking. No ground truth enters: only pixels and frame order.

Shapes of a :class:`PreparedVideo` with T kept frames and at most n keypoints per frame:
    xy, xy_next, xy_final (T, n, 2) float32; ok_next, ok_final (T, n) bool (still tracked);
    count (T,) int; desc (T, n, 32) uint8;
    patches (T, n, P, P, 3) uint8; frame (T,) int (index in the video)
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from covgs_perception.learn.features import FeatureExtractor

PREP_VERSION = 2


class DatasetLike(Protocol):
    """What the library needs of ``covgs_shared.dataset.Dataset``."""

    fps: float
    cameras: list[Any]
    episodes: list[Any]

    def frames(self, episode_index: int) -> Iterable[Any]: ...


@dataclass
class OpenedDataset:
    ds: DatasetLike
    hash: str
    name: str


def open_dataset(src: str | Path | Any) -> OpenedDataset:
    """A dataset folder (through ``covgs_shared.dataset``) or an already open dataset object
    (which then carries a ``content_hash`` string, as the test fixtures do)."""
    if isinstance(src, str | Path):
        try:
            from covgs_shared import dataset as dsmod
        except ImportError as e:  # the simulator's dataset module not installed
            raise ValueError(f"cannot open {src}: covgs_shared.dataset unavailable ({e})") from e
        root = Path(src)
        if not dsmod.is_dataset(root):
            raise ValueError(f"{root} is not a covgs dataset")
        return OpenedDataset(dsmod.Dataset(root), str(dsmod.content_hash(root)), str(root))
    h = getattr(src, "content_hash", None)
    if callable(h):
        h = h()
    if not isinstance(h, str):
        raise ValueError("a dataset object must carry a content_hash string")
    return OpenedDataset(src, h, str(getattr(src, "root", h)))


@dataclass
class PrepConfig:
    max_keypoints: int = 96
    patch_size: int = 16
    frame_stride: int = 2
    track_delta: int = 2

    def key(self) -> str:
        return (f"v{PREP_VERSION}-n{self.max_keypoints}-p{self.patch_size}-s{self.frame_stride}"
                f"-d{self.track_delta}")


@dataclass
class PreparedVideo:
    dataset: int
    episode: int
    camera: str
    hammer: str
    size: tuple[int, int]
    xy: np.ndarray
    xy_next: np.ndarray
    xy_final: np.ndarray
    count: np.ndarray
    desc: np.ndarray
    patches: np.ndarray
    frame: np.ndarray
    length: int
    ok_next: np.ndarray
    ok_final: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.xy.shape[0])


def prepare_video(images: list[np.ndarray], cfg: PrepConfig, extractor: FeatureExtractor
                  ) -> dict[str, np.ndarray]:
    """ORB features every ``frame_stride`` frames and their flow tracks (see module doc)."""
    n_all = len(images)
    keep = list(range(0, n_all, cfg.frame_stride))
    if keep[-1] != n_all - 1:
        keep.append(n_all - 1)  # the last frame is where the demonstration ends
    n, p = cfg.max_keypoints, cfg.patch_size
    T = len(keep)
    out: dict[str, np.ndarray] = {
        "xy": np.zeros((T, n, 2), np.float32), "count": np.zeros(T, np.int64),
        "desc": np.zeros((T, n, 32), np.uint8), "patches": np.zeros((T, n, p, p, 3), np.uint8),
        "frame": np.array(keep, np.int64),
    }
    for ti, f in enumerate(keep):
        feats = extractor(images[f])
        c = len(feats)
        out["xy"][ti, :c], out["desc"][ti, :c], out["patches"][ti, :c] = (
            feats.xy, feats.desc, feats.patches)
        out["count"][ti] = c
    # pyramidal Lucas-Kanade, chained frame to frame with a forward-backward check: every
    # kept frame's points travel forward until the end (dense DIS flow over-smooths the
    # boundaries of thin moving objects, which is exactly where the tool's corners are)
    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images]
    pos = out["xy"].copy()  # (T, n, 2) current position of each track
    ok = np.arange(n)[None, :] < out["count"][:, None]  # (T, n) still tracked
    xy_next, ok_next = pos.copy(), ok.copy()
    delta_at: dict[int, list[int]] = {}
    for ti, f in enumerate(keep):
        delta_at.setdefault(min(f + cfg.track_delta, n_all - 1), []).append(ti)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
    for s in range(n_all - 1):
        live_t = np.array([ti for ti, f in enumerate(keep) if f <= s], np.int64)
        if len(live_t):
            sel = ok[live_t]
            pts = pos[live_t][sel].reshape(-1, 1, 2).astype(np.float32)
            if len(pts):
                fwd, st1, _ = cv2.calcOpticalFlowPyrLK(gray[s], gray[s + 1], pts, None,
                                                       winSize=(21, 21), maxLevel=3,
                                                       criteria=crit)
                bwd, st2, _ = cv2.calcOpticalFlowPyrLK(gray[s + 1], gray[s], fwd, None,
                                                       winSize=(21, 21), maxLevel=3,
                                                       criteria=crit)
                good = (st1[:, 0] == 1) & (st2[:, 0] == 1) & (
                    np.linalg.norm((bwd - pts)[:, 0], axis=-1) < 1.0)
                block = pos[live_t]
                block[sel] = fwd[:, 0]
                okb = ok[live_t]
                okb[sel] = good
                pos[live_t], ok[live_t] = block, okb
        for ti in delta_at.get(s + 1, []):
            xy_next[ti], ok_next[ti] = pos[ti], ok[ti]
    out["xy_next"], out["ok_next"] = xy_next.astype(np.float32), ok_next
    out["xy_final"], out["ok_final"] = pos.astype(np.float32), ok
    return out


def cache_root(cache_dir: str | Path | None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("COVGS_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "covgs" / "learn"


def prepare_dataset(opened: OpenedDataset, index: int, cfg: PrepConfig,
                    cache_dir: str | Path | None = None,
                    log: Callable[[str], None] | None = None) -> list[PreparedVideo]:
    """Every (episode, camera) video of a dataset, prepared or read from the cache."""
    folder = cache_root(cache_dir) / opened.hash / cfg.key()
    folder.mkdir(parents=True, exist_ok=True)
    extractor = FeatureExtractor(cfg.max_keypoints, cfg.patch_size)
    cams = [c.name for c in opened.ds.cameras]
    size_of = {c.name: (int(c.width), int(c.height)) for c in opened.ds.cameras}
    videos: list[PreparedVideo] = []
    for ep in opened.ds.episodes:
        files = {cam: folder / f"ep{int(ep.index):04d}_{cam}.npz" for cam in cams}
        if not all(f.exists() for f in files.values()):
            if log:
                log(f"preparing {opened.name} episode {ep.index} ({ep.length} frames)")
            per_cam: dict[str, list[np.ndarray]] = {cam: [] for cam in cams}
            for fr in opened.ds.frames(int(ep.index)):
                for cam in cams:
                    per_cam[cam].append(np.asarray(fr.images[cam]))
            for cam in cams:
                arrays: dict[str, Any] = dict(prepare_video(per_cam[cam], cfg, extractor))
                tmp = files[cam].with_suffix(".tmp.npz")
                np.savez(tmp, length=len(per_cam[cam]), **arrays)
                tmp.replace(files[cam])
        for cam in cams:
            z = np.load(files[cam])
            videos.append(PreparedVideo(
                dataset=index, episode=int(ep.index), camera=cam, hammer=str(ep.hammer),
                size=size_of[cam], xy=z["xy"], xy_next=z["xy_next"], xy_final=z["xy_final"],
                count=z["count"], desc=z["desc"], patches=z["patches"], frame=z["frame"],
                length=int(z["length"]), ok_next=z["ok_next"], ok_final=z["ok_final"]))
    return videos


def dataset_fingerprint(hashes: list[str], cfg: PrepConfig) -> str:
    return hashlib.sha1(json.dumps([hashes, cfg.key()]).encode()).hexdigest()[:16]
