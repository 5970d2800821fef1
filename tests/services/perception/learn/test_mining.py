"""The demonstrations' agreed answer, on the synthetic scenes (truth only checks it)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from covgs_perception.learn import data, mining
from covgs_shared import judge
from synth import SynthDataset


def _prepared(cache: str, line_images: bool) -> list[data.PreparedVideo]:
    """Three demonstrations each of hammers A and B in the synthetic scene."""
    out: list[data.PreparedVideo] = []
    for i, h in enumerate("AB"):
        ds = data.open_dataset(SynthDataset(h, 3, length=32, seed=i))
        cfg = data.PrepConfig(96, 16, 2, 2, (4, 3), line_images=line_images)
        out += data.prepare_dataset(ds, i, cfg, cache)
    return out


@pytest.fixture(scope="module")
def videos(tmp_path_factory: pytest.TempPathFactory) -> list[data.PreparedVideo]:
    return _prepared(str(tmp_path_factory.mktemp("cache")), line_images=False)


@pytest.fixture(scope="module")
def videos_with_images(tmp_path_factory: pytest.TempPathFactory) -> list[data.PreparedVideo]:
    """The same scenes prepared with their line images (what the outline reads)."""
    return _prepared(str(tmp_path_factory.mktemp("cache")), line_images=True)


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="goal_px"):
        mining.MiningConfig(goal_px=0)
    with pytest.raises(ValueError, match="outline_change"):
        mining.MiningConfig(outline_change=0)


def _head(theta_deg: float, handle: bool = True, seed: int = 0
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured background, and the same with a striped 14 x 50 px head whose face centre
    is at g and whose axis leaves g at ``theta_deg`` (image angle, y down), with a handle
    across it at its far end. -> first, last, g."""
    rng = np.random.default_rng(seed)
    first = rng.integers(60, 200, (160, 200, 3)).astype(np.uint8)
    first = cv2.GaussianBlur(first, (0, 0), 1.5)
    last = first.copy()
    g = np.array([100.0, 100.0])
    u = np.array([np.cos(np.radians(theta_deg)), np.sin(np.radians(theta_deg))])
    n = np.array([-u[1], u[0]])
    if handle:
        far = g + 44 * u
        cv2.line(last, tuple(int(x) for x in far), tuple(int(x) for x in far + 60 * n),
                 (120, 70, 30), 6)
    for k in range(0, 50, 10):  # a head of two colours, as textured as hammer B's
        a, b = g + k * u, g + (k + 10) * u
        quad = np.array([a - 7 * n, b - 7 * n, b + 7 * n, a + 7 * n])
        cv2.fillConvexPoly(last, np.rint(quad).astype(np.int32),
                           (250, 220, 40) if k % 20 else (40, 60, 200))
    return first, last, g


@pytest.mark.parametrize("theta", [-90.0, -60.0, 10.0, 35.0, 100.0, 145.0])
def test_outline_votes_peak_at_the_heads_axis(theta: float) -> None:
    first, last, g = _head(theta, seed=int(theta) % 7)
    votes = mining.outline_votes(first, last, g, radius=45.0, change=30.0, bins=90)
    assert votes is not None and votes.shape == (90,)
    assert votes.sum() == pytest.approx(1.0)
    peak = (int(np.argmax(votes)) + 0.5) * 2.0  # degrees, mod 180
    off = abs((peak - theta % 180.0 + 90.0) % 180.0 - 90.0)
    assert off <= 3.0, (theta, peak)  # the long sides, not the head's ends or the handle


def test_outline_votes_need_a_change_near_the_goal() -> None:
    first, last, g = _head(-90.0)
    assert mining.outline_votes(first, first, g, 45.0, 30.0, 90) is None  # nothing came
    assert mining.outline_votes(first, last, np.array([5.0, 5.0]), 10.0, 30.0, 90) is None
    with pytest.raises(ValueError, match="two"):
        mining.outline_votes(first, last[:, :, 0], g, 45.0, 30.0, 90)


def test_the_outline_gives_the_axis_and_the_pairs_are_the_fallback(
        videos_with_images: list[data.PreparedVideo], videos: list[data.PreparedVideo]) -> None:
    up = np.array([0.0, -1.0])  # where synth puts the head at the end, never read by mining
    cfg = mining.MiningConfig().scaled(mining.scale_for(videos[0].size))  # as training does
    outline = mining.find_goals(videos_with_images, cfg)["cam0"]
    pairs = mining.find_goals(videos_with_images,
                              dataclasses.replace(cfg, outline=False))["cam0"]
    without_images = mining.find_goals(videos, cfg)["cam0"]
    assert float(outline.direction @ up) > np.cos(np.radians(2)), outline.direction
    np.testing.assert_allclose(pairs.direction, without_images.direction)
    np.testing.assert_allclose(outline.point, pairs.point)  # the axis alone differs
    assert float(pairs.direction @ up) < float(outline.direction @ up)  # the corners: 5-7 deg


@pytest.mark.parametrize("n,k", [(0, 3), (1, 1), (40, 0), (40, 7), (40, 40), (1000, 50)])
def test_the_k_smallest_are_the_stable_sorts_first_k(n: int, k: int) -> None:
    g = np.random.default_rng(n + k)
    for values in (g.integers(0, 4, n).astype(float), g.normal(size=n)):  # with and without ties
        np.testing.assert_array_equal(mining._smallest(values, k),
                                      np.argsort(values, kind="stable")[:k])


def test_goal_is_the_nail_top_and_the_axis_points_up(videos: list[data.PreparedVideo]) -> None:
    goals = mining.find_goals(videos)
    assert set(goals) == {"cam0"}
    g = goals["cam0"]
    nail_top = np.array([320 * 0.55, 240 * 0.62])  # where synth puts it, never read by mining
    assert np.linalg.norm(g.point - nail_top) < 4.0, g.point
    assert g.direction[1] < -np.cos(np.radians(6)), g.direction  # up the head, within 6 deg
    assert set(g.votes) == {"A", "B"} and min(g.votes.values()) >= 1


def test_frame_labels_are_mostly_right(videos: list[data.PreparedVideo]) -> None:
    goals = mining.find_goals(videos)
    ds = {i: SynthDataset(h, 3, length=32, seed=i) for i, h in enumerate("AB")}
    hits: dict[str, list[bool]] = {"tool": [], "target": []}
    labelled = 0
    frames = 0
    for v in videos:
        truths = [f.truth for f in ds[v.dataset].frames(v.episode)]
        K = ds[v.dataset].cameras[0].K
        for t in range(int(0.8 * v.n_frames)):
            lab = mining.frame_labels(v, t, goals[v.camera], 12.0)
            tr = truths[int(v.frame[t])]
            frames += 1
            labelled += bool(len(lab.tool) and len(lab.target))
            hits["tool"] += [judge.point_ok(v.xy[t, i], tr, "cam0", K, "hammer.face_center")
                             for i in lab.tool]
            hits["target"] += [judge.point_ok(v.xy[t, i], tr, "cam0", K, "nail.top")
                               for i in lab.target]
            assert lab.tool_lines.shape[1:] == (2,) and lab.target_lines.shape[1:] == (2,)
            assert (lab.tool_lines[:, 0] < lab.tool_lines[:, 1]).all()
    assert labelled >= 0.3 * frames, (labelled, frames)
    for side, h in hits.items():
        assert len(h) and np.mean(h) >= 0.7, (side, np.mean(h) if h else None)


def test_tool_labels_can_be_kept_to_moving_features(videos: list[data.PreparedVideo]) -> None:
    goals = mining.find_goals(videos)
    fast_only = mining.MiningConfig(tool_min_speed=20.0)  # the synthetic hammer moves fast
    kept = dropped = 0
    for v in videos:
        for t in range(int(0.8 * v.n_frames)):
            every = mining.frame_labels(v, t, goals[v.camera], 12.0)
            fast = mining.frame_labels(v, t, goals[v.camera], 12.0, fast_only)
            n = int(v.count[t])
            d = np.linalg.norm(v.xy_next[t, :n] - v.xy[t, :n], axis=1)
            speed = np.where(v.ok_next[t, :n], d, 0.0) * (0.1 / v.dt_next) \
                / mining.scale_for(v.size)
            # exactly the slow tool features go; the target side is not touched
            np.testing.assert_array_equal(fast.tool, every.tool[speed[every.tool] >= 20.0])
            assert (speed[fast.tool_lines] >= 20.0).all()
            np.testing.assert_array_equal(fast.target, every.target)
            np.testing.assert_array_equal(fast.target_lines, every.target_lines)
            kept += len(fast.tool)
            dropped += len(every.tool) - len(fast.tool)
    assert kept > 0 and dropped > 0, (kept, dropped)
    with pytest.raises(ValueError, match="tool_min_speed"):
        mining.MiningConfig(tool_min_speed=-1.0)


def test_target_lines_run_along_the_axis(videos: list[data.PreparedVideo]) -> None:
    goals = mining.find_goals(videos)
    near_only = mining.MiningConfig(target_parallel=False)
    fewer = 0
    for v in videos:
        u = goals[v.camera].direction
        for t in range(int(0.8 * v.n_frames)):
            lab = mining.frame_labels(v, t, goals[v.camera], 12.0)
            loose = mining.frame_labels(v, t, goals[v.camera], 12.0, near_only)
            assert {tuple(r) for r in lab.target_lines} <= {tuple(r) for r in loose.target_lines}
            fewer += len(loose.target_lines) - len(lab.target_lines)
            if len(lab.target_lines):
                d = v.xy[t, lab.target_lines[:, 1]] - v.xy[t, lab.target_lines[:, 0]]
                cos = np.abs(d @ u) / np.linalg.norm(d, axis=1)
                assert (cos >= np.cos(np.radians(mining.MiningConfig().parallel_deg)) - 1e-9).all()
    assert fewer > 0  # near the axis but across it: what the check removes


def test_tool_labels_spread_to_features_moving_with_them(
        videos: list[data.PreparedVideo]) -> None:
    goals = mining.find_goals(videos)
    spread = mining.MiningConfig(tool_spread_px=3.0, tool_spread_motion_px=1.0)  # 320 x 240
    ds = {i: SynthDataset(h, 3, length=32, seed=i) for i, h in enumerate("AB")}
    grown = 0
    hits: dict[str, list[bool]] = {"base": [], "spread": []}
    for v in videos:
        truths = [f.truth for f in ds[v.dataset].frames(v.episode)]
        K = ds[v.dataset].cameras[0].K
        for t in range(int(0.8 * v.n_frames)):
            base = mining.frame_labels(v, t, goals[v.camera], 12.0)
            more = mining.frame_labels(v, t, goals[v.camera], 12.0, spread)
            assert set(base.tool.tolist()) <= set(more.tool.tolist())
            np.testing.assert_array_equal(more.target, base.target)  # only the tool's side
            new = np.setdiff1d(more.tool, base.tool)
            grown += len(new)
            xy, nxt = v.xy[t], v.xy_next[t]
            for i in new:  # each one near a labelled feature and moving with it
                near = np.linalg.norm(xy[base.tool] - xy[i], axis=1) <= 3.0
                along = np.linalg.norm((nxt[base.tool] - xy[base.tool]) - (nxt[i] - xy[i]),
                                       axis=1) <= 1.0
                assert v.ok_next[t, i] and (near & along).any()
            for key, lab in (("base", base), ("spread", more)):
                hits[key] += [judge.point_ok(xy[i], truths[int(v.frame[t])], "cam0", K,
                                                "hammer.face_center") for i in lab.tool]
    assert grown > 0
    rate = {k: float(np.mean(h)) for k, h in hits.items()}
    assert rate["spread"] >= rate["base"] - 0.1, rate  # as right, nearly, with more of them
    with pytest.raises(ValueError, match="tool_spread_px"):
        mining.MiningConfig(tool_spread_px=-1.0)


def test_tool_ignore_holds_the_unlabelled_features_near_a_tool_label_moving_with_it(
        videos: list[data.PreparedVideo]) -> None:
    goals = mining.find_goals(videos)
    cfg = mining.MiningConfig(tool_ignore_px=6.0, tool_spread_motion_px=1.0)  # 320 x 240
    seen = 0
    for v in videos:
        for t in range(int(0.8 * v.n_frames)):
            base = mining.frame_labels(v, t, goals[v.camera], 12.0)
            lab = mining.frame_labels(v, t, goals[v.camera], 12.0, cfg)
            np.testing.assert_array_equal(lab.tool, base.tool)  # the labels stay as they were
            assert len(base.tool_ignore) == 0  # off by default
            if not len(lab.tool):
                assert len(lab.tool_ignore) == 0
                continue
            assert not np.isin(lab.tool_ignore, lab.tool).any()
            xy, nxt = v.xy[t], v.xy_next[t]
            n = int(v.count[t])
            near = np.linalg.norm(xy[:n, None] - xy[lab.tool][None], axis=-1) <= 6.0
            along = np.linalg.norm((nxt[:n, None] - xy[:n, None])
                                   - (nxt[lab.tool] - xy[lab.tool])[None], axis=-1) <= 1.0
            want = np.where((near & along & v.ok_next[t, :n, None]).any(1))[0]
            np.testing.assert_array_equal(lab.tool_ignore, np.setdiff1d(want, lab.tool))
            seen += len(lab.tool_ignore)
    assert seen > 0
    with pytest.raises(ValueError, match="tool_ignore_px"):
        mining.MiningConfig(tool_ignore_px=-1.0)


def test_tool_line_nodes_hold_the_line_ends_and_more_frames(
        videos: list[data.PreparedVideo]) -> None:
    goals = mining.find_goals(videos)
    ds = {i: SynthDataset(h, 3, length=32, seed=i) for i, h in enumerate("AB")}
    with_lines = with_nodes = 0
    on_head: list[bool] = []
    for v in videos:
        truths = [f.truth for f in ds[v.dataset].frames(v.episode)]
        K = ds[v.dataset].cameras[0].K
        for t in range(int(0.8 * v.n_frames)):
            lab = mining.frame_labels(v, t, goals[v.camera], 12.0)
            assert set(np.unique(lab.tool_lines).tolist()) <= set(lab.tool_line_nodes.tolist())
            with_lines += bool(len(lab.tool_lines))
            with_nodes += bool(len(lab.tool_line_nodes))
            on_head += judge.in_tube(v.xy[t, lab.tool_line_nodes], truths[int(v.frame[t])],
                                     "cam0", K, "hammer.head_axis").tolist()
    assert with_nodes > with_lines, (with_nodes, with_lines)  # a lone end counts too
    assert len(on_head) and np.mean(on_head) >= 0.8, np.mean(on_head) if on_head else None
