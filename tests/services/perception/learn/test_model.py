"""The inference model's image history: the motion node input and the followed choice."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from covgs_perception.learn.model import (
    ModelConfig,
    TaskModel,
    build_functions,
    ensemble,
    feature_tensors,
    load_model,
)
from covgs_shared import geometry
from covgs_shared.task import load_task
from synth import SynthDataset


def _model(use_motion: bool, stick: float = 2.0, seed: int = 0) -> TaskModel:
    task = load_task("hammering")
    cfg = ModelConfig(run_keypoints=60, use_motion=use_motion, stick=stick, vote=0.0)
    torch.manual_seed(seed)
    return TaskModel(task, cfg, build_functions(task, cfg))


def test_motion_comes_from_the_cameras_previous_image_and_its_stamp() -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    moved = np.roll(img, 4, axis=1)
    m = _model(True)
    first = m.features(img, "cam0", 1.0)
    assert first.motion is not None and not first.motion.any()  # nothing to compare with yet
    assert not m.features(img, "cam1", 1.0).motion_or_zero().any()  # cameras apart
    fast = m.features(moved, "cam0", 1.1).motion_or_zero()
    assert np.median(fast) > 0.5
    back = m.features(img, "cam0", 1.2).motion_or_zero()  # moved back: the same speed...
    np.testing.assert_allclose(np.median(back), np.median(fast), rtol=0.2)
    slow = m.features(moved, "cam0", 1.6).motion_or_zero()  # ...over four times the time
    assert np.median(slow) < np.median(fast) - 0.3
    assert not m.features(img, "cam0", 1.0).motion_or_zero().any()  # stamp went back
    m.reset_motion()
    assert not m.features(moved, "cam0", 1.1).motion_or_zero().any()
    blocks = m.select({"cam0": img}, stamp=1.2)
    assert len(blocks) == len(m.task.constraints)


def test_a_model_without_motion_or_stick_keeps_no_history() -> None:
    img = next(iter(SynthDataset("A", 1).frames(0))).images["cam0"]
    m = _model(False, stick=0.0)
    m.features(img, "cam0", 1.0)
    later = m.features(np.roll(img, 4, axis=1), "cam0", 1.1)
    assert later.motion is None and later.xy_before is None
    with_stick = _model(False)
    with_stick.features(img, "cam0", 1.0)
    later = with_stick.features(np.roll(img, 4, axis=1), "cam0", 1.1)
    assert later.motion is None and later.xy_before is not None


def _pixels(m: TaskModel, img: np.ndarray, stamp: float) -> list[np.ndarray]:
    return [b.pixels for b in m.select({"cam0": img}, stamp=stamp)]


def _flip_selectors(m: TaskModel) -> None:
    """Other scores for the same images: the selectors' last layer negated."""
    with torch.no_grad():
        for fn in m._fns:
            last = fn.selector.mlp[-1]
            last.weight.neg_()
            last.bias.neg_()


def test_a_strong_stick_keeps_the_previous_choice_as_the_scene_moves() -> None:
    frames = iter(SynthDataset("A", 1).frames(0))
    img = np.ascontiguousarray(next(frames).images["cam0"])
    moved = np.ascontiguousarray(np.roll(img, 3, axis=1))
    fresh = _model(False, stick=0.0)
    _pixels(fresh, img, 1.0)
    _flip_selectors(fresh)
    afresh = _pixels(fresh, moved, 1.1)

    sticky = _model(False, stick=1e3)
    first = _pixels(sticky, img, 1.0)
    _flip_selectors(sticky)
    kept = _pixels(sticky, moved, 1.1)
    # the flipped scores choose otherwise in at least one constraint; the stick overrides that
    # and follows the first choice 3 px to the right
    assert any(not np.allclose(a, f + [3.0, 0.0], atol=3.0) for a, f in zip(afresh, first, strict=True))
    for k, f in zip(kept, first, strict=True):
        np.testing.assert_allclose(k, f + [3.0, 0.0], atol=3.0)
    # a new video: nothing to follow, the flipped scores decide
    sticky.reset_motion()
    for a, b in zip(_pixels(sticky, moved, 1.1), afresh, strict=True):
        np.testing.assert_allclose(a, b)


def test_the_vote_sends_the_choice_made_most_often_lately_followed_as_the_scene_moves() -> None:
    frames = iter(SynthDataset("A", 1).frames(0))
    img = np.ascontiguousarray(next(frames).images["cam0"])
    m = _model(False, stick=0.0)
    m.set_run_time(vote=0.8, target_vote=0.0)  # the whole instance one vote
    assert m.keeps_history
    first = None
    for i in range(5):  # the same choice five frames running
        first = _pixels(m, img, 1.0 + 0.1 * i)
    assert first is not None
    _flip_selectors(m)
    moved = np.ascontiguousarray(np.roll(img, 3, axis=1))
    # the scene moves 3 px and stays there; the flipped scores choose otherwise
    flipped = [_pixels(m, moved, 1.5 + 0.1 * i) for i in range(5)]
    fresh = _model(False, stick=0.0)
    _flip_selectors(fresh)
    afresh = _pixels(fresh, moved, 1.5)
    changed = [not np.allclose(a, f + [3.0, 0.0], atol=3.0) for a, f in zip(afresh, first, strict=True)]
    assert any(changed)
    for ci, f in enumerate(first):
        # the first choice is held, followed 3 px to the right...
        np.testing.assert_allclose(flipped[0][ci], f + [3.0, 0.0], atol=3.0)
        if changed[ci]:  # ...until the new one has been picked for long enough
            np.testing.assert_allclose(flipped[-1][ci], afresh[ci], atol=1e-4)


def test_the_target_vote_votes_each_part_on_its_own_and_holds_the_target_still() -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    m = _model(False, stick=0.0)
    m.set_run_time(vote=0.8, target_vote=0.9)
    for i in range(3):
        got = _pixels(m, np.ascontiguousarray(np.roll(img, i, axis=1)), 1.0 + 0.1 * i)
    for ci, fn in enumerate(m._fns):
        tool_nodes, target_nodes = (list(g) for g in fn.struct.groups)
        tool, target = m._votes[("cam0", ci, 0)], m._votes[("cam0", ci, 1)]
        assert (tool.decay, tool.follow) == (0.8, True)
        assert (target.decay, target.follow) == (0.9, False)
        assert ("cam0", ci) not in m._votes
        # what the block carries is each part's current choice (a tool line's turned, with
        # the default vote_turn)
        assert tool.turn == (m.cfg.vote_turn if len(tool_nodes) == 2 else 0.0)
        sent = tool._turned if tool.turn else tool._current.xy
        np.testing.assert_array_equal(got[ci][tool_nodes], sent)
        if len(target_nodes) == 2:  # a target line: turned to its edges (target_snap)
            chosen, turned = m._target_snaps[("cam0", ci)]
            np.testing.assert_array_equal(chosen, target._current.xy)
            assert {tuple(p) for p in got[ci][target_nodes]} == {tuple(p) for p in turned}
        else:
            np.testing.assert_array_equal(got[ci][target_nodes], target._current.xy)
    with pytest.raises(ValueError, match="target_vote must be < 1"):
        m.set_run_time(target_vote=1)


def _parts(pixels: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(tool part, target part) of each block's pixels: PP (2, 2), LL (4, 2)."""
    return [(p[: len(p) // 2], p[len(p) // 2:]) for p in pixels]


def test_the_tools_choice_holds_only_once_it_has_moved() -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    moved = np.ascontiguousarray(np.roll(img, 4, axis=1))
    at_once = _model(False, stick=1e3)
    at_once.cfg.stick_moved = 0.0
    waits = _model(False, stick=1e3)
    first = _pixels(waits, img, 1.0)
    assert all(np.allclose(a, b) for a, b in zip(first, _pixels(at_once, img, 1.0), strict=True))
    for m in (at_once, waits):  # other scores: the selectors' and node scorers' flipped
        _flip_selectors(m)
        with torch.no_grad():
            for fn in m._fns:
                fn.node_head[-1].weight.neg_()
                fn.node_head[-1].bias.neg_()
    # a still frame: the target part holds either way, the tool part only without the wait
    still_held, still = _pixels(at_once, img, 1.1), _pixels(waits, img, 1.1)
    for a, b in zip(still_held, first, strict=True):
        np.testing.assert_allclose(a, b)
    for (_, target), (_, target0) in zip(_parts(still), _parts(first), strict=True):
        np.testing.assert_allclose(target, target0)
    assert any(not np.allclose(t, t0) for (t, _), (t0, _) in zip(_parts(still), _parts(first),
                                                                  strict=True))
    # the new tool part, once it has moved 4 px (more than stick_moved), holds
    for a, b in zip(_pixels(waits, moved, 1.2), still, strict=True):
        np.testing.assert_allclose(a, b + [4.0, 0.0], atol=3.0)


def test_a_choice_that_cannot_be_followed_is_made_afresh() -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    other = np.ascontiguousarray(np.flipud(img))  # no feature of the first choice is near
    sticky, fresh = _model(False, stick=1e3), _model(False, stick=0.0)
    _pixels(sticky, img, 1.0)
    for a, b in zip(_pixels(sticky, other, 1.1), _pixels(fresh, other, 1.1), strict=True):
        np.testing.assert_allclose(a, b)
    # a gap longer than MOTION_MAX_GAP forgets the choice as well
    _pixels(sticky, img, 5.0)
    for a, b in zip(_pixels(sticky, img, 9.0), _pixels(fresh, img, 9.0), strict=True):
        np.testing.assert_allclose(a, b)


def test_an_ensemble_averages_its_members_and_survives_a_round_trip(tmp_path: Path) -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    a, b = _model(False, stick=0.0, seed=1), _model(False, stick=0.0, seed=2)
    both = ensemble([a, b])
    assert ensemble([a]) is a
    feats = a.features(img)
    tensors = feature_tensors(feats)
    for fa, fb, fe in zip(a._fns, b._fns, both._fns, strict=True):
        _, sa = fa.node_inputs(*tensors)
        _, sb = fb.node_inputs(*tensors)
        _, se = fe.node_inputs(*tensors)
        torch.testing.assert_close(se, (sa + sb) / 2)
    # two copies of one model select what it selects
    twice = ensemble([a, _model(False, stick=0.0, seed=1)])
    for x, y in zip(twice.select({"cam0": img}), a.select({"cam0": img}), strict=True):
        np.testing.assert_allclose(x.pixels, y.pixels)
        np.testing.assert_allclose(x.error, y.error, rtol=1e-5)
    path = both.save(tmp_path / "ens.pt")
    back = load_model(path)
    for x, y in zip(back.select({"cam0": img}), both.select({"cam0": img}), strict=True):
        np.testing.assert_allclose(x.pixels, y.pixels)
    # each parameter is stored once, under its member
    state = both.functions.state_dict()
    assert len(state) == len(a.functions.state_dict()) + len(b.functions.state_dict())
    assert all(".members." in k for k in state)
    # a file of the earlier layout, which stored member 0's encoder and the line heads again
    # beside the members, still loads
    old = dict(state)
    for i, fn in enumerate(both._fns):
        for k, v in fn.encoder.state_dict().items():
            old[f"{i}.encoder.{k}"] = v
        if fn.line_head is not None:
            for k, v in fn.line_head.state_dict().items():
                old[f"{i}.line_head.{k}"] = v
    assert len(old) > len(state)
    fresh = build_functions(both.task, both.cfg, members=2)
    fresh.load_state_dict(old)  # strict: nothing missing, nothing left over
    for x, y in zip(TaskModel(both.task, both.cfg, fresh).select({"cam0": img}),
                    both.select({"cam0": img}), strict=True):
        np.testing.assert_allclose(x.pixels, y.pixels)
    with pytest.raises(ValueError, match="architecture"):
        ensemble([a, _model(True, stick=0.0)])


def test_a_model_with_a_context_patch_extracts_it_and_keeps_it_over_a_round_trip(
        tmp_path: Path) -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    task = load_task("hammering")
    cfg = ModelConfig(run_keypoints=60, context=3)
    torch.manual_seed(0)
    m = TaskModel(task, cfg, build_functions(task, cfg))
    assert m.features(img).patches.shape[-1] == 6
    back = load_model(m.save(tmp_path / "ctx.pt"))
    assert back.cfg.context == 3
    for x, y in zip(back.select({"cam0": img}), m.select({"cam0": img}), strict=True):
        np.testing.assert_allclose(x.pixels, y.pixels)
        np.testing.assert_allclose(x.scores, y.scores, rtol=1e-5)


def test_cameras_selected_in_parallel_match_one_by_one() -> None:
    frames = list(zip(range(3), SynthDataset("A", 1, cameras=2).frames(0), strict=False))
    together, apart = _model(True), _model(True)
    for i, fr in frames:
        both = together.select(fr.images, stamp=i * 0.1)
        one = [b for cam in sorted(fr.images)
               for b in apart.select({cam: fr.images[cam]}, stamp=i * 0.1)]
        assert [b.camera for b in both] == ["cam0", "cam0", "cam1", "cam1"]
        for x, y in zip(both, one, strict=True):
            np.testing.assert_allclose(x.pixels, y.pixels)
            np.testing.assert_allclose(x.scores, y.scores, rtol=1e-5)


def test_run_time_settings_change_the_pruning_and_name_a_bad_field() -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    m = _model(False, stick=0.0)
    m.set_run_time(run_instances="5", run_lines=4, stick="1.5")
    assert (m.sizes.instances, m.sizes.lines, m.cfg.stick) == (5, 4, 1.5)
    assert m.keeps_history
    feats = m.features(img, "cam0", 1.0)
    p, b, c, mo = feature_tensors(feats)
    with torch.no_grad():
        for fn in m._fns:
            h0, ns = fn.node_inputs(p, b, c, mo)
            assert len(fn.candidates(h0, c, ns, feats.xy, m.sizes).inst) <= 5
    m.set_run_time(run_instances="none")
    assert m.sizes.instances is None
    with pytest.raises(ValueError, match="'hidden' is not a run-time setting"):
        m.set_run_time(hidden=8)
    with pytest.raises(ValueError, match="run_nodes must be >= 1"):
        m.set_run_time(run_nodes=0)
    with pytest.raises(ValueError, match="stick must be a number"):
        m.set_run_time(stick="lots")
    with pytest.raises(ValueError, match="vote must be < 1"):
        m.set_run_time(vote=1)
    with pytest.raises(ValueError, match="vote_radius must be > 0"):
        m.set_run_time(vote_radius=0)
    with pytest.raises(ValueError, match="vote_smooth must be < 1"):
        m.set_run_time(vote_smooth="1")
    m.set_run_time(vote_smooth="0.8")
    assert m.cfg.vote_smooth == 0.8
    with pytest.raises(ValueError, match="vote_turn must be < 1"):
        m.set_run_time(vote_turn="1")
    assert m.sizes.nodes == ModelConfig().run_nodes  # a refused change changes nothing


def test_the_target_hold_keeps_the_targets_choice_while_the_tool_is_near_it() -> None:
    from types import SimpleNamespace

    xy = np.array([[0.0, 0.0]])
    feats = SimpleNamespace(size=(640, 480), xy=xy, xy_before=xy)  # a 640 x 480 view, still
    groups = ((0,), (1,))  # point-to-point: the tool's node, the target's node
    nail, elsewhere = np.array([300.0, 200.0]), np.array([300.0, 260.0])
    far, near = np.array([100.0, 100.0]), np.array([310.0, 190.0])  # 14 px from the nail

    def targets(hold: float, tool: np.ndarray, arm: float = 0.0,
                before: np.ndarray = far) -> list[np.ndarray]:
        """100 frames of the nail picked with the tool at ``before``, then 30 of a pick
        elsewhere with the tool at ``tool``: the target's part sent in those 30."""
        m = _model(False, stick=0.0)
        m.set_run_time(vote=0.8, target_vote=0.95, target_hold=hold, target_hold_arm=arm)
        for _ in range(100):
            m._voted(feats, "cam0", 0, np.stack([before, nail]), groups)
        return [m._voted(feats, "cam0", 0, np.stack([tool, elsewhere]), groups)[1]
                for _ in range(30)]

    # the tool comes to the nail and covers it: the target's picks go elsewhere for 30 frames
    assert all(np.array_equal(t, nail) for t in targets(40.0, near))
    # without the hold the covered nail gives way after 14 frames
    assert np.array_equal(targets(0.0, near)[-1], elsewhere)
    # a tool that stays far does not hold the target: a lasting new pick takes over
    assert np.array_equal(targets(40.0, far)[-1], elsewhere)
    # armed: a tool that came from over 2 x 40 px away holds it...
    assert all(np.array_equal(t, nail) for t in targets(40.0, near, arm=2.0))
    # ...one that was never that far (a tool choice on the nail from the start) does not
    assert np.array_equal(targets(40.0, near, arm=2.0, before=near)[-1], elsewhere)
    # unarmed, it does
    assert all(np.array_equal(t, nail) for t in targets(40.0, near, before=near))


def test_the_tool_lines_direction_is_smoothed_over_time_and_nothing_else() -> None:
    """``vote_turn``: the line-to-line tool part's filter turns its line (a line picked along
    the axis or as either diagonal, at random), the other parts' do not."""
    from types import SimpleNamespace

    rng = np.random.default_rng(3)
    mid, half = np.array([200.0, 200.0]), 30.0
    nail = np.array([[300.0, 100.0], [300.0, 200.0]])
    angles = np.radians(rng.choice([-18.0, 0.0, 18.0], 150))
    lines = [np.stack([mid - half * u, mid + half * u])
             for u in np.stack([np.cos(angles), np.sin(angles)], axis=1)]
    xy = np.concatenate(lines + [nail])  # features at every pick's points, standing still
    feats = SimpleNamespace(size=(640, 480), xy=xy, xy_before=xy)
    groups = ((0, 1), (2, 3))

    def sent(turn: float) -> tuple[list[float], TaskModel]:
        m = _model(False, stick=0.0)
        m.set_run_time(vote=0.8, target_vote=0.95, target_hold=0.0, vote_turn=turn)
        kinds = [c.kind for c in m.task.constraints]
        pp, ll = kinds.index("point_to_point"), kinds.index("line_to_line")
        off = []
        for line in lines:
            m._voted(feats, "cam0", pp, np.stack([line[0], nail[1]]), ((0,), (1,)))
            out = m._voted(feats, "cam0", ll, np.concatenate([line, nail]), groups)
            np.testing.assert_array_equal(out[2:], nail)  # the target's line as picked
            d = out[1] - out[0]
            off.append(abs(float(np.degrees(np.arctan2(d[1], d[0])))))
        return off[20:], m

    plain, _ = sent(0.0)
    assert np.mean(np.array(plain) > 10.0) > 0.4
    off, m = sent(0.9)
    assert np.mean(np.array(off) > 10.0) < 0.2
    assert np.median(off) < 5.0
    kinds = [c.kind for c in m.task.constraints]
    assert len(m._votes) == 2 * len(kinds)  # a tool filter and a target filter each
    for (_, ci, part), vf in m._votes.items():  # only the line-to-line tool line's turns
        assert vf.turn == (0.9 if (kinds[ci], part) == ("line_to_line", 0) else 0.0)


def test_the_coupling_scores_down_tool_lines_that_miss_the_tool_point() -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])

    def select(couple: float) -> tuple[np.ndarray, np.ndarray]:
        """(the tool point pick, the tool line's distance to it for every instance, best
        first) of one frame."""
        m = _model(False, stick=0.0)
        m.set_run_time(couple=couple, couple_radius=4.0)
        pp, ll = m.select_features(m.features(img, "cam0", 1.0), "cam0", top_p=10_000)
        assert (pp.constraint.kind, ll.constraint.kind) == ("point_to_point", "line_to_line")
        tool = pp.pixels[0, 0]
        return tool, geometry.point_to_segment_distance(tool, ll.pixels[:, 0], ll.pixels[:, 1])

    tool, free = select(0.0)
    tool_coupled, coupled = select(50.0)
    np.testing.assert_array_equal(tool, tool_coupled)  # the point's own choice is untouched
    # the random model's favourite line misses the point; coupled, the favourite is a line
    # through it (as near as any candidate comes, within the radius' clipped penalty)
    assert free[0] > 4.0 * 3
    assert coupled[0] == pytest.approx(np.min(coupled)) and coupled[0] < 4.0
    assert sorted(free) == pytest.approx(sorted(coupled))  # the same candidates, re-ranked
    with pytest.raises(ValueError, match="couple_radius must be > 0"):
        _model(False).set_run_time(couple_radius=0)


def test_two_calibrated_views_are_chosen_together_with_stereo_on() -> None:
    from covgs_perception.learn.stereo import CameraModel, epipolar_distance, fundamental

    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    K = np.array([[300.0, 0.0, img.shape[1] / 2], [0.0, 300.0, img.shape[0] / 2], [0, 0, 1]])
    T_right = np.eye(4)
    T_right[0, 3] = 0.2  # a rectified pair: a point's twin lies on its own row
    cams = {"left": CameraModel(K, np.eye(4)), "right": CameraModel(K, T_right)}
    F = fundamental(cams["left"], cams["right"])
    # the right view is the left one 6 rows down: each feature's twin is 6 px off its line
    views = {"left": img, "right": np.ascontiguousarray(np.roll(img, 6, axis=0))}

    def pp_pair(**settings: float) -> tuple[np.ndarray, np.ndarray]:
        m = _model(False, stick=0.0)
        m.set_run_time(**settings)
        feats = {cam: m.features(im, cam, 1.0) for cam, im in views.items()}
        chosen = m.select_views(feats, cams)
        assert [s.constraint.kind for s in chosen["left"]] == ["point_to_point", "line_to_line"]
        return chosen["left"][0].pixels[0], chosen["right"][0].pixels[0]

    alone_l, alone_r = pp_pair(stereo=0.0)
    # each view alone: the (random) scorer's favourites, off each other's lines
    assert float(np.max(epipolar_distance(F, alone_l, alone_r))) > 3.0
    joint_l, joint_r = pp_pair(stereo=4.0, stereo_top=128)
    d = epipolar_distance(F, joint_l, joint_r)
    assert float(np.max(d)) < 2.0, d  # together: a pair on each other's lines
    # lines only: the points are chosen each on its own again
    np.testing.assert_allclose(pp_pair(stereo=0.0, stereo_line=4.0)[1], alone_r)
    with pytest.raises(ValueError, match="stereo_top must be >= 1"):
        _model(False).set_run_time(stereo_top=0)


def test_line_snap_turns_the_chosen_tool_line_to_the_edges_and_nothing_else() -> None:
    import cv2
    from covgs_perception.learn import edges

    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])

    def select(snap: float) -> tuple:
        m = _model(False, stick=0.0)
        m.set_run_time(line_snap=snap)
        return m.select_features(m.features(img, "cam0", 1.0), "cam0", top_p=3)

    pp, ll = select(0.0)
    pp2, ll2 = select(15.0)
    np.testing.assert_array_equal(pp.pixels, pp2.pixels)  # points are not lines
    np.testing.assert_array_equal(ll.inst, ll2.inst)  # the same choice...
    np.testing.assert_array_equal(ll.pixels[1:], ll2.pixels[1:])  # ...only its first refined
    np.testing.assert_array_equal(ll.pixels[0, 2:], ll2.pixels[0, 2:])  # the target's line stays
    scale = float(np.hypot(*img.shape[1::-1])) / 800.0
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    a, b = edges.snap_line(gray, ll.pixels[0, 0], ll.pixels[0, 1], 15 * scale, 45, 5)
    got = ll2.pixels[0, :2]
    assert not np.allclose(ll.pixels[0, :2], got)  # this frame's favourite does turn
    assert {tuple(np.round(p, 6)) for p in got} == {tuple(np.round(p, 6)) for p in (a, b)}
    assert got[0, 1] <= got[1, 1]  # still listed down the image
    np.testing.assert_allclose(ll2.error, ll2.constraint.error(ll2.pixels))  # psi of what is sent
    with pytest.raises(ValueError, match="line_snap_window must be in"):
        _model(False).set_run_time(line_snap_window=90)


def _first_frame_selector() -> tuple[np.ndarray, np.ndarray, Any]:
    """A synthetic frame, its grey image, and ``select(model, gray=None)``: the model's
    choice on the frame, with ``gray`` the image the refinements read (what the camera sees
    now, the features as they were)."""
    import cv2

    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])

    def select(m: TaskModel, gray: np.ndarray | None = None) -> list:
        feats = m.features(img, "cam0", 1.0)
        if gray is not None:
            feats.gray = gray
        return m.select_features(feats, "cam0", top_p=3)

    return img, cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), select


def test_target_snap_turns_the_target_line_once_per_choice() -> None:
    from covgs_perception.learn import edges

    img, gray, select = _first_frame_selector()

    def ends(px: np.ndarray) -> set:
        return {tuple(np.round(p, 6)) for p in px}

    plain = _model(False, stick=0.0)
    plain.set_run_time(target_snap=0.0)
    pp, ll = select(plain)
    m = _model(False, stick=0.0)
    assert m.cfg.target_snap == 3.0  # on by default
    pp2, ll2 = select(m)
    np.testing.assert_array_equal(pp.pixels, pp2.pixels)  # points are not lines
    np.testing.assert_array_equal(ll.inst, ll2.inst)  # the same choice...
    np.testing.assert_array_equal(ll.pixels[1:], ll2.pixels[1:])  # ...only its first sent
    assert ends(ll.pixels[0, :2]) == ends(ll2.pixels[0, :2])  # the tool's line stays
    scale = float(np.hypot(*img.shape[1::-1])) / 800.0
    a, b = edges.snap_line(gray, ll.pixels[0, 2], ll.pixels[0, 3], 3.0 * scale, 20.0, 0.0,
                           mean=True)
    assert not np.allclose(ll.pixels[0, 2:], ll2.pixels[0, 2:])  # this favourite does turn
    assert ends(ll2.pixels[0, 2:]) == ends(np.stack([a, b]))
    np.testing.assert_allclose(ll2.error, ll2.constraint.error(ll2.pixels))  # psi of what is sent
    # the same choice later keeps the line turned in the image it was first sent in (the
    # hammer may lie over the nail by then): an image without edges would leave it unturned
    flat = np.full_like(gray, 128)
    _, ll3 = select(m, flat)
    assert ends(ll3.pixels[0, 2:]) == ends(ll2.pixels[0, 2:])
    m.reset_motion()  # a new episode works it out afresh
    _, ll4 = select(m, flat)
    assert ends(ll4.pixels[0, 2:]) == ends(ll.pixels[0, 2:])
    with pytest.raises(ValueError, match="target_snap_window must be in"):
        _model(False).set_run_time(target_snap_window=0)


def test_target_centre_moves_the_target_point_once_per_choice() -> None:
    from covgs_perception.learn import blobs

    img, gray, select = _first_frame_selector()

    plain = _model(False, stick=0.0)
    assert plain.cfg.target_centre == 0.0
    pp, ll = select(plain)
    m = _model(False, stick=0.0)
    m.set_run_time(target_centre=8.0)
    pp2, ll2 = select(m)
    np.testing.assert_array_equal(ll.pixels, ll2.pixels)  # lines are not points
    np.testing.assert_array_equal(pp.inst, pp2.inst)  # the same choice...
    np.testing.assert_array_equal(pp.pixels[1:], pp2.pixels[1:])  # ...only its first sent
    np.testing.assert_array_equal(pp.pixels[0, 0], pp2.pixels[0, 0])  # the tool's point stays
    scale = float(np.hypot(*img.shape[1::-1])) / 800.0
    want = blobs.blob_centre(gray, pp.pixels[0, 1], 8.0 * scale,
                             [s * scale for s in blobs.SIGMAS_PX])
    assert not np.allclose(pp.pixels[0, 1], want)  # this favourite does move
    np.testing.assert_array_equal(pp2.pixels[0, 1], want)
    np.testing.assert_allclose(pp2.error, pp2.constraint.error(pp2.pixels))  # psi of what is sent
    flat = np.full_like(gray, 128)  # where a blob centre would leave the point as it is
    pp3, _ = select(m, flat)
    np.testing.assert_array_equal(pp3.pixels[0, 1], want)  # held from the first image
    m.reset_motion()
    pp4, _ = select(m, flat)
    np.testing.assert_array_equal(pp4.pixels[0, 1], pp.pixels[0, 1])
