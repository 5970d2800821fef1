"""The oracle error source, error scaling and trial metrics (pure), and the oracle on the bus."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from covgs_controller.metrics import HammeringKeys, trial_errors
from covgs_controller.oracle import FramePairs, check_mixed_kinds, mixed_error, oracle_error
from covgs_controller.scaling import (
    ErrorScaling,
    form_weights,
    format_forms,
    parse_scales,
    parse_weights,
)
from covgs_shared.bus import open_session
from covgs_shared.geometry import project
from covgs_shared.messages import ConstraintBlock, GeometricError, Truth
from covgs_shared.task import TaskError, TaskSpec, load_task, parse_constraint
from covgs_shared.wire import decode_as

from tests.conftest import wait_until

K = np.array([[560.0, 0.0, 320.0], [0.0, 560.0, 240.0], [0.0, 0.0, 1.0]])


def look_at(eye, target) -> np.ndarray:
    """T_world_cam of an OpenCV camera at ``eye`` looking at ``target`` (world z up)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


CAMS = {"left": look_at([1.05, 0.62, 0.62], [0.5, 0.0, 0.12]),
        "right": look_at([1.05, -0.62, 0.62], [0.5, 0.0, 0.12])}


def make_truth(face, head_dir, frame_id: int = 7) -> Truth:
    """Nail top at (0.6, 0, 0.095), nail axis up; the hammer's face and head axis as given."""
    face = np.asarray(face, float)
    head_dir = np.asarray(head_dir, float) / np.linalg.norm(head_dir)
    world = {
        "hammer.face_center": face,
        "hammer.head_axis.from": face - 0.095 * head_dir,
        "hammer.head_axis.to": face,
        "nail.top": np.array([0.6, 0.0, 0.095]),
        "nail.axis.from": np.array([0.6, 0.0, 0.05]),
        "nail.axis.to": np.array([0.6, 0.0, 0.095]),
    }
    names = list(world)
    pts = np.stack([world[n] for n in names])
    px = {c: dict(zip(names, project(K, T, pts), strict=True)) for c, T in CAMS.items()}
    return Truth(points_world=world, points_px=px, radii={"hammer.face_center": 0.016},
                 hammer="A", frame_id=frame_id, stamp=3.5)


def test_oracle_error_is_zero_on_target_and_stacks_pp_and_ll_per_camera():
    task = load_task("hammering")
    on = oracle_error(task, make_truth([0.6, 0.0, 0.095], [0.0, 0.0, -1.0]))
    assert on.source == "oracle" and on.image_seq == 7 and on.image_stamp == 3.5
    assert [(b.camera, b.kind) for b in on.blocks] == [
        ("left", "point_to_point"), ("left", "line_to_line"),
        ("right", "point_to_point"), ("right", "line_to_line")]
    assert on.error.shape == (6,)
    np.testing.assert_allclose(on.error, 0.0, atol=1e-9)
    off = oracle_error(task, make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0]))
    assert np.all(np.abs(off.error[[0, 1, 3, 4]]) > 1.0)  # pixels
    assert 0.01 < abs(off.error[2]) < 1.0 and 0.01 < abs(off.error[5]) < 1.0  # sines
    noisy = oracle_error(task, make_truth([0.6, 0.0, 0.095], [0.0, 0.0, -1.0]), noise_px=1.0,
                         rng=np.random.default_rng(0))
    assert 0.05 < np.max(np.abs(noisy.error)) < 10.0
    one = oracle_error(task, make_truth([0.6, 0.0, 0.095], [0.0, 0.0, -1.0]), cameras=["right"])
    assert one.error.shape == (3,)


def test_oracle_outliers_are_whole_blocks_picked_wrong_at_the_given_rate():
    task = load_task("hammering")
    truth = make_truth([0.6, 0.0, 0.095], [0.0, 0.0, -1.0])
    rng = np.random.default_rng(1)
    wrong = [[bool(np.abs(b.error).max() > 1e-6) for b in
              oracle_error(task, truth, rng=rng, outliers=0.25).blocks] for _ in range(400)]
    assert 0.2 < np.mean(wrong) < 0.3
    for _ in range(20):  # a wrong block moves all its pixels, and psi follows them
        msg = oracle_error(task, truth, rng=rng, outliers=1.0, outlier_px=50.0)
        exact = task.truth_blocks(truth)
        for b, t in zip(msg.blocks, exact, strict=True):
            assert np.all(np.abs(b.pixels - t.pixels) <= 50.0) and not np.allclose(b.pixels, t.pixels)
    with pytest.raises(ValueError, match="outliers"):
        oracle_error(task, truth, outliers=1.5)


def test_scaling_divides_pixels_by_the_focal_length_and_keeps_sines():
    msg = GeometricError(task="t", error=np.zeros(3), image_seq=0, blocks=[
        ConstraintBlock(name="point_to_point", kind="point_to_point", camera="left",
                        error=np.array([56.0, -28.0]), pixels=np.zeros((2, 2)), scores=np.ones(1)),
        ConstraintBlock(name="line_to_line", kind="line_to_line", camera="left",
                        error=np.array([0.1]), pixels=np.zeros((4, 2)), scores=np.ones(1)),
        ConstraintBlock(name="point_to_point", kind="point_to_point", camera="other",
                        error=np.array([10.0, 0.0]), pixels=np.zeros((2, 2)), scores=np.ones(1)),
    ])
    s = ErrorScaling(focal={"left": ErrorScaling.focal_from_K(K)}, default_focal=100.0)
    np.testing.assert_allclose(s.normalise(msg), [0.1, -0.05, 0.1, 0.1, 0.0])
    over = ErrorScaling(focal={"left": 560.0}, overrides=parse_scales("point_to_point=28, parallel=0.5"))
    np.testing.assert_allclose(over.normalise(msg), [2.0, -1.0, 0.2, 10 / 28, 0.0])
    with pytest.raises(ValueError):
        parse_scales("pixels=3")
    with pytest.raises(ValueError):
        parse_scales("parallel=0")


def test_form_weights_give_each_component_its_blocks_form_weight():
    msg = GeometricError(task="t", error=np.zeros(5), image_seq=0, blocks=[
        ConstraintBlock(name="pp", kind="point_to_point", camera="left",
                        error=np.array([3.0, 4.0]), pixels=np.zeros((2, 2)), scores=np.ones(1)),
        ConstraintBlock(name="ll", kind="line_to_line", camera="left",
                        error=np.array([0.1]), pixels=np.zeros((4, 2)), scores=np.ones(1)),
        ConstraintBlock(name="pp", kind="point_to_point", camera="right",
                        error=np.array([1.0, 0.0]), pixels=np.zeros((2, 2)), scores=np.ones(1)),
    ])
    np.testing.assert_array_equal(form_weights(msg, parse_weights("parallel=0")),
                                  [1.0, 1.0, 0.0, 1.0, 1.0])
    np.testing.assert_array_equal(form_weights(msg, {"point_to_point": 0.5}),
                                  [0.5, 0.5, 1.0, 0.5, 0.5])
    bare = GeometricError(task="t", error=np.zeros(3), image_seq=0, blocks=[])
    np.testing.assert_array_equal(form_weights(bare, {"parallel": 0.0}), [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="weight of parallel must be >= 0"):
        parse_weights("parallel=-1")
    with pytest.raises(ValueError, match="bad weight 'lines=0'"):
        parse_weights("lines=0")


def test_trial_errors_distance_and_unoriented_angle():
    on = trial_errors(make_truth([0.6, 0.0, 0.095], [0.0, 0.0, -1.0]))
    assert on.distance_m == pytest.approx(0.0) and on.angle_deg == pytest.approx(0.0, abs=1e-6)
    assert on.strike_angle_deg == pytest.approx(0.0, abs=1e-6) and on.success()
    tilted = trial_errors(make_truth([0.6, 0.0, 0.105], [math.sin(math.radians(12)), 0.0,
                                                          -math.cos(math.radians(12))]))
    assert tilted.distance_m == pytest.approx(0.01)
    assert tilted.angle_deg == pytest.approx(12.0)
    assert not tilted.success() and tilted.success(max_angle_deg=15.0)
    far = trial_errors(make_truth([0.6, 0.02, 0.095], [0.0, 0.0, -1.0]))
    assert far.radius_m == 0.016 and not far.success()
    upside_down = trial_errors(make_truth([0.6, 0.0, 0.095], [0.0, 0.0, 1.0]))
    assert upside_down.success() and upside_down.strike_angle_deg == pytest.approx(180.0)


def test_the_judge_reads_its_names_from_the_task_file():
    keys = HammeringKeys.from_task(load_task("hammering"))
    assert keys == HammeringKeys("hammer.face_center", "nail.top", "hammer.head_axis", "nail.axis")
    renamed = TaskSpec("t", (parse_constraint("parallel(tool.axis, peg.axis)"),
                             parse_constraint("point_to_point(tool.tip, peg.top)")))
    assert HammeringKeys.from_task(renamed) == HammeringKeys("tool.tip", "peg.top", "tool.axis",
                                                             "peg.axis")
    truth = make_truth([0.6, 0.0, 0.105], [0.0, 0.0, -1.0])
    rename = {"hammer.face_center": "tool.tip", "hammer.head_axis": "tool.axis", "nail": "peg"}

    def renamed_point(name: str) -> str:
        for old, new in rename.items():
            name = name.replace(old, new)
        return name

    moved = dataclasses.replace(
        truth, points_world={renamed_point(n): p for n, p in truth.points_world.items()},
        radii={"tool.tip": truth.radii["hammer.face_center"]})
    assert trial_errors(moved, HammeringKeys.from_task(renamed)).distance_m == pytest.approx(0.01)
    with pytest.raises(TaskError, match="point_to_point"):
        HammeringKeys.from_task(TaskSpec("t", renamed.constraints[:1]))


def _oracle_on_the_bus(router, procs, watch, tmp_path, *flags: str):
    """An oracle process with ``flags``, up, and a session gathering its errors.
    -> (session, keys, the errors received, an event set on each, the subscriber)."""
    args = router.args()
    procs.start("oracle", [sys.executable, "-m", "covgs_controller.oracle", *flags,
                           *args.to_argv()], tmp_path, env=router.env())
    wait_until(lambda: watch.alive("oracle"), timeout=30, what=f"oracle token ({procs.log('oracle')})")
    got: list[GeometricError] = []
    ev = threading.Event()
    session = open_session(args)
    keys = args.keys()

    def on(sample) -> None:
        got.append(decode_as(GeometricError, sample.payload.to_bytes()))
        ev.set()

    return session, keys, got, ev, session.declare_subscriber(keys.oracle_error, on)


def test_oracle_service_answers_truth_with_errors_and_holds_its_token(router, procs, watch, tmp_path):
    session, keys, got, ev, sub = _oracle_on_the_bus(router, procs, watch, tmp_path)
    try:
        truth = make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=41)
        wait_until(lambda: (session.put(keys.sim_truth, truth.encode()), ev.wait(0.2))[1], timeout=10,
                   what="an oracle error")
        msg = got[0]
        assert msg.image_seq == 41 and msg.source == "oracle" and msg.task == "hammering"
        np.testing.assert_allclose(msg.error, oracle_error(load_task("hammering"), truth).error)
    finally:
        sub.undeclare()
        session.close()


def _learned_error(truth: Truth, shift: float = 9.0) -> GeometricError:
    """A learned error of ``truth``'s frame: the truth's blocks with the first node (the tool
    point, or one end of the tool line) moved."""
    task = load_task("hammering")
    blocks = []
    for b in task.truth_blocks(truth):
        spec = next(c for c in task.constraints if c.name == b.name)
        px = b.pixels.copy()
        px[0] += shift
        blocks.append(ConstraintBlock(name=b.name, kind=b.kind, camera=b.camera,
                                      error=spec.error(px), pixels=px, scores=np.ones(3)))
    msg = GeometricError(task="hammering", error=GeometricError.stack(blocks), blocks=blocks,
                         image_seq=truth.frame_id, image_stamp=truth.stamp, source="learned",
                         model="m1")
    msg.latency = 0.25
    return msg


def test_mixed_error_keeps_the_learned_kinds_blocks_and_takes_the_rest_from_the_truth():
    task = load_task("hammering")
    truth = make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=12)
    learned = _learned_error(truth)
    msg = mixed_error(task, truth, learned, ["point_to_point"])
    oracle = task.truth_blocks(truth)
    assert [(b.camera, b.name) for b in msg.blocks] == [(b.camera, b.name) for b in oracle]
    for b, o, lb in zip(msg.blocks, oracle, learned.blocks, strict=True):
        want = lb if b.kind == "point_to_point" else o
        np.testing.assert_array_equal(b.pixels, want.pixels)
        np.testing.assert_array_equal(b.error, want.error)
    np.testing.assert_allclose(msg.error, GeometricError.stack(msg.blocks))
    assert msg.source == "oracle+learned" and msg.model == "m1" and msg.image_seq == 12
    assert msg.latency == 0.25
    # the learned tool point is 9 px off in x and y: its error is not the truth's
    assert not np.allclose(msg.error, oracle_error(task, truth).error)


def test_mixed_error_refuses_another_frame_and_a_missing_block():
    task = load_task("hammering")
    truth = make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=12)
    learned = _learned_error(make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=13))
    with pytest.raises(ValueError, match="frame 13, the truth of frame 12"):
        mixed_error(task, truth, learned, ["point_to_point"])
    learned = _learned_error(truth)
    learned.blocks = [b for b in learned.blocks
                      if not (b.camera == "right" and b.kind == "line_to_line")]
    with pytest.raises(ValueError, match="no block .* of camera 'right'"):
        mixed_error(task, truth, learned, ["line_to_line"])


def test_learned_kinds_must_be_some_of_the_tasks_kinds():
    task = load_task("hammering")
    check_mixed_kinds(task, ["line_to_line"])
    with pytest.raises(ValueError, match="point_to_lin: not a constraint kind"):
        check_mixed_kinds(task, ["point_to_lin"])
    for kinds in ([], ["point_to_point", "line_to_line"]):
        with pytest.raises(ValueError, match="not none or all"):
            check_mixed_kinds(task, kinds)


def test_frame_pairs_pair_in_either_order_and_drop_the_oldest_unpaired():
    pairs = FramePairs(keep=2)
    t5 = make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=5)
    assert pairs.add_truth(t5) is None
    e5 = _learned_error(t5)
    got = pairs.add_learned(e5)
    assert got is not None and got[0] is t5 and got[1] is e5
    e6 = _learned_error(make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=6))
    assert pairs.add_learned(e6) is None
    t6 = make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=6)
    got = pairs.add_truth(t6)
    assert got is not None and got[1] is e6
    for f in (7, 8, 9):  # nobody answers these: only the newest two are held
        assert pairs.add_truth(make_truth([0.6, 0.0, 0.2], [0.0, 0.0, -1.0], frame_id=f)) is None
    assert pairs.dropped == 1
    assert pairs.add_learned(_learned_error(make_truth([0.6, 0.0, 0.2], [0.0, 0.0, -1.0],
                                                       frame_id=7))) is None
    assert pairs.add_learned(_learned_error(make_truth([0.6, 0.0, 0.2], [0.0, 0.0, -1.0],
                                                       frame_id=9))) is not None


def test_oracle_refuses_a_learned_kind_the_task_has_not():
    run = subprocess.run([sys.executable, "-m", "covgs_controller.oracle", "--learned", "lines"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--learned: lines: not a constraint kind" in run.stderr


def test_oracle_with_learned_kinds_answers_perceptions_errors(router, procs, watch, tmp_path):
    session, keys, got, ev, sub = _oracle_on_the_bus(router, procs, watch, tmp_path,
                                                     "--learned", "line_to_line")
    task = load_task("hammering")
    try:
        frame = 100
        # the truth first, then the learned error (repeated until the subscriptions route)
        def one_pair() -> bool:
            nonlocal frame
            frame += 1
            truth = make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=frame)
            session.put(keys.sim_truth, truth.encode())
            time.sleep(0.05)
            session.put(keys.perception_error, _learned_error(truth).encode())
            return ev.wait(0.3)

        wait_until(one_pair, timeout=15, what="a mixed error")
        msg = got[-1]
        truth = make_truth([0.62, 0.03, 0.2], [0.3, 0.0, -1.0], frame_id=msg.image_seq)
        want = mixed_error(task, truth, _learned_error(truth), ["line_to_line"])
        assert msg.source == "oracle+learned"
        np.testing.assert_allclose(msg.error, want.error)
        # a truth alone is not answered in this mode
        n = len(got)
        session.put(keys.sim_truth, make_truth([0.6, 0.0, 0.2], [0.0, 0.0, -1.0],
                                               frame_id=5000).encode())
        time.sleep(0.5)
        assert len(got) == n
    finally:
        sub.undeclare()
        session.close()


def test_form_values_read_back_what_they_print():
    assert format_forms({"parallel": 0.0, "point_to_point": 0.5}) == "parallel=0,point_to_point=0.5"
    assert parse_weights(format_forms({"parallel": 0.25})) == {"parallel": 0.25}
    assert format_forms({}) == "" and parse_weights("") == {}
