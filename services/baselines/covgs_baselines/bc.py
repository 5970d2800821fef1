"""Behaviour cloning: a 4-layer CNN regressing robot joint values from the camera images.

Pure: torch, numpy and OpenCV, no zenoh.

Input: every camera of the model (in its order) resized to ``width x height`` (INTER_AREA)
and stacked as channels (two cameras: 6 x H x W), scaled to [-0.5, 0.5]. Output: the 7 joint
values, standardised with the training set's mean and deviation (undone by :meth:`predict`).

Target of frame k of a demonstration of length L: the joint values ``horizon`` frames later,
``q[min(k + horizon, L - 1)]`` (``horizon < 0``: the demonstration's last frame, its goal).
With ``horizon = 0`` the network would regress the arm's *current* joint values, and driving
towards that target would not move the arm at all; a short look-ahead is the usual
behaviour-cloning reading of "image -> joint values" (the next waypoint of the demonstrated
motion), and at the goal the target is the goal itself.

Model file (``torch.save``): ``format``, ``config`` (this module's :class:`BCConfig`),
``state_dict``, ``y_mean``, ``y_std``, ``joint_names``, ``cameras``, ``metrics`` (per-epoch
loss, joint RMSE on the training and validation sets, at every frame and at the goal frames,
wall time) and ``datasets``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

MODEL_FORMAT = "covgs.BCModel/1"


@dataclass
class BCConfig:
    width: int = 128
    height: int = 96
    cameras: list[str] = field(default_factory=list)  # empty: every camera of the first dataset
    horizon: int = 10  # frames ahead (< 0: the episode's goal)
    stride: int = 2  # use every stride-th frame (neighbouring frames at 20 fps are near copies)
    channels: tuple[int, int, int, int] = (16, 32, 64, 64)
    hidden: int = 256
    dropout: float = 0.1
    epochs: int = 20
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    threads: int = 2


# ---------------------------------------------------------------------------- data


def preprocess(images: dict[str, np.ndarray], cameras: Sequence[str], width: int, height: int) -> np.ndarray:
    """Camera name -> HxWx3 uint8 RGB  ->  (3 * len(cameras), height, width) uint8."""
    planes = []
    for name in cameras:
        if name not in images:
            raise KeyError(f"no image from camera {name!r} (have {sorted(images)})")
        img = np.asarray(images[name])
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"camera {name}: expected HxWx3, got {img.shape}")
        if img.shape[:2] != (height, width):
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        planes.append(np.ascontiguousarray(img.transpose(2, 0, 1)))
    return np.concatenate(planes, axis=0).astype(np.uint8, copy=False)


def targets_of(q: np.ndarray, horizon: int) -> np.ndarray:
    """The regression target of every frame of one episode (see the module docstring)."""
    q = np.asarray(q, dtype=np.float32)
    n = q.shape[0]
    if horizon < 0:
        return np.repeat(q[-1:], n, axis=0)
    idx = np.minimum(np.arange(n) + horizon, n - 1)
    return np.asarray(q[idx])


@dataclass
class Samples:
    x: np.ndarray  # (N, C, H, W) uint8
    y: np.ndarray  # (N, d) float32
    episode: np.ndarray  # (N,) int: running episode number over all datasets
    goal: np.ndarray  # (N,) bool: a frame of the episode's final hold (q == last q)
    hammers: list[str]
    joint_names: list[str]
    cameras: list[str]

    def __len__(self) -> int:
        return int(self.x.shape[0])


def load_samples(roots: Sequence[str | Path], cfg: BCConfig,
                 log: Callable[[str], None] | None = None) -> Samples:
    """Every robot episode (frames with joint values) of the datasets at ``roots``."""
    from covgs_shared.dataset import Dataset

    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    eps: list[np.ndarray] = []
    goals: list[np.ndarray] = []
    hammers: list[str] = []
    names: list[str] = []
    cameras = list(cfg.cameras)
    n_ep = 0
    for root in roots:
        ds = Dataset(root)
        if not cameras:
            cameras = [c.name for c in ds.cameras]
        if names and ds.joint_names and ds.joint_names != names:
            raise ValueError(f"{root}: joints {ds.joint_names} differ from {names}")
        names = names or list(ds.joint_names)
        for ep in ds.episodes:
            if ep.kind != "robot":
                continue
            frames = [f for f in ds.frames(ep.index) if f.joints is not None]
            if len(frames) < 2:
                continue
            q = np.stack([f.joints for f in frames]).astype(np.float32)
            y = targets_of(q, cfg.horizon)
            keep = np.arange(0, len(frames), max(1, cfg.stride))
            xs.append(np.stack([preprocess(frames[i].images, cameras, cfg.width, cfg.height) for i in keep]))
            ys.append(y[keep])
            eps.append(np.full(len(keep), n_ep))
            goals.append(np.all(np.abs(q[keep] - q[-1]) < 1e-6, axis=1))
            hammers.append(ep.hammer)
            n_ep += 1
        if log:
            log(f"{root}: {sum(len(e) for e in eps)} frames so far from {n_ep} robot episodes")
    if not xs:
        raise ValueError(f"no robot episodes with joint values in {list(map(str, roots))}")
    return Samples(x=np.concatenate(xs), y=np.concatenate(ys), episode=np.concatenate(eps),
                   goal=np.concatenate(goals), hammers=hammers, joint_names=names, cameras=cameras)


# ---------------------------------------------------------------------------- the network


class BCNet(nn.Module):
    """Four stride-2 convolutions (BatchNorm, ReLU), then two fully connected layers."""

    def __init__(self, in_channels: int, out_dim: int, height: int, width: int,
                 channels: Sequence[int] = (16, 32, 64, 64), hidden: int = 256, dropout: float = 0.1) -> None:
        super().__init__()
        if len(channels) != 4:
            raise ValueError("four convolution layers: channels needs 4 values")
        layers: list[nn.Module] = []
        c_in = in_channels
        for i, c in enumerate(channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2, bias=False), nn.BatchNorm2d(c),
                       nn.ReLU(inplace=True)]
            c_in = c
        self.features = nn.Sequential(*layers)
        h, w = height, width
        for _ in range(4):
            h, w = (h + 1) // 2, (w + 1) // 2
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c_in * h * w, hidden), nn.ReLU(inplace=True),
                                  nn.Dropout(dropout), nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: (N, C, H, W) uint8 or float in [0, 255]."""
        x = x.float() / 255.0 - 0.5
        return torch.as_tensor(self.head(self.features(x)))


def make_net(cfg: BCConfig, in_channels: int, out_dim: int) -> BCNet:
    return BCNet(in_channels, out_dim, cfg.height, cfg.width, cfg.channels, cfg.hidden, cfg.dropout)


# ---------------------------------------------------------------------------- training


def _rmse(net: BCNet, s: Samples, mean: np.ndarray, std: np.ndarray, batch: int = 256) -> dict[str, Any]:
    """Joint RMSE (rad) over every frame and over the goal frames."""
    pred = predict_batch(net, s.x, mean, std, batch)
    err = pred - s.y
    out: dict[str, Any] = {"frames": len(s), "rmse_rad": float(np.sqrt(np.mean(err**2))),
                           "rmse_per_joint_rad": np.sqrt(np.mean(err**2, axis=0)).tolist()}
    if np.any(s.goal):
        g = err[s.goal]
        out["goal_rmse_rad"] = float(np.sqrt(np.mean(g**2)))
        out["goal_max_abs_rad"] = float(np.max(np.abs(g)))
    return out


@torch.no_grad()
def predict_batch(net: BCNet, x: np.ndarray, mean: np.ndarray, std: np.ndarray,
                  batch: int = 256) -> np.ndarray:
    net.eval()
    out = []
    for i in range(0, x.shape[0], batch):
        out.append(net(torch.from_numpy(x[i:i + batch])).numpy())
    return np.concatenate(out) * std + mean


def train(samples: Samples, cfg: BCConfig, val: Samples | None = None,
          log: Callable[[str], None] | None = None) -> tuple[BCNet, dict[str, Any], np.ndarray, np.ndarray]:
    """Train from scratch; deterministic for a given seed and thread count.

    Returns (net, metrics, y_mean, y_std).
    """
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(max(1, cfg.threads))
    rng = np.random.default_rng(cfg.seed)
    mean = samples.y.mean(axis=0).astype(np.float32)
    std = np.maximum(samples.y.std(axis=0), 1e-3).astype(np.float32)
    y_n = torch.from_numpy((samples.y - mean) / std)
    x_all = torch.from_numpy(samples.x)
    net = make_net(cfg, samples.x.shape[1], samples.y.shape[1])
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(samples)
    steps_per_epoch = max(1, math.ceil(n / cfg.batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.epochs * steps_per_epoch,
                                                pct_start=0.15)
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()
    for epoch in range(cfg.epochs):
        net.train()
        order = rng.permutation(n)
        total = 0.0
        for b in range(steps_per_epoch):
            idx = torch.from_numpy(order[b * cfg.batch:(b + 1) * cfg.batch])
            if idx.numel() < 2:  # BatchNorm needs two samples
                continue
            loss = nn.functional.mse_loss(net(x_all[idx]), y_n[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * idx.numel()
        row = {"epoch": epoch + 1, "loss": total / n, "wall_s": time.perf_counter() - t0}
        if val is not None and (epoch + 1 == cfg.epochs or (epoch + 1) % 5 == 0):
            row["val_rmse_rad"] = _rmse(net, val, mean, std)["rmse_rad"]
        history.append(row)
        if log:
            extra = f", val joint RMSE {row['val_rmse_rad']:.4f} rad" if "val_rmse_rad" in row else ""
            log(f"epoch {epoch + 1}/{cfg.epochs}: loss {row['loss']:.4f}{extra} ({row['wall_s']:.0f} s)")
    metrics: dict[str, Any] = {"history": history, "train": _rmse(net, samples, mean, std),
                               "train_wall_s": time.perf_counter() - t0, "episodes": len(samples.hammers),
                               "hammers": sorted(set(samples.hammers))}
    if val is not None:
        metrics["val"] = _rmse(net, val, mean, std)
        metrics["val_episodes"] = len(val.hammers)
    net.eval()
    return net, metrics, mean, std


# ---------------------------------------------------------------------------- model files


def save_model(path: str | Path, net: BCNet, cfg: BCConfig, mean: np.ndarray, std: np.ndarray,
               joint_names: list[str], cameras: list[str], metrics: dict[str, Any],
               datasets: Sequence[str] = ()) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    c = asdict(cfg)
    c["channels"] = list(cfg.channels)
    c["cameras"] = list(cameras)
    torch.save({"format": MODEL_FORMAT, "config": c, "state_dict": net.state_dict(),
                "y_mean": np.asarray(mean).tolist(), "y_std": np.asarray(std).tolist(),
                "joint_names": list(joint_names), "cameras": list(cameras), "metrics": metrics,
                "datasets": [str(d) for d in datasets]}, str(p))
    return p


class BCPredictor:
    """A trained model ready to run: images in, joint values out."""

    def __init__(self, net: BCNet, cfg: BCConfig, mean: np.ndarray, std: np.ndarray,
                 joint_names: list[str], cameras: list[str], metrics: dict[str, Any] | None = None) -> None:
        self.net = net.eval()
        self.cfg = cfg
        self.mean = np.asarray(mean, dtype=np.float32)
        self.std = np.asarray(std, dtype=np.float32)
        self.joint_names = list(joint_names)
        self.cameras = list(cameras)
        self.metrics = metrics or {}

    @classmethod
    def load(cls, path: str | Path, threads: int = 1) -> BCPredictor:
        torch.set_num_threads(max(1, threads))
        try:
            blob = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises OSError, RuntimeError, UnpicklingError...
            raise ValueError(f"cannot read model {path}: {e}") from e
        if not isinstance(blob, dict) or blob.get("format") != MODEL_FORMAT:
            raise ValueError(f"{path} is not a {MODEL_FORMAT} file")
        c = dict(blob["config"])
        c["channels"] = tuple(c["channels"])
        cfg = BCConfig(**c)
        net = make_net(cfg, 3 * len(blob["cameras"]), len(blob["y_mean"]))
        net.load_state_dict(blob["state_dict"])
        return cls(net, cfg, np.asarray(blob["y_mean"]), np.asarray(blob["y_std"]), blob["joint_names"],
                   blob["cameras"], blob.get("metrics"))

    def predict(self, images: dict[str, np.ndarray]) -> np.ndarray:
        x = preprocess(images, self.cameras, self.cfg.width, self.cfg.height)[None]
        return np.asarray(predict_batch(self.net, x, self.mean, self.std)[0], dtype=np.float64)
