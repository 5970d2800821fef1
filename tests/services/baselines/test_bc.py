"""Behaviour cloning without the bus: data preparation, the CNN learning a tiny data set,
model files."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from covgs_baselines.bc import (
    BCConfig,
    BCPredictor,
    Samples,
    load_samples,
    make_net,
    preprocess,
    save_model,
    targets_of,
    train,
)

W, H = 32, 24


def _images(q: np.ndarray) -> dict[str, np.ndarray]:
    """Two 'cameras' seeing a square whose position follows joints 0 and 1."""
    out = {}
    for c, name in enumerate(("left", "right")):
        img = np.full((H * 4, W * 4, 3), 30 + 40 * c, np.uint8)  # 4x the model size: preprocess resizes
        x = int(np.clip(20 + 40 * q[0], 0, W * 4 - 16))
        y = int(np.clip(20 + 30 * q[1 - c], 0, H * 4 - 16))
        img[y:y + 16, x:x + 16] = [240, 200, 40]
        out[name] = img
    return out


def test_preprocess_stacks_cameras_as_channels():
    ims = _images(np.zeros(7))
    x = preprocess(ims, ["right", "left"], W, H)
    assert x.shape == (6, H, W) and x.dtype == np.uint8
    assert np.array_equal(x[3:], preprocess({"left": ims["left"]}, ["left"], W, H))
    with pytest.raises(KeyError):
        preprocess(ims, ["top"], W, H)


def test_targets_look_ahead_and_stop_at_the_end():
    q = np.arange(5, dtype=np.float32)[:, None] * np.ones((1, 7), np.float32)
    assert targets_of(q, 2)[:, 0].tolist() == [2, 3, 4, 4, 4]
    assert targets_of(q, 0)[:, 0].tolist() == [0, 1, 2, 3, 4]
    assert targets_of(q, -1)[:, 0].tolist() == [4, 4, 4, 4, 4]


def _samples(n: int, seed: int) -> Samples:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.5, 0.5, (n, 7)).astype(np.float32)
    x = np.stack([preprocess(_images(qi), ["left", "right"], W, H) for qi in q])
    y = q.copy()
    y[:, 2:] = 0.1 * q[:, :1]  # the other joints follow joint 0: everything is visible
    return Samples(x=x, y=y, episode=np.arange(n), goal=np.zeros(n, bool), hammers=["A"] * n,
                   joint_names=[f"j{i}" for i in range(7)], cameras=["left", "right"])


def test_the_cnn_overfits_a_tiny_dataset_and_round_trips(tmp_path):
    torch.set_num_threads(1)
    s = _samples(48, 0)
    cfg = BCConfig(width=W, height=H, channels=(8, 16, 16, 16), hidden=32, dropout=0.0, epochs=40,
                   batch=16, lr=3e-3, seed=1, threads=1)
    net, metrics, mean, std = train(s, cfg)
    losses = [h["loss"] for h in metrics["history"]]
    assert losses[-1] < 0.1 * losses[0], losses
    assert metrics["train"]["rmse_rad"] < 0.06, metrics["train"]
    # deterministic for a seed
    net2, metrics2, _, _ = train(s, cfg)
    assert metrics2["history"][-1]["loss"] == pytest.approx(losses[-1], rel=1e-5)
    path = save_model(tmp_path / "m.pt", net, cfg, mean, std, s.joint_names, s.cameras, metrics, ["x"])
    pred = BCPredictor.load(path)
    assert pred.cameras == ["left", "right"] and pred.metrics["train"] == metrics["train"]
    q = np.array([0.2, -0.3, 0.02, 0.02, 0.02, 0.02, 0.02])
    got = pred.predict(_images(q))
    from covgs_baselines.bc import predict_batch

    direct = predict_batch(net, preprocess(_images(q), s.cameras, W, H)[None], mean, std)[0]
    assert np.allclose(got, direct, atol=1e-5)
    assert abs(got[0] - q[0]) < 0.15


def test_model_files_are_checked(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError):
        BCPredictor.load(tmp_path / "junk.pt")
    torch.save({"format": "other"}, str(tmp_path / "other.pt"))
    with pytest.raises(ValueError):
        BCPredictor.load(tmp_path / "other.pt")


def test_load_samples_reads_robot_episodes_of_a_dataset(tmp_path):
    from covgs_shared.dataset import DatasetWriter
    from covgs_shared.messages import CameraInfo, Truth

    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    cams = [CameraInfo(name=n, width=W * 4, height=H * 4, K=K) for n in ("left", "right")]
    names = [f"j{i}" for i in range(7)]
    qs = {0: np.linspace(0, 0.4, 12), 1: np.linspace(0.1, -0.3, 9)}
    with DatasetWriter(tmp_path / "ds", fps=20, cameras=cams, info={"joint_names": names}) as w:
        for ep, (kind, path) in enumerate([("robot", qs[0]), ("human", None), ("robot", qs[1])]):
            n = len(path) if path is not None else 6
            for i in range(n):
                q = np.full(7, path[i], np.float32) if path is not None else None
                truth = Truth(points_world={"a": np.zeros(3)}, points_px={}, frame_id=i, stamp=i / 20)
                w.add_frame(_images(q if q is not None else np.zeros(7)), truth, q)
            w.end_episode({"hammer": "A", "kind": kind, "seed": ep})
    cfg = BCConfig(width=W, height=H, horizon=3, stride=1)
    s = load_samples([tmp_path / "ds"], cfg)
    assert len(s) == 21 and s.x.shape == (21, 6, H, W) and s.cameras == ["left", "right"]
    assert s.hammers == ["A", "A"] and s.joint_names == names
    assert np.allclose(s.y[0], qs[0][3], atol=1e-6) and np.allclose(s.y[11], qs[0][-1], atol=1e-6)
    assert s.goal[11] and not s.goal[0] and s.episode.tolist() == [0] * 12 + [1] * 9
    s2 = load_samples([tmp_path / "ds"], BCConfig(width=W, height=H, stride=2))
    assert len(s2) == 6 + 5
    net = make_net(cfg, 6, 7)
    assert net(torch.from_numpy(s.x[:2])).shape == (2, 7)
