"""A small synthetic stand-in for the simulator's datasets (no pybullet): cv2-drawn hammers
moving towards a nail over textured clutter, with :class:`Truth` for evaluation.

It has the interface of ``covgs_shared.dataset.Dataset`` that the learning library uses
(``fps``, ``cameras``, ``episodes``, ``frames(i)``) plus ``content_hash``.

Scene (pixels, one or two cameras that see the same 2-D scene, the second mirrored in u):
    nail: a vertical shaft with a striped head; ``nail.top`` the head's top centre, ``nail.axis``
    from the top down the shaft.
    hammer: a rectangular head of length ``head`` and width 16 with a handle perpendicular to
    it from its middle; ``hammer.face_center`` the centre of the striking face (one end of the
    head), ``hammer.head_axis`` from the face centre along the head.
    Goal (human demos): face centre on the nail top, head axis along the nail axis (pointing
    up), reached with a smooth-step and held for the last 8 frames.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from covgs_shared.messages import CameraInfo, Truth

F = 300.0  # focal length in pixels; depth 1 m so that radius_px = F * radius_m
HAMMERS: dict[str, dict[str, Any]] = {
    # shape (head length, handle length), texture (head colours, stripe period)
    "A": {"head": 46, "handle": 70, "colors": ((200, 40, 40), (250, 250, 250)), "period": 8},
    "B": {"head": 40, "handle": 60, "colors": ((40, 60, 200), (250, 220, 40)), "period": 6},
    "C": {"head": 50, "handle": 80, "colors": ((40, 160, 60), (20, 20, 20)), "period": 10},
    "D": {"head": 46, "handle": 76, "colors": ((40, 60, 200), (250, 220, 40)), "period": 6},
}
RADII = {"hammer.face_center": 8 / F, "hammer.head_axis": 8 / F, "nail.top": 6 / F,
         "nail.axis": 4 / F}


@dataclass
class EpisodeInfo:
    index: int
    length: int
    hammer: str
    kind: str
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class Frame:
    index: int
    timestamp: float
    images: dict[str, np.ndarray]
    truth: Truth
    joints: np.ndarray | None = None


def _background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    img = np.full((h, w, 3), 120, np.uint8)
    for _ in range(40):
        c = tuple(int(x) for x in rng.integers(30, 230, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(8, 50)), y + int(rng.integers(8, 50))),
                          c, -1)
        else:
            cv2.circle(img, (x, y), int(rng.integers(4, 20)), c, -1)
    noise = rng.normal(0, 6, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def _rot(theta: float) -> np.ndarray:
    return np.array([np.cos(theta), np.sin(theta)])


class SynthDataset:
    """``n`` episodes of one hammer; ``kind`` ``human`` (demos to the goal) or ``robot``
    (random smooth motion near the nail, the evaluation videos)."""

    def __init__(self, hammer: str = "A", episodes: int = 3, kind: str = "human",
                 length: int = 40, size: tuple[int, int] = (320, 240), cameras: int = 1,
                 seed: int = 0) -> None:
        self.hammer, self.kind, self.seed = hammer, kind, seed
        self.width, self.height = size
        self.fps = 30.0
        K = np.array([[F, 0, size[0] / 2], [0, F, size[1] / 2], [0, 0, 1.0]])
        self.cameras = [CameraInfo(name=f"cam{i}", width=size[0], height=size[1], K=K,
                                   T_world_cam=np.eye(4)) for i in range(cameras)]
        self.episodes = [EpisodeInfo(i, length, hammer, kind) for i in range(episodes)]
        self.content_hash = hashlib.sha1(
            f"synth/{hammer}/{episodes}/{kind}/{length}/{size}/{cameras}/{seed}".encode()
        ).hexdigest()[:16]
        self.root = f"synth:{self.content_hash}"
        # one scene (clutter, nail) per dataset seed: the demos of a hammer share a workspace
        rng = np.random.default_rng(seed)
        self._bg = _background(rng, self.width, self.height)
        self.nail_top = np.array([self.width * 0.55, self.height * 0.62])

    def _poses(self, ep: int) -> np.ndarray:
        """(length, 3) of face centre (u, v) and head direction angle."""
        rng = np.random.default_rng(self.seed * 1000 + ep + 1)
        n = self.episodes[ep].length
        goal = np.array([*self.nail_top, -np.pi / 2])  # head axis pointing up from the nail
        if self.kind == "human":
            start = np.array([rng.uniform(40, self.width - 40), rng.uniform(30, self.height * 0.4),
                              -np.pi / 2 + rng.uniform(-1.2, 1.2)])
            s = np.clip(np.arange(n) / max(n - 9, 1), 0, 1)
            s = s * s * (3 - 2 * s)
            return start[None] + s[:, None] * (goal - start)[None]
        t = np.arange(n) / self.fps
        ph = rng.uniform(0, 2 * np.pi, 3)
        return np.stack([
            goal[0] + 60 * np.sin(1.3 * t + ph[0]),
            goal[1] - 70 - 40 * np.sin(0.9 * t + ph[1]),
            goal[2] + 0.7 * np.sin(1.1 * t + ph[2]),
        ], axis=-1)

    def _render(self, pose: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        spec = HAMMERS[self.hammer]
        img = self._bg.copy()
        top = self.nail_top
        # nail: shaft then a striped head whose top edge is the nail top
        cv2.rectangle(img, (int(top[0]) - 2, int(top[1]) + 4), (int(top[0]) + 2, int(top[1]) + 50),
                      (170, 170, 170), -1)
        cv2.rectangle(img, (int(top[0]) - 7, int(top[1])), (int(top[0]) + 7, int(top[1]) + 5),
                      (60, 60, 60), -1)
        cv2.rectangle(img, (int(top[0]) - 3, int(top[1])), (int(top[0]) + 3, int(top[1]) + 5),
                      (240, 240, 240), -1)
        p, th = pose[:2], float(pose[2])
        u, n_ = _rot(th), _rot(th + np.pi / 2)
        L, Wd = spec["head"], 16
        mid = p + u * L / 2
        # handle first so the head is drawn over it
        hend = mid + n_ * spec["handle"]
        cv2.line(img, tuple(int(x) for x in mid), tuple(int(x) for x in hend), (110, 70, 30), 8)
        c0, c1 = spec["colors"]
        per = spec["period"]
        for k in range(0, L, per):
            a, b = p + u * k, p + u * min(k + per, L)
            quad = np.array([a - n_ * Wd / 2, b - n_ * Wd / 2, b + n_ * Wd / 2, a + n_ * Wd / 2])
            cv2.fillConvexPoly(img, np.rint(quad).astype(np.int32),
                               c0 if (k // per) % 2 == 0 else c1)
        px = {
            "hammer.face_center": p, "hammer.head_axis.from": p, "hammer.head_axis.to": p + u * L,
            "nail.top": top, "nail.axis.from": top, "nail.axis.to": top + np.array([0, 50.0]),
        }
        return img, px

    def frames(self, episode_index: int) -> Iterator[Frame]:
        poses = self._poses(episode_index)
        for t, pose in enumerate(poses):
            img, px = self._render(pose)
            images, points_px = {}, {}
            for ci, cam in enumerate(self.cameras):
                if ci == 0:
                    images[cam.name] = img
                    points_px[cam.name] = {k: np.array([*v, 1.0]) for k, v in px.items()}
                else:  # a mirrored second view
                    images[cam.name] = np.ascontiguousarray(img[:, ::-1])
                    points_px[cam.name] = {k: np.array([self.width - 1 - v[0], v[1], 1.0])
                                           for k, v in px.items()}
            truth = Truth(points_world={k: np.array([*v, 1.0]) for k, v in px.items()},
                          points_px=points_px, radii=dict(RADII), hammer=self.hammer,
                          frame_id=t)
            yield Frame(t, t / self.fps, images, truth, None)


def write_folder(ds: SynthDataset, root: Path) -> Path:
    """The synthetic episodes as a dataset folder of the real format (for code that takes
    folders, such as the processes of an ensemble's training)."""
    from covgs_shared.dataset import DatasetWriter

    with DatasetWriter(root, fps=int(ds.fps), cameras=ds.cameras,
                       info={"task": "hammering"}) as w:
        for ep in ds.episodes:
            for fr in ds.frames(ep.index):
                w.add_frame(fr.images, fr.truth)
            w.end_episode({"hammer": ds.hammer, "kind": ds.kind})
    return root
