"""Recording demonstrations: the CLI writes a dataset that reads back, human demos end still
at the goal, robot evaluation videos carry joint values."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from covgs_shared.dataset import Dataset
from covgs_sim.demos import main

pytestmark = pytest.mark.slow


def _goal_errors(t: object) -> tuple[float, float]:
    w = t.points_world  # type: ignore[attr-defined]
    d = float(np.linalg.norm(w["hammer.face_center"] - w["nail.top"]))
    a = w["hammer.head_axis.to"] - w["hammer.head_axis.from"]
    b = w["nail.axis.to"] - w["nail.axis.from"]
    ang = math.degrees(math.acos(min(1.0, abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b))))
    return d, ang


def test_record_human_and_robot_demos(tmp_path: Path) -> None:
    out = tmp_path / "human"
    rc = main(["record", "--hammer", "D", "--episodes", "2", "--out", str(out), "--width", "160",
               "--height", "120", "--min-frames", "30", "--max-frames", "40", "--workers", "0",
               "--seed", "3"])
    assert rc == 0
    ds = Dataset(out)
    assert [e.kind for e in ds.episodes] == ["human", "human"] and ds.episodes[0].hammer == "D"
    assert ds.episodes[0].meta["split"] == "test"
    for ep in ds.episodes:
        assert 30 <= ep.length <= 40
        frames = list(ds.frames(ep.index))
        assert len(frames) == ep.length
        assert all(f.joints is None for f in frames)
        first, last = frames[0].truth, frames[-1].truth
        d0, _ = _goal_errors(first)
        d1, ang1 = _goal_errors(last)
        assert d0 > 0.1 and d1 < 1e-6 and ang1 < 1e-4  # from away to exactly the goal
        # holding still for the last frames
        for f in frames[-5:]:
            np.testing.assert_array_equal(f.truth.T_world_tool, last.T_world_tool)
        # keypoints in view of both cameras at the start
        for cam in ("left", "right"):
            u, v, z = first.points_px[cam]["hammer.face_center"]
            assert 0 < u < 160 and 0 < v < 120 and z > 0
            assert frames[0].images[cam].shape == (120, 160, 3)
        # frames of one episode differ (the hammer moves), the end ones do not
        assert np.abs(frames[0].images["left"].astype(int) - frames[-1].images["left"]).max() > 50
        assert all(not f.self_masks for f in frames)  # no robot in a human demonstration

    out = tmp_path / "robot"
    rc = main(["record", "--robot", "--random-motion", "--hammer", "A", "--episodes", "1",
               "--out", str(out), "--width", "160", "--height", "120", "--min-frames", "40",
               "--max-frames", "40", "--workers", "0"])
    assert rc == 0
    ds = Dataset(out)
    (ep,) = ds.episodes
    assert ep.kind == "robot" and ep.meta["motion"] == "random"
    frames = list(ds.frames(0))
    qs = np.stack([f.joints for f in frames])  # type: ignore[misc]
    assert qs.shape == (40, 7) and np.ptp(qs, axis=0).max() > 0.05
    # the robot's videos keep its own pixels: part of each view, and they move with the arm
    for f in frames:
        assert set(f.self_masks) == {"left", "right"}
        assert all(0.005 < m.mean() < 0.5 and m.shape == (120, 160) for m in f.self_masks.values())
    assert (frames[0].self_masks["left"] != frames[-1].self_masks["left"]).any()
    assert main(["record", "--random-motion", "--out", str(tmp_path / "x")]) == 1  # needs --robot


def test_vary_demonstrator_records_each_episodes_look(tmp_path: Path) -> None:
    args = ["record", "--hammer", "A", "--episodes", "2", "--width", "80", "--height", "60",
            "--min-frames", "30", "--max-frames", "30", "--workers", "0", "--seed", "4"]
    assert main([*args, "--out", str(tmp_path / "plain"), "--no-vary-demonstrator"]) == 0
    assert main([*args, "--out", str(tmp_path / "varied")]) == 0  # the default
    plain, varied = Dataset(tmp_path / "plain"), Dataset(tmp_path / "varied")
    assert "look" not in plain.episodes[0].meta
    looks = [ep.meta["look"] for ep in varied.episodes]
    assert looks[0] != looks[1] and set(looks[0]) == {"hand.fist", "hand.thumb", "hand.forearm"}
    # the same motion, only the hand's colours differ
    for a, b in zip(plain.frames(0), varied.frames(0), strict=True):
        np.testing.assert_array_equal(a.truth.T_world_tool, b.truth.T_world_tool)
