"""Demonstration and evaluation videos on disk, in the LeRobot dataset layout (v3.0).

Layout (as LeRobot's ``lerobot.datasets.utils`` lays it out)::

    meta/info.json                                   codebase_version "v3.0", fps, features
    meta/stats.json                                  per-feature statistics
    meta/tasks.parquet                               task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode
    data/chunk-000/file-000.parquet                  one row per frame
    videos/observation.images.<cam>/chunk-000/file-000.mp4   every episode of one camera

Frame rows carry LeRobot's columns (``index``, ``episode_index``, ``frame_index``,
``timestamp``, ``task_index``, ``observation.state``) and the ground truth of the frame:
flattened, for tools (``truth.world.<point>`` (3,), ``truth.px.<cam>.<point>`` (3,) as
(u, v, depth), ``truth.T_world_tool`` / ``truth.T_world_target`` (16,) row-major,
``truth.frame_id``, ``truth.stamp``), and whole as ``truth.msgpack`` (the covgs wire encoding
of :class:`~covgs_shared.messages.Truth`), which is what :class:`Dataset` reads back: exact.
Episode rows add ``hammer``, ``kind`` ("human" | "robot") and ``meta_json``; ``info.json``
adds a ``covgs`` section with the cameras (K, T_world_cam) and the writer's ``info``.

Video: H.264 (libx264) at a low CRF, because perception extracts ORB features from the decoded
frames and needs them close to the rendered ones. Pure module: numpy, pyarrow, PyAV.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from covgs_shared.messages import CameraInfo, Truth, pack_mask, unpack_mask
from covgs_shared.wire import WireError, decode_as, encode

__all__ = [
    "CODEBASE_VERSION",
    "DatasetError",
    "DatasetWriter",
    "Dataset",
    "EpisodeInfo",
    "Frame",
    "is_dataset",
    "content_hash",
    "self_mask_column",
    "video_key",
]

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CHUNKS_SIZE = 1000
KINDS = ("human", "robot")


class DatasetError(ValueError):
    """A folder that is not a readable dataset, or a write that breaks the format."""


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


@dataclass
class EpisodeInfo:
    index: int
    length: int
    hammer: str
    kind: str
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class Frame:
    """One frame set: ``images`` camera -> HxWx3 uint8 RGB (decoded video); ``self_masks``
    camera -> HxW bool, the robot's own pixels, for a dataset recorded with them."""

    index: int  # frame index within the episode
    timestamp: float  # seconds from the episode start
    images: dict[str, np.ndarray]
    truth: Truth
    joints: np.ndarray | None
    self_masks: dict[str, np.ndarray] = field(default_factory=dict)


def self_mask_column(camera: str) -> str:
    """The frame rows' column of a camera's self mask: ``numpy.packbits`` of the HxW bool
    mask, row-major (as ``Image.self_mask``), null where the frame has none."""
    return f"observation.self_mask.{camera}"


# ---------------------------------------------------------------------------- camera info


def _camera_to_json(c: CameraInfo) -> dict[str, Any]:
    return {"name": c.name, "width": int(c.width), "height": int(c.height),
            "K": np.asarray(c.K, dtype=np.float64).tolist(),
            "dist": np.asarray(c.dist, dtype=np.float64).tolist(),
            "T_world_cam": None if c.T_world_cam is None else np.asarray(c.T_world_cam).tolist(),
            "rate_hz": float(c.rate_hz)}


def _camera_from_json(d: dict[str, Any]) -> CameraInfo:
    return CameraInfo(name=d["name"], width=int(d["width"]), height=int(d["height"]),
                      K=np.asarray(d["K"], dtype=np.float64),
                      dist=np.asarray(d.get("dist", [0.0] * 5), dtype=np.float64),
                      T_world_cam=None if d.get("T_world_cam") is None
                      else np.asarray(d["T_world_cam"], dtype=np.float64),
                      rate_hz=float(d.get("rate_hz", 0.0)))


# ---------------------------------------------------------------------------- video


class _VideoWriter:
    """Appends RGB frames to one mp4; pts counts frames, so time = pts / fps exactly."""

    def __init__(self, path: Path, width: int, height: int, fps: int, crf: int, gop: int) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.width, self.height = width, height
        self._container = av.open(str(path), "w")
        # full-resolution chroma: 4:2:0 smears coloured edges (keypoint patches are coloured),
        # and it would also need even sizes
        self.pix_fmt = "yuv444p"
        stream = self._container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, self.pix_fmt
        stream.time_base = Fraction(1, fps)
        stream.options = {"crf": str(crf), "preset": "veryfast", "g": str(gop), "bf": "0"}
        self._stream = stream
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts = self.frames
        self.frames += 1
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()


def _decode_range(path: Path, fps: float, start: int, count: int) -> Iterator[np.ndarray]:
    """Frames ``start`` .. ``start + count - 1`` (file frame numbers) as HxWx3 uint8 RGB."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        tb = stream.time_base
        assert tb is not None
        if start > 0:
            container.seek(int(math.floor(start / fps / tb)), stream=stream, backward=True,
                           any_frame=False)
        got = 0
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            idx = int(round(float(frame.pts * tb) * fps))
            if idx < start:
                continue
            yield frame.to_ndarray(format="rgb24")
            got += 1
            if got >= count:
                return
    if got < count:
        raise DatasetError(f"{path}: {got} of {count} frames from frame {start}")


# ---------------------------------------------------------------------------- writer


class DatasetWriter:
    """Writes a dataset frame by frame; images are encoded as they come (never held).

    ``info`` goes to ``info.json`` under ``covgs`` (``joint_names`` there sizes the state;
    ``task`` names the task, default "hammering"; ``robot_type`` is LeRobot's field).
    """

    def __init__(self, root: str | Path, fps: int, cameras: list[CameraInfo], info: dict[str, Any],
                 crf: int = 10, gop: int | None = None, self_masks: bool = False) -> None:
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            raise DatasetError(f"{self.root} exists and is not empty")
        if not cameras:
            raise DatasetError("a dataset needs at least one camera")
        if fps <= 0 or int(fps) != fps:
            raise DatasetError("fps must be a positive integer (LeRobot's convention)")
        self.root.mkdir(parents=True, exist_ok=True)
        self.fps = int(fps)
        self.cameras = list(cameras)
        self.info = dict(info)
        self.joint_names = [str(n) for n in info.get("joint_names", [])]
        self.task = str(info.get("task", "hammering"))
        # frames carry the robot's self masks (columns self_mask_column(cam)); lossless in the
        # frame table, not in the lossy video
        self.self_masks = bool(self_masks)
        gop = gop or self.fps
        self._videos = {
            c.name: _VideoWriter(self.root / VIDEO_PATH.format(video_key=video_key(c.name), chunk_index=0,
                                                               file_index=0),
                                 c.width, c.height, self.fps, crf, gop)
            for c in self.cameras
        }
        self._rows: list[dict[str, Any]] = []
        self._episodes: list[dict[str, Any]] = []
        self._total = 0
        self._data_writer: pq.ParquetWriter | None = None
        self._schema: pa.Schema | None = None
        self._point_names: list[str] | None = None
        self._img_stats = {c.name: _ImageStats() for c in self.cameras}
        self._state_rows: list[np.ndarray] = []
        self._state_dim_written = 0
        self._closed = False

    # --------------------------------------------------------------- frames

    def add_frame(self, images: dict[str, np.ndarray], truth: Truth,
                  joints: np.ndarray | None = None,
                  self_masks: dict[str, np.ndarray] | None = None) -> None:
        """One frame set; ``self_masks`` camera -> HxW bool (a writer made with
        ``self_masks``; a camera without one gets null)."""
        if self._closed:
            raise DatasetError("writer is closed")
        if self_masks and not self.self_masks:
            raise DatasetError("self_masks given to a writer made without self_masks=True")
        packed: dict[str, bytes | None] = {}
        for c in self.cameras:
            m = (self_masks or {}).get(c.name)
            if m is not None and np.shape(m) != (c.height, c.width):
                raise DatasetError(f"camera {c.name}: self mask {np.shape(m)}, expected "
                                   f"({c.height}, {c.width})")
            packed[c.name] = None if m is None else pack_mask(m).tobytes()
        if set(images) != {c.name for c in self.cameras}:
            raise DatasetError(f"images for {sorted(images)}, cameras are {[c.name for c in self.cameras]}")
        for c in self.cameras:
            img = images[c.name]
            if img.shape != (c.height, c.width, 3) or img.dtype != np.uint8:
                raise DatasetError(f"camera {c.name}: image {img.shape} {img.dtype}, "
                                   f"expected ({c.height}, {c.width}, 3) uint8")
        if self._point_names is None:
            self._point_names = list(truth.points_world)
        n_state = len(self.joint_names)
        if joints is not None:
            state = np.asarray(joints, dtype=np.float32).reshape(-1)
            if not self.joint_names:
                self.joint_names = [f"joint_{i}" for i in range(state.shape[0])]
                n_state = state.shape[0]
            if state.shape != (n_state,):
                raise DatasetError(f"joints has {state.shape[0]} values, joint_names {n_state}")
            if self._schema is not None and self._state_dim_written != n_state:
                raise DatasetError("joint count changed after the first episode")
        for c in self.cameras:
            self._videos[c.name].add(np.ascontiguousarray(images[c.name]))
            self._img_stats[c.name].add(images[c.name])
        frame_index = len(self._rows)
        self._rows.append({"truth": truth, "joints": None if joints is None else state,
                           "frame_index": frame_index, "self_masks": packed})

    def end_episode(self, meta: dict[str, Any]) -> EpisodeInfo:
        if not self._rows:
            raise DatasetError("end_episode without frames")
        for req in ("hammer", "kind"):
            if req not in meta:
                raise DatasetError(f"episode meta needs {req!r}")
        if meta["kind"] not in KINDS:
            raise DatasetError(f"kind must be one of {KINDS}, got {meta['kind']!r}")
        ep = len(self._episodes)
        table = self._episode_table(ep)
        if self._data_writer is None:
            self._schema = table.schema
            self._state_dim_written = len(self.joint_names)
            path = self.root / DATA_PATH.format(chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(str(path), self._schema)
        self._data_writer.write_table(table.cast(self._schema))
        length = len(self._rows)
        row: dict[str, Any] = {
            "episode_index": ep, "tasks": [self.task], "length": length,
            "dataset_from_index": self._total, "dataset_to_index": self._total + length,
            "data/chunk_index": 0, "data/file_index": 0,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
        }
        for c in self.cameras:
            k = video_key(c.name)
            first = self._videos[c.name].frames - length
            row[f"videos/{k}/chunk_index"] = 0
            row[f"videos/{k}/file_index"] = 0
            row[f"videos/{k}/from_timestamp"] = first / self.fps
            row[f"videos/{k}/to_timestamp"] = (first + length) / self.fps
        row["hammer"] = str(meta["hammer"])
        row["kind"] = str(meta["kind"])
        row["meta_json"] = json.dumps(_jsonable(meta), sort_keys=True)
        self._episodes.append(row)
        self._total += length
        self._rows = []
        return EpisodeInfo(ep, length, row["hammer"], row["kind"], dict(meta))

    def _episode_table(self, ep: int) -> pa.Table:
        n = len(self._rows)
        assert self._point_names is not None
        n_state = len(self.joint_names)
        cols: dict[str, Any] = {
            "timestamp": pa.array([r["frame_index"] / self.fps for r in self._rows], pa.float32()),
            "frame_index": pa.array([r["frame_index"] for r in self._rows], pa.int64()),
            "episode_index": pa.array([ep] * n, pa.int64()),
            "index": pa.array(range(self._total, self._total + n), pa.int64()),
            "task_index": pa.array([0] * n, pa.int64()),
        }
        states = [r["joints"] if r["joints"] is not None else np.zeros(n_state, np.float32)
                  for r in self._rows]
        self._state_rows += [s for s, r in zip(states, self._rows, strict=True) if r["joints"] is not None]
        cols["observation.state"] = pa.array([s.tolist() for s in states], pa.list_(pa.float32()))
        cols["observation.state_valid"] = pa.array([r["joints"] is not None for r in self._rows], pa.bool_())
        nan3 = [math.nan] * 3
        for name in self._point_names:
            cols[f"truth.world.{name}"] = pa.array(
                [np.asarray(r["truth"].points_world[name]).tolist() if name in r["truth"].points_world
                 else nan3 for r in self._rows], pa.list_(pa.float64()))
        for c in self.cameras:
            for name in self._point_names:
                vals = []
                for r in self._rows:
                    px = r["truth"].points_px.get(c.name, {})
                    vals.append(np.asarray(px[name]).tolist() if name in px else nan3)
                cols[f"truth.px.{c.name}.{name}"] = pa.array(vals, pa.list_(pa.float64()))
        for attr in ("T_world_tool", "T_world_target"):
            cols[f"truth.{attr}"] = pa.array(
                [np.asarray(getattr(r["truth"], attr), dtype=np.float64).reshape(-1).tolist()
                 for r in self._rows], pa.list_(pa.float64()))
        cols["truth.frame_id"] = pa.array([int(r["truth"].frame_id) for r in self._rows], pa.int64())
        cols["truth.stamp"] = pa.array([float(r["truth"].stamp) for r in self._rows], pa.float64())
        cols["truth.msgpack"] = pa.array([encode(r["truth"]) for r in self._rows], pa.binary())
        if self.self_masks:
            for c in self.cameras:
                cols[self_mask_column(c.name)] = pa.array(
                    [r["self_masks"][c.name] for r in self._rows], pa.binary())
        return pa.table(cols)

    # --------------------------------------------------------------- finish

    def _features(self) -> dict[str, Any]:
        feats: dict[str, Any] = {}
        for c in self.cameras:
            v = self._videos[c.name]
            feats[video_key(c.name)] = {
                "dtype": "video", "shape": [c.height, c.width, 3],
                "names": ["height", "width", "channels"],
                "info": {"video.height": c.height, "video.width": c.width, "video.codec": "h264",
                         "video.pix_fmt": v.pix_fmt, "video.is_depth_map": False,
                         "video.fps": float(self.fps), "video.channels": 3, "has_audio": False},
            }
        feats["observation.state"] = {"dtype": "float32", "shape": [len(self.joint_names)],
                                      "names": list(self.joint_names)}
        feats["observation.state_valid"] = {"dtype": "bool", "shape": [1], "names": None}
        for name in self._point_names or []:
            feats[f"truth.world.{name}"] = {"dtype": "float64", "shape": [3], "names": ["x", "y", "z"]}
        for c in self.cameras:
            for name in self._point_names or []:
                feats[f"truth.px.{c.name}.{name}"] = {"dtype": "float64", "shape": [3],
                                                      "names": ["u", "v", "depth"]}
        for attr in ("T_world_tool", "T_world_target"):
            feats[f"truth.{attr}"] = {"dtype": "float64", "shape": [16], "names": None}
        feats["truth.frame_id"] = {"dtype": "int64", "shape": [1], "names": None}
        feats["truth.stamp"] = {"dtype": "float64", "shape": [1], "names": None}
        feats["truth.msgpack"] = {"dtype": "binary", "shape": [1], "names": None}
        for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
        return feats

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._rows:
            raise DatasetError("close with an unfinished episode: call end_episode first")
        for v in self._videos.values():
            v.close()
        if self._data_writer is not None:
            self._data_writer.close()
        else:
            shutil.rmtree(self.root / "videos", ignore_errors=True)
            raise DatasetError("no episode was recorded")
        meta = self.root / "meta"
        ep_path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self._episodes), str(ep_path))
        _write_tasks(self.root / TASKS_PATH, [self.task])
        n = len(self._episodes)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": str(self.info.get("robot_type", "kuka_iiwa")),
            "total_episodes": n, "total_frames": self._total, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
            "fps": self.fps, "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": self._features(),
            "covgs": {"cameras": [_camera_to_json(c) for c in self.cameras],
                      "info": _jsonable(self.info), "points": list(self._point_names or [])},
        }
        (meta / "info.json").write_text(json.dumps(info, indent=2))
        stats: dict[str, Any] = {k: s.result() for k, s in
                                 ((video_key(c), self._img_stats[c]) for c in self._img_stats)}
        if self._state_rows:
            a = np.stack(self._state_rows).astype(np.float64)
            stats["observation.state"] = {"min": a.min(0).tolist(), "max": a.max(0).tolist(),
                                          "mean": a.mean(0).tolist(), "std": a.std(0).tolist(),
                                          "count": [int(a.shape[0])]}
        (meta / "stats.json").write_text(json.dumps(stats, indent=2))

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:  # leave what was written, but release the files
            self._rows = []
            with contextlib.suppress(DatasetError):
                self.close()


class _ImageStats:
    """Per-channel statistics in [0, 1] (LeRobot's image normalisation), on every 4th pixel."""

    def __init__(self) -> None:
        self.n = 0
        self.s = np.zeros(3)
        self.s2 = np.zeros(3)
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)

    def add(self, img: np.ndarray) -> None:
        sub = img[::4, ::4].reshape(-1, 3).astype(np.float64) / 255.0
        self.n += sub.shape[0]
        self.s += sub.sum(0)
        self.s2 += (sub * sub).sum(0)
        self.lo = np.minimum(self.lo, sub.min(0))
        self.hi = np.maximum(self.hi, sub.max(0))

    def result(self) -> dict[str, Any]:
        mean = self.s / max(self.n, 1)
        std = np.sqrt(np.maximum(self.s2 / max(self.n, 1) - mean**2, 0.0))

        def c(v: np.ndarray) -> list[list[list[float]]]:
            return [[[float(x)]] for x in v]  # shape (3, 1, 1), channel first

        return {"min": c(self.lo), "max": c(self.hi), "mean": c(mean), "std": c(std),
                "count": [self.n]}


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """LeRobot reads this with pandas: the task string is the DataFrame index."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["__index_level_0__"], "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0",
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    return v


# ---------------------------------------------------------------------------- reader


def _missing(root: Path) -> list[str]:
    """What a covgs dataset at ``root`` lacks (empty when complete)."""
    if not root.is_dir():
        return [f"{root} (not a folder)"]
    info_path = root / INFO_PATH
    if not info_path.is_file():
        return [INFO_PATH]
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        return [f"{INFO_PATH} (unreadable: {e})"]
    out = []
    if info.get("codebase_version") != CODEBASE_VERSION:
        out.append(f"codebase_version {CODEBASE_VERSION} in {INFO_PATH}")
    if "covgs" not in info or "cameras" not in info.get("covgs", {}):
        out.append(f"the covgs section (cameras) of {INFO_PATH}")
        return out
    for rel in (EPISODES_PATH.format(chunk_index=0, file_index=0),
                DATA_PATH.format(chunk_index=0, file_index=0), TASKS_PATH):
        if not (root / rel).is_file():
            out.append(rel)
    for c in info["covgs"]["cameras"]:
        rel = VIDEO_PATH.format(video_key=video_key(c["name"]), chunk_index=0, file_index=0)
        if not (root / rel).is_file():
            out.append(rel)
    return out


def is_dataset(path: str | Path) -> bool:
    return not _missing(Path(path))


class Dataset:
    """Read a dataset written by :class:`DatasetWriter`."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        missing = _missing(self.root)
        if missing:
            raise DatasetError(f"{self.root} is not a covgs dataset: missing {', '.join(missing)}")
        self.info: dict[str, Any] = json.loads((self.root / INFO_PATH).read_text())
        self.fps = int(self.info["fps"])
        self.cameras = [_camera_from_json(c) for c in self.info["covgs"]["cameras"]]
        self.joint_names: list[str] = list(self.info["features"]["observation.state"]["names"] or [])
        ep_table = pq.read_table(str(self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)))
        self._ep_rows = ep_table.to_pylist()
        self.episodes = [EpisodeInfo(int(r["episode_index"]), int(r["length"]), str(r["hammer"]),
                                     str(r["kind"]), json.loads(r["meta_json"]))
                         for r in self._ep_rows]
        self._data: pa.Table | None = None

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def total_frames(self) -> int:
        return int(self.info["total_frames"])

    def _table(self) -> pa.Table:
        if self._data is None:
            path = str(self.root / DATA_PATH.format(chunk_index=0, file_index=0))
            have = set(pq.read_schema(path).names)
            masks = [self_mask_column(c.name) for c in self.cameras
                     if self_mask_column(c.name) in have]
            self._data = pq.read_table(
                path, columns=["episode_index", "frame_index", "timestamp", "observation.state",
                               "observation.state_valid", "truth.msgpack", *masks])
        return self._data

    def truths(self, episode_index: int) -> list[Truth]:
        """The ground truth of every frame of an episode, without decoding video."""
        row = self._ep_row(episode_index)
        t = self._table().slice(row["dataset_from_index"], row["length"])
        return [self._truth(b) for b in t.column("truth.msgpack").to_pylist()]

    def _ep_row(self, episode_index: int) -> dict[str, Any]:
        if not 0 <= episode_index < len(self._ep_rows):
            raise IndexError(f"episode {episode_index} of {len(self._ep_rows)}")
        return self._ep_rows[episode_index]

    def _truth(self, blob: bytes) -> Truth:
        try:
            return decode_as(Truth, blob)
        except WireError as e:
            raise DatasetError(f"{self.root}: a truth record does not decode: {e}") from e

    def frames(self, episode_index: int) -> Iterator[Frame]:
        row = self._ep_row(episode_index)
        length = int(row["length"])
        t = self._table().slice(int(row["dataset_from_index"]), length)
        decoders = {}
        for c in self.cameras:
            k = video_key(c.name)
            path = self.root / VIDEO_PATH.format(video_key=k, chunk_index=int(row[f"videos/{k}/chunk_index"]),
                                                 file_index=int(row[f"videos/{k}/file_index"]))
            start = int(round(float(row[f"videos/{k}/from_timestamp"]) * self.fps))
            decoders[c.name] = _decode_range(path, self.fps, start, length)
        states = t.column("observation.state").to_pylist()
        valid = t.column("observation.state_valid").to_pylist()
        blobs = t.column("truth.msgpack").to_pylist()
        stamps = t.column("timestamp").to_pylist()
        fidx = t.column("frame_index").to_pylist()
        mask_cols = {c.name: (c, t.column(self_mask_column(c.name)).to_pylist())
                     for c in self.cameras if self_mask_column(c.name) in t.column_names}
        for i in range(length):
            images = {name: next(dec) for name, dec in decoders.items()}
            masks = {name: unpack_mask(col[i], c.width, c.height)
                     for name, (c, col) in mask_cols.items() if col[i] is not None}
            yield Frame(index=int(fidx[i]), timestamp=float(stamps[i]), images=images,
                        truth=self._truth(blobs[i]),
                        joints=np.asarray(states[i], dtype=np.float32) if valid[i] else None,
                        self_masks=masks)


def content_hash(root: str | Path) -> str:
    """SHA-256 over every file of the dataset (relative path, size, bytes), sorted by path."""
    base = Path(root)
    if not base.is_dir():
        raise DatasetError(f"{base} is not a folder")
    h = hashlib.sha256()
    for path in sorted(q for q in base.rglob("*") if q.is_file()):
        rel = path.relative_to(base).as_posix()
        h.update(rel.encode() + b"\0" + str(path.stat().st_size).encode() + b"\0")
        with path.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()
