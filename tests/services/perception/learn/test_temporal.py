"""The run-time vote filter over a constraint's picks, without images or torch."""

from __future__ import annotations

import numpy as np
import pytest
from covgs_perception.learn.temporal import VoteFilter, blend_direction, feature_flow

A = np.array([[100.0, 100.0], [300.0, 200.0]])  # a PP choice: tool pixel, target pixel
B = np.array([[150.0, 120.0], [300.0, 200.0]])  # another tool feature, the same target


def still(points: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64).copy()


def test_a_pick_of_one_frame_does_not_take_over_but_a_lasting_one_does() -> None:
    vf = VoteFilter(decay=0.8, radius=8.0)
    for _ in range(10):
        np.testing.assert_array_equal(vf.update(A, still), A)
    np.testing.assert_array_equal(vf.update(B, still), A)  # one frame's B
    np.testing.assert_array_equal(vf.update(A + 2.0, still), A + 2.0)  # A again, re-anchored
    outs = [vf.update(B, still) for _ in range(6)]
    # A's votes (about 5) decay by 0.8 a frame while B's grow (from what is left of its one
    # frame before): B wins on its third frame running
    assert [np.array_equal(o, B) for o in outs] == [False, False, True, True, True, True]


def test_picks_that_come_and_go_leave_the_most_frequent_choice_out() -> None:
    rng = np.random.default_rng(0)
    vf = VoteFilter(decay=0.8, radius=8.0)
    outs = []
    for _ in range(200):
        # right in 60% of the frames, otherwise a feature anywhere in the image
        pick = A if rng.random() < 0.6 else np.stack([rng.uniform(0, 640, 2), A[1]])
        outs.append(vf.update(pick, still))
    right = [np.allclose(o, A) for o in outs[5:]]
    assert np.mean(right) > 0.97  # against 0.6 per frame


def test_held_choices_move_with_the_image_and_are_forgotten_when_lost() -> None:
    vf = VoteFilter(decay=0.8, radius=8.0)
    for _ in range(5):
        vf.update(A, still)

    def right_5(points: np.ndarray) -> np.ndarray:
        return np.asarray(points) + [5.0, 0.0]

    out = vf.update(None, right_5)  # no pick this frame: the held choice, followed
    np.testing.assert_allclose(out, A + [5.0, 0.0])
    # within 8 px of where A is now, not of where it was: the same choice
    np.testing.assert_allclose(vf.update(A + [10.0, 0.0], right_5), A + [10.0, 0.0])
    assert len(vf.hypotheses) == 1

    def lost(points: np.ndarray) -> np.ndarray:
        return np.full_like(np.asarray(points, np.float64), np.nan)

    np.testing.assert_array_equal(vf.update(B, lost), B)  # A lost from view: B at once
    assert len(vf.hypotheses) == 1


def test_a_smoothed_choice_averages_keypoint_jumps_and_keeps_up_with_the_motion() -> None:
    rng = np.random.default_rng(1)

    def run(smooth: float, step: float) -> np.ndarray:
        """A choice moving ``step`` px a frame, picked each frame as a keypoint up to 4 px off
        it; the flow follows the motion exactly. Returns the outputs' offsets from the true
        pixels after the first 10 frames."""
        vf = VoteFilter(decay=0.8, radius=8.0, smooth=smooth)
        offsets = []
        shift = np.array([step, 0.0])
        for t in range(60):
            truth = A + t * shift
            pick = truth + rng.uniform(-4.0, 4.0, truth.shape)
            out = vf.update(pick, lambda p: np.asarray(p) + shift)
            offsets.append(out - truth)
        return np.array(offsets[10:])

    for step in (0.0, 4.0):
        raw = run(0.0, step)
        smoothed = run(0.8, step)
        # the picks' own pixels jump by up to 8 px between frames; the blend's much less,
        assert np.abs(np.diff(raw, axis=0)).mean() > 3.0 * np.abs(np.diff(smoothed, axis=0)).mean()
        # and it stays on the moving choice: no lag behind the motion the flow carries
        assert np.abs(smoothed.mean(axis=0)).max() < 1.0
        assert np.abs(smoothed).max() < 4.0


def test_a_still_filter_holds_its_choices_where_they_were_picked() -> None:
    """A fixed target's part: the flow near it is the tool's, passing over it."""
    target = A[1:]

    def right_5(points: np.ndarray) -> np.ndarray:
        return np.asarray(points) + [5.0, 0.0]

    held, followed = VoteFilter(0.8, 8.0, follow=False), VoteFilter(0.8, 8.0)
    for vf in (held, followed):
        for _ in range(5):
            vf.update(target, still)
    for _ in range(3):  # no picks while the tool passes over it (hidden)
        out_held, out_followed = held.update(None, right_5), followed.update(None, right_5)
    np.testing.assert_array_equal(out_held, target)
    np.testing.assert_allclose(out_followed, target + [15.0, 0.0])  # dragged along
    # a frame without flow is still another video: the still filter starts afresh too
    np.testing.assert_array_equal(held.update(B[1:] + 50.0, None), B[1:] + 50.0)
    assert len(held.hypotheses) == 1


def test_unrelated_frames_start_afresh_and_votes_fade() -> None:
    vf = VoteFilter(decay=0.5, radius=8.0)
    for _ in range(5):
        vf.update(A, still)
    np.testing.assert_array_equal(vf.update(B, None), B)  # no flow: a new video
    for _ in range(3):
        out = vf.update(None, still)
    np.testing.assert_array_equal(out, B)
    for _ in range(2):
        out = vf.update(None, still)
    assert out is None and not vf.hypotheses  # 0.5^5 < MIN_VOTES


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="decay"):
        VoteFilter(decay=1.0, radius=8.0)
    with pytest.raises(ValueError, match="radius"):
        VoteFilter(decay=0.8, radius=0.0)
    with pytest.raises(ValueError, match="smooth"):
        VoteFilter(decay=0.8, radius=8.0, smooth=1.0)
    with pytest.raises(ValueError, match="turn"):
        VoteFilter(decay=0.8, radius=8.0, turn=1.0)
    with pytest.raises(ValueError, match="two lines"):
        blend_direction(A, A[:1], 0.5)


def _angle_deg(line: np.ndarray) -> float:
    d = line[1] - line[0]
    return float(np.degrees(np.arctan2(d[1], d[0])))


def test_blend_direction_turns_about_the_midpoint_and_ignores_the_listing_order() -> None:
    x = np.array([[0.0, 0.0], [10.0, 0.0]])  # 0 degrees, length 10
    up = np.array([[50.0, 50.0], [50.0, 70.0]])  # 90 degrees, elsewhere, another length
    diag = np.array([[0.0, 0.0], [5.0, 5.0]])  # 45 degrees
    half = blend_direction(x, diag, 0.5)
    assert _angle_deg(half) == pytest.approx(22.5)
    np.testing.assert_allclose(half.mean(axis=0), [5.0, 0.0])  # the midpoint stays
    assert np.linalg.norm(half[1] - half[0]) == pytest.approx(10.0)  # so does the length
    # the blend of a line with its own direction listed the other way round is itself
    np.testing.assert_allclose(blend_direction(x, diag[::-1], 0.5), half)
    np.testing.assert_allclose(blend_direction(x, x[::-1] + 3.0, 0.7), x)
    # x's sense kept: listed the other way round, the turned line is too
    np.testing.assert_allclose(blend_direction(x[::-1], diag, 0.5), half[::-1])
    # keep 0: x as it is; perpendicular at one half: no mean direction, x as it is
    np.testing.assert_allclose(blend_direction(x, diag, 0.0), x)
    np.testing.assert_allclose(blend_direction(x, up, 0.5), x)
    assert abs(_angle_deg(blend_direction(x, up, 0.9))) == pytest.approx(90.0, abs=1e-6)


def test_a_turning_filter_averages_a_line_that_flips_about_the_axis() -> None:
    """A tool line picked along the head (0 deg) or as one of its side's two diagonals
    (+-18 deg) at random, the head standing still: each frame's own line is off by 18 degrees
    in two thirds of the frames; the turned output stays near the axis."""
    rng = np.random.default_rng(2)
    mid, half = np.array([200.0, 200.0]), 30.0
    plain, turned = VoteFilter(0.8, 8.0), VoteFilter(0.8, 8.0, turn=0.9)
    offs: dict[str, list[float]] = {"plain": [], "turned": []}
    for _ in range(200):
        a = np.radians(rng.choice([-18.0, 0.0, 18.0]))
        u = np.array([np.cos(a), np.sin(a)])
        pick = np.stack([mid - half * u, mid + half * u])
        offs["plain"].append(abs(_angle_deg(plain.update(pick, still))))
        offs["turned"].append(abs(_angle_deg(turned.update(pick, still))))
    # the vote's mode sends a diagonal whole for frames on end; the blend leans to the axis
    assert np.mean(np.array(offs["plain"][20:]) > 10.0) > 0.4
    assert np.mean(np.array(offs["turned"][20:]) > 10.0) < 0.2
    assert np.median(offs["turned"][20:]) < 5.0


def test_a_turning_filter_follows_a_rotating_line_by_the_flow() -> None:
    """The line sent before moves with the image: a line turning 2 degrees a frame about its
    midpoint, always picked right, is sent right (no lag behind the turn the flow carries);
    without a flow the output starts afresh."""
    mid, half = np.array([200.0, 200.0]), 40.0
    step = np.radians(2.0)
    c, s = np.cos(step), np.sin(step)
    R = np.array([[c, -s], [s, c]])

    def turn(points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, np.float64) - mid) @ R.T + mid

    vf = VoteFilter(0.8, 12.0, turn=0.9)
    for t in range(30):
        a = t * step
        u = np.array([np.cos(a), np.sin(a)])
        pick = np.stack([mid - half * u, mid + half * u])
        assert _angle_deg(vf.update(pick, turn)) == pytest.approx(np.degrees(a), abs=1e-6)
    other = np.array([[0.0, 0.0], [0.0, 30.0]])
    np.testing.assert_array_equal(vf.update(other, None), other)


def test_a_turning_filter_that_sent_nothing_sends_its_next_line_as_picked() -> None:
    """Once the picks stop long enough for every choice to fade, no line was sent; the next
    line, at another angle, is not turned towards one sent many frames before."""
    vf = VoteFilter(0.8, 8.0, turn=0.9)
    flat = np.array([[100.0, 200.0], [160.0, 200.0]])
    for _ in range(10):
        vf.update(flat, still)
    outs = [vf.update(None, still) for _ in range(40)]
    assert outs[0] is not None and outs[-1] is None
    upright = np.array([[300.0, 100.0], [300.0, 160.0]])
    np.testing.assert_array_equal(vf.update(upright, still), upright)


def test_feature_flow_moves_a_point_with_the_features_around_it() -> None:
    before = np.array([[10.0, 10.0], [14.0, 10.0], [12.0, 13.0], [200.0, 200.0], [50.0, 50.0]])
    shift = np.array([[3.0, 1.0], [3.0, 1.0], [4.0, 1.0], [-20.0, 0.0], [0.0, 0.0]])
    xy = before + shift
    before[4] = np.nan  # a lost track says nothing
    flow = feature_flow(xy, before, radius=6.0)
    out = flow(np.array([[12.0, 11.0], [200.0, 203.0], [50.0, 50.0]]))
    np.testing.assert_allclose(out[0], [15.0, 12.0])  # the median of its three neighbours
    np.testing.assert_allclose(out[1], [180.0, 203.0])
    assert np.isnan(out[2]).all()  # no followed feature near it


def test_the_default_target_vote_outlasts_a_covered_target() -> None:
    """The target's part under the default ``target_vote``: a nail held since the start keeps
    its choice through 13 frames of another pick (the head covering its top) and gives way on
    the 14th, where ``vote=0.8``'s decay gives way on the fourth."""
    from covgs_perception.learn.model import ModelConfig

    nail, elsewhere = A[1:], A[1:] + [0.0, 60.0]
    for decay, gives_way in ((ModelConfig().target_vote, 14), (0.8, 4)):
        vf = VoteFilter(decay, 8.0, follow=False)
        for _ in range(100):
            vf.update(nail, still)
        outs = [vf.update(elsewhere, still) for _ in range(20)]
        assert [np.array_equal(o, elsewhere) for o in outs].index(True) + 1 == gives_way


def test_a_held_filter_keeps_its_choice_and_its_votes_whatever_is_picked() -> None:
    nail, elsewhere = A[1:], A[1:] + [0.0, 60.0]
    vf = VoteFilter(0.95, 8.0, follow=False)
    for _ in range(100):
        vf.update(nail, still)
    votes = vf.hypotheses[0].votes
    for _ in range(50):  # the tool covers the nail: fifty frames of a wrong pick, not believed
        np.testing.assert_array_equal(vf.update(elsewhere, still, hold=True), nail)
    assert [h.votes for h in vf.hypotheses] == [votes]
    # uncovered, the wrong pick needs as long as ever to take over
    outs = [vf.update(elsewhere, still) for _ in range(20)]
    assert [np.array_equal(o, elsewhere) for o in outs].index(True) + 1 == 14
    assert vf.update(None, None, hold=True) is None  # unrelated frames start afresh, held or not
