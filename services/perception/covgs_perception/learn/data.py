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
    patches (T, n, P, P, 3) uint8 (6 channels with a context patch); frame (T,) int (index in
    the video);
    line_images (T, H / 2, W / 2, 3) uint8 or None (:func:`~covgs_perception.learn.features.line_image`
    of each kept frame, with ``PrepConfig.line_images``; cached in a file of its own, so that
    turning them on reuses the rest of the cache)
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zipfile
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from covgs_perception.learn.features import FeatureExtractor, line_image, track_checked

PREP_VERSION = 4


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
    grid: tuple[int, int] | None = None
    fine_grid: bool = False
    line_images: bool = False  # also the kept frames' line images (not part of the key)
    context: int = 0  # patches also carry the context patch (FeatureExtractor.context)

    def key(self) -> str:
        g = f"-g{self.grid[0]}x{self.grid[1]}{'f' if self.fine_grid else ''}" if self.grid else ""
        c = f"-c{self.context}" if self.context else ""
        return (f"v{PREP_VERSION}-n{self.max_keypoints}-p{self.patch_size}{c}"
                f"-s{self.frame_stride}-d{self.track_delta}{g}")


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
    dt_next: float = 0.1  # seconds from a frame to its xy_next (track_delta frames at the fps)
    line_images: np.ndarray | None = None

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
    n, p, ch = extractor.capacity, cfg.patch_size, extractor.channels
    T = len(keep)
    out: dict[str, np.ndarray] = {
        "xy": np.zeros((T, n, 2), np.float32), "count": np.zeros(T, np.int64),
        "desc": np.zeros((T, n, 32), np.uint8), "patches": np.zeros((T, n, p, p, ch), np.uint8),
        "frame": np.array(keep, np.int64),
    }
    for ti, f in enumerate(keep):
        feats = extractor(images[f])
        c = len(feats)
        out["xy"][ti, :c], out["desc"][ti, :c], out["patches"][ti, :c] = (
            feats.xy, feats.desc, feats.patches)
        out["count"][ti] = c
    if EXACT_TRACKING_WORK and n * T * n_all // 2 <= EXACT_TRACKING_WORK:
        out.update(_track_exact(images, keep, out, cfg))
        return out
    # pyramidal Lucas-Kanade, frame to frame with a forward-backward check, on one pool of
    # tracks: a kept frame's keypoint joins the track already within ``JOIN_PX`` of it (or
    # starts one), and tracks that meet merge, so the work per frame is bounded by the number
    # of distinct points in view and preparation is linear in the video's length (dense DIS
    # flow over-smooths the boundaries of thin moving objects, where the tool's corners are)
    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images]
    valid = np.arange(n)[None, :] < out["count"][:, None]  # (T, n)
    pool = _TrackPool()
    tid = np.full((T, n), -1, np.int64)
    off = np.zeros((T, n, 2), np.float32)
    xy_next, ok_next = out["xy"].copy(), valid.copy()
    delta_at: dict[int, list[int]] = {}
    for ti, f in enumerate(keep):
        delta_at.setdefault(min(f + cfg.track_delta, n_all - 1), []).append(ti)
    kept_at = {f: ti for ti, f in enumerate(keep)}

    def join(ti: int) -> None:
        c = int(out["count"][ti])
        tid[ti, :c], off[ti, :c] = pool.join(out["xy"][ti, :c])

    def where(ti: int) -> tuple[np.ndarray, np.ndarray]:
        c = int(out["count"][ti])
        p, ok = pool.where(tid[ti, :c])
        return p + off[ti, :c], ok

    join(0)
    for s in range(n_all - 1):
        pool.step(gray[s], gray[s + 1])
        if s + 1 in kept_at:
            join(kept_at[s + 1])
        for ti in delta_at.get(s + 1, []):
            c = int(out["count"][ti])
            xy_next[ti, :c], ok_next[ti, :c] = where(ti)
    xy_final, ok_final = out["xy"].copy(), valid.copy()
    for ti in range(T):
        c = int(out["count"][ti])
        xy_final[ti, :c], ok_final[ti, :c] = where(ti)
    out["xy_next"], out["ok_next"] = xy_next.astype(np.float32), ok_next
    out["xy_final"], out["ok_final"] = xy_final.astype(np.float32), ok_final
    return out


#: below this many point-steps (keypoints x kept frames x frames / 2) a video is tracked
#: exactly, every kept frame's keypoints on their own to the end (quadratic in the length);
#: above it on the shared pool of tracks (linear; within 0.5 px of exact at the 95th percentile)
EXACT_TRACKING_WORK = 200_000


def _track_exact(images: list[np.ndarray], keep: list[int], out: dict[str, np.ndarray],
                 cfg: PrepConfig) -> dict[str, np.ndarray]:
    """Each kept frame's keypoints tracked on their own, frame to frame, to the end."""
    n_all, n = len(images), out["xy"].shape[1]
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
    for s in range(n_all - 1):
        live_t = np.array([ti for ti, f in enumerate(keep) if f <= s], np.int64)
        if len(live_t):
            sel = ok[live_t]
            pts = pos[live_t][sel].astype(np.float32)
            if len(pts):
                fwd, good = track_checked(gray[s], gray[s + 1], pts)
                block = pos[live_t]
                block[sel] = fwd
                okb = ok[live_t]
                okb[sel] = good
                pos[live_t], ok[live_t] = block, okb
        for ti in delta_at.get(s + 1, []):
            xy_next[ti], ok_next[ti] = pos[ti], ok[ti]
    res: dict[str, np.ndarray] = {}
    res["xy_next"], res["ok_next"] = xy_next.astype(np.float32), ok_next
    res["xy_final"], res["ok_final"] = pos.astype(np.float32), ok
    return res


JOIN_PX = 1.0  # a keypoint within this of a live track follows that track


def nearest_within(xy: np.ndarray, pts: np.ndarray, radius: float) -> np.ndarray:
    """For each point of ``xy`` the index of the nearest of ``pts`` no farther than
    ``radius`` (ties: the lowest index), or -1. Exact, found among the 3 x 3 grid cells of side
    ``radius`` around the point instead of against every point (a video's pool holds thousands
    of tracks, and the all-pairs distances were a third of its preparation time).

    Shapes: xy (c, 2), pts (R, 2) -> (c,) int64.
    """
    best_d = np.full(len(xy), np.inf, np.result_type(xy, pts, np.float32))
    best_j = np.full(len(xy), -1, np.int64)
    if not len(pts) or not len(xy):
        return best_j

    def key(cells: np.ndarray) -> np.ndarray:
        return (cells[:, 0] + _CELL_OFF) * _CELL_ROW + (cells[:, 1] + _CELL_OFF)

    pcell = np.floor(pts / radius).astype(np.int64)
    order = np.argsort(key(pcell), kind="stable")
    sorted_keys = key(pcell)[order]
    qcell = np.floor(xy / radius).astype(np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            q = key(qcell + np.array([dx, dy]))
            lo = np.searchsorted(sorted_keys, q, "left")
            hi = np.searchsorted(sorted_keys, q, "right")
            for k in range(int((hi - lo).max())):
                has = np.nonzero(lo + k < hi)[0]
                j = order[lo[has] + k]
                d = np.linalg.norm(xy[has] - pts[j], axis=-1)
                better = (d < best_d[has]) | ((d == best_d[has]) & (j < best_j[has]))
                best_d[has[better]] = d[better]
                best_j[has[better]] = j[better]
    return np.where(best_d <= radius, best_j, -1)


_CELL_OFF = 1 << 20  # grid cells of nearest_within, shifted to be non-negative ...
_CELL_ROW = 1 << 22  # ... and numbered row by row


class _TrackPool:
    """Point tracks over a video (pyramidal LK, forward-backward checked), shared by the
    keypoints of every kept frame. A merged track follows its ``parent`` at a fixed offset."""

    def __init__(self) -> None:
        self.pos = np.zeros((0, 2), np.float32)
        self.alive = np.zeros(0, bool)
        self.parent = np.zeros(0, np.int64)
        self.poff = np.zeros((0, 2), np.float32)

    def _roots(self) -> np.ndarray:
        return np.where(self.alive & (self.parent == np.arange(len(self.parent))))[0]

    def step(self, g0: np.ndarray, g1: np.ndarray) -> None:
        live = self._roots()
        if not len(live):
            return
        fwd, good = track_checked(g0, g1, self.pos[live])
        self.pos[live] = fwd
        self.alive[live] = good
        # tracks that meet follow the same pixels from then on: merge them
        live = live[good]
        cell = np.floor(self.pos[live] / (JOIN_PX / 2)).astype(np.int64)
        _, first, inv = np.unique(cell, axis=0, return_index=True, return_inverse=True)
        keep = live[first[inv.reshape(-1)]]
        dup = keep != live
        if dup.any():
            self.parent[live[dup]] = keep[dup]
            self.poff[live[dup]] = self.pos[live[dup]] - self.pos[keep[dup]]

    def join(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track ids and offsets for the keypoints ``xy`` (c, 2) of a kept frame."""
        roots = self._roots()
        ids = np.full(len(xy), -1, np.int64)
        if len(roots) and len(xy):
            j = nearest_within(xy, self.pos[roots], JOIN_PX)
            ids[j >= 0] = roots[j[j >= 0]]
        new = np.where(ids < 0)[0]
        m = len(self.pos)
        ids[new] = m + np.arange(len(new))
        self.pos = np.concatenate([self.pos, xy[new].astype(np.float32)])
        self.alive = np.concatenate([self.alive, np.ones(len(new), bool)])
        self.parent = np.concatenate([self.parent, m + np.arange(len(new))])
        self.poff = np.concatenate([self.poff, np.zeros((len(new), 2), np.float32)])
        return ids, (xy - self.pos[ids]).astype(np.float32)

    def where(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Current positions (c, 2) and whether still tracked (c,) of tracks ``ids``."""
        cur = ids.copy()
        acc = np.zeros((len(ids), 2), np.float32)
        while True:
            par = self.parent[cur]
            moving = par != cur
            if not moving.any():
                break
            acc[moving] += self.poff[cur[moving]]
            cur = par
        return self.pos[cur] + acc, self.alive[cur]



def cache_root(cache_dir: str | Path | None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("COVGS_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "covgs" / "learn"


def _cache_folder(opened: OpenedDataset, cfg: PrepConfig, cache_dir: str | Path | None) -> Path:
    return cache_root(cache_dir) / opened.hash / cfg.key()


def _video_file(folder: Path, episode: int, camera: str) -> Path:
    return folder / f"ep{episode:04d}_{camera}.npz"


def _lines_file(folder: Path, episode: int, camera: str) -> Path:
    return folder / f"ep{episode:04d}_{camera}.lines.npz"


def _files(folder: Path, episode: int, camera: str, cfg: PrepConfig) -> list[Path]:
    return [_video_file(folder, episode, camera)] + (
        [_lines_file(folder, episode, camera)] if cfg.line_images else [])


def is_prepared(opened: OpenedDataset, episode: int, cfg: PrepConfig,
                cache_dir: str | Path | None = None) -> bool:
    """Whether every camera's video of ``episode`` is in the cache."""
    folder = _cache_folder(opened, cfg, cache_dir)
    return all(f.exists() for c in opened.ds.cameras
               for f in _files(folder, episode, c.name, cfg))


def prepare_dataset(opened: OpenedDataset, index: int, cfg: PrepConfig,
                    cache_dir: str | Path | None = None,
                    log: Callable[[str], None] | None = None,
                    episodes: Collection[int] | None = None) -> list[PreparedVideo]:
    """Every (episode, camera) video of a dataset (of ``episodes`` only, if given), prepared
    or read from the cache."""
    folder = _cache_folder(opened, cfg, cache_dir)
    folder.mkdir(parents=True, exist_ok=True)
    os.utime(folder)  # marks the entry as used, for `covgs cache prune --older-than/--max-gb`
    extractor = FeatureExtractor(cfg.max_keypoints, cfg.patch_size, grid=cfg.grid,
                                 fine=cfg.fine_grid, context=cfg.context)
    cams = [c.name for c in opened.ds.cameras]
    size_of = {c.name: (int(c.width), int(c.height)) for c in opened.ds.cameras}
    videos: list[PreparedVideo] = []
    for ep in opened.ds.episodes:
        if episodes is not None and int(ep.index) not in episodes:
            continue
        files = {cam: _video_file(folder, int(ep.index), cam) for cam in cams}
        lines = {cam: _lines_file(folder, int(ep.index), cam) for cam in cams}
        todo = [cam for cam in cams if not files[cam].exists()]
        todo_lines = [cam for cam in cams if cfg.line_images and not lines[cam].exists()]
        if todo or todo_lines:
            if log:
                log(f"preparing {opened.name} episode {ep.index} ({ep.length} frames)")
            per_cam: dict[str, list[np.ndarray]] = {cam: [] for cam in cams}
            for fr in opened.ds.frames(int(ep.index)):
                for cam in cams:
                    per_cam[cam].append(np.asarray(fr.images[cam]))
            for cam in todo:
                arrays: dict[str, Any] = dict(prepare_video(per_cam[cam], cfg, extractor))
                _save(files[cam], length=len(per_cam[cam]), **arrays)
            for cam in todo_lines:
                keep = np.load(files[cam])["frame"]
                _save(lines[cam], line_images=np.stack([line_image(per_cam[cam][int(f)])
                                                        for f in keep]))
        for cam in cams:
            z = np.load(files[cam])
            videos.append(PreparedVideo(
                dataset=index, episode=int(ep.index), camera=cam, hammer=str(ep.hammer),
                size=size_of[cam], xy=z["xy"], xy_next=z["xy_next"], xy_final=z["xy_final"],
                count=z["count"], desc=z["desc"], patches=npz_member(files[cam], "patches"),
                frame=z["frame"], length=int(z["length"]), ok_next=z["ok_next"],
                ok_final=z["ok_final"], dt_next=cfg.track_delta / float(opened.ds.fps),
                line_images=(npz_member(lines[cam], "line_images") if cfg.line_images
                             else None)))
    return videos


def npz_member(path: Path, name: str) -> np.ndarray:
    """Array ``name`` of the ``.npz`` at ``path``, mapped read-only from the file where
    ``np.savez`` stored it uncompressed (else read whole, as ``np.load`` does).

    The patches are nine tenths of a preparation (35 of 37 MB a video of the full preset):
    reading them whole took each ensemble member 25 s of its start, and each member held its
    own copy of all of them, where a step reads a few frames'. Mapped, the members share the
    page cache's one copy and read only what they index."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(f"{name}.npy")
    if info.compress_type != zipfile.ZIP_STORED:
        return np.asarray(np.load(path)[name])
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local = f.read(30)  # the local file header; its name and extra field lengths may
        # differ from the central directory's (zip64 extras), so they are read here
        if local[:4] != b"PK\x03\x04":
            raise ValueError(f"{path}: no local zip header for {name}.npy")
        name_len, extra_len = struct.unpack("<HH", local[26:30])
        f.seek(info.header_offset + 30 + name_len + extra_len)
        version = np.lib.format.read_magic(f)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read(f)
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(f"{path}: {name} holds Python objects")
    if int(np.prod(shape)) == 0:
        return np.zeros(shape, dtype)
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape,
                     order="F" if fortran else "C")


def _save(path: Path, **arrays: Any) -> None:
    """Written whole or not at all: a crash mid-write leaves no file the cache would trust."""
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def dataset_fingerprint(hashes: list[str], cfg: PrepConfig) -> str:
    return hashlib.sha1(json.dumps([hashes, cfg.key()]).encode()).hexdigest()[:16]
