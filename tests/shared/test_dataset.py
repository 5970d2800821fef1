"""The dataset format: written frame by frame, read back frame for frame (truth exact, video
near-identical), LeRobot v3 layout, refusal of folders that are not datasets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from covgs_shared.dataset import Dataset, DatasetError, DatasetWriter, content_hash, is_dataset
from covgs_shared.messages import CameraInfo, Truth

W, H = 96, 64


def _cams() -> list[CameraInfo]:
    K = np.array([[80.0, 0, W / 2], [0, 80.0, H / 2], [0, 0, 1]])
    return [CameraInfo(name=n, width=W, height=H, K=K, T_world_cam=np.eye(4) * (i + 1))
            for i, n in enumerate(["left", "right"])]


def _image(rng: np.random.Generator, i: int, cam: int) -> np.ndarray:
    """Smooth gradients plus a moving square: structure like a render, not noise."""
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([(xx * 2 + i * 3) % 256, (yy * 3 + cam * 40) % 256, (xx + yy) % 256], -1)
    x0 = (i * 5) % (W - 20)
    img[20:36, x0:x0 + 16] = [250, 30 + cam * 100, 20]
    return img.astype(np.uint8)


def _truth(rng: np.random.Generator, i: int) -> Truth:
    names = ["hammer.face_center", "hammer.head_axis.from", "hammer.head_axis.to", "nail.top"]
    return Truth(points_world={n: rng.normal(size=3) for n in names},
                 points_px={c: {n: rng.normal(size=3) * 100 for n in names} for c in ("left", "right")},
                 radii={"hammer.face_center": 0.016, "hammer.head_axis": 0.012, "nail.top": 0.008},
                 T_world_tool=rng.normal(size=(4, 4)), T_world_target=np.eye(4), hammer="A",
                 frame_id=1000 + i, stamp=0.05 * i)


def _write(root: Path) -> tuple[list[list[dict[str, np.ndarray]]], list[list[Truth]], list[np.ndarray]]:
    rng = np.random.default_rng(1)
    images, truths, joints = [], [], []
    with DatasetWriter(root, fps=20, cameras=_cams(), info={"joint_names": [f"j{k}" for k in range(7)]}) as w:
        for ep, (n, kind) in enumerate([(23, "human"), (31, "robot")]):
            ims, trs = [], []
            for i in range(n):
                im = {"left": _image(rng, i + ep * 7, 0), "right": _image(rng, i + ep * 7, 1)}
                tr = _truth(rng, i)
                q = rng.normal(size=7).astype(np.float32) if kind == "robot" else None
                w.add_frame(im, tr, q)
                ims.append(im)
                trs.append(tr)
                if q is not None:
                    joints.append(q)
            w.end_episode({"hammer": "A", "kind": kind, "seed": ep})
            images.append(ims)
            truths.append(trs)
    return images, truths, joints


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * np.log10(255.0**2 / mse)


def test_roundtrip_frame_for_frame(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    images, truths, joints = _write(root)
    assert is_dataset(root)
    ds = Dataset(root)
    assert ds.fps == 20 and [c.name for c in ds.cameras] == ["left", "right"]
    np.testing.assert_array_equal(ds.cameras[1].T_world_cam, np.eye(4) * 2)
    assert [(e.index, e.length, e.kind, e.hammer) for e in ds.episodes] == [(0, 23, "human", "A"),
                                                                           (1, 31, "robot", "A")]
    assert ds.episodes[1].meta["seed"] == 1
    j = 0
    for ep in (1, 0):  # the second episode first: seeking into the middle of the videos
        frames = list(ds.frames(ep))
        assert len(frames) == len(truths[ep])
        for i, fr in enumerate(frames):
            assert fr.index == i and fr.timestamp == pytest.approx(i / 20)
            assert fr.truth.encode() == truths[ep][i].encode()  # exact, every field
            for cam in ("left", "right"):
                got = fr.images[cam]
                assert got.shape == (H, W, 3) and got.dtype == np.uint8
                assert _psnr(got, images[ep][i][cam]) > 38, (ep, i, cam)
            if ep == 0:
                assert fr.joints is None
            else:
                np.testing.assert_array_equal(fr.joints, joints[i])  # type: ignore[arg-type]
                j += 1
    assert j == 31


def test_lerobot_layout(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    _write(root)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["total_episodes"] == 2 and info["total_frames"] == 54
    f = info["features"]
    assert f["observation.images.left"]["dtype"] == "video"
    assert f["observation.state"]["shape"] == [7]
    assert f["truth.px.right.hammer.face_center"]["names"] == ["u", "v", "depth"]
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert {k for k, v in f.items() if v["dtype"] != "video"} <= set(data.column_names)
    assert data.column("index").to_pylist() == list(range(54))
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert eps[1]["dataset_from_index"] == 23 and eps[1]["dataset_to_index"] == 54
    assert eps[1]["videos/observation.images.left/from_timestamp"] == pytest.approx(23 / 20)
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0]
    assert b"pandas" in (tasks.schema.metadata or {})
    # the flattened truth columns equal the exact record
    row = data.slice(5, 1).to_pylist()[0]
    assert row["truth.world.nail.top"] == pytest.approx(
        Dataset(root).truths(0)[5].points_world["nail.top"].tolist())
    for cam in ("left", "right"):
        assert (root / f"videos/observation.images.{cam}/chunk-000/file-000.mp4").stat().st_size > 0


def test_not_a_dataset_and_hash(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="meta/info.json"):
        Dataset(tmp_path)
    assert not is_dataset(tmp_path / "nowhere")
    root = tmp_path / "ds"
    _write(root)
    h = content_hash(root)
    assert h == content_hash(root) and len(h) == 64
    video = root / "videos/observation.images.right/chunk-000/file-000.mp4"
    data = video.read_bytes()
    video.unlink()
    with pytest.raises(DatasetError, match="observation.images.right"):
        Dataset(root)
    video.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    assert content_hash(root) != h


def test_writer_refuses_bad_input(tmp_path: Path) -> None:
    w = DatasetWriter(tmp_path / "ds", fps=10, cameras=_cams(), info={})
    rng = np.random.default_rng(0)
    with pytest.raises(DatasetError, match="images for"):
        w.add_frame({"left": _image(rng, 0, 0)}, _truth(rng, 0))
    with pytest.raises(DatasetError, match="expected"):
        w.add_frame({"left": _image(rng, 0, 0), "right": np.zeros((3, 3, 3), np.uint8)}, _truth(rng, 0))
    with pytest.raises(DatasetError, match="without frames"):
        w.end_episode({"hammer": "A", "kind": "human"})
    w.add_frame({"left": _image(rng, 0, 0), "right": _image(rng, 0, 1)}, _truth(rng, 0))
    with pytest.raises(DatasetError, match="kind"):
        w.end_episode({"hammer": "A", "kind": "dream"})
    w.end_episode({"hammer": "A", "kind": "human"})
    w.close()
    with pytest.raises(DatasetError, match="not empty"):
        DatasetWriter(tmp_path / "ds", fps=10, cameras=_cams(), info={})


def test_self_masks_are_kept_exactly_and_absent_where_not_recorded(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    masks = [{"left": rng.random((H, W)) < 0.3, "right": rng.random((H, W)) < 0.1}
             for _ in range(6)]
    with DatasetWriter(tmp_path / "m", fps=20, cameras=_cams(), info={}, self_masks=True) as w:
        for i, m in enumerate(masks):
            im = {"left": _image(rng, i, 0), "right": _image(rng, i, 1)}
            w.add_frame(im, _truth(rng, i), None, m if i != 2 else {"left": m["left"]})
        w.end_episode({"hammer": "A", "kind": "robot"})
    frames = list(Dataset(tmp_path / "m").frames(0))
    for i, (fr, m) in enumerate(zip(frames, masks, strict=True)):
        assert set(fr.self_masks) == ({"left"} if i == 2 else {"left", "right"})
        for cam, got in fr.self_masks.items():
            assert got.dtype == bool
            np.testing.assert_array_equal(got, m[cam])
    # a dataset written without them reads as before, with no masks
    _write(tmp_path / "plain")
    assert all(not fr.self_masks for fr in Dataset(tmp_path / "plain").frames(1))
    im = {"left": _image(rng, 0, 0), "right": _image(rng, 0, 1)}
    w = DatasetWriter(tmp_path / "x", fps=20, cameras=_cams(), info={})
    with pytest.raises(DatasetError, match="self_masks"):
        w.add_frame(im, _truth(rng, 0), None, {"left": masks[0]["left"]})
    w = DatasetWriter(tmp_path / "y", fps=20, cameras=_cams(), info={}, self_masks=True)
    with pytest.raises(DatasetError, match="self mask"):
        w.add_frame(im, _truth(rng, 0), None, {"left": np.zeros((H, W + 1), bool)})
