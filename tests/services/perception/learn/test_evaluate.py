from __future__ import annotations

import numpy as np
import pytest
from covgs_perception.learn import evaluate


def test_conacc_is_the_lag1_autocorrelation() -> None:
    x = np.sin(np.linspace(0, 3, 200))
    assert evaluate.conacc(x) > 0.95
    alt = np.array([1.0, -1.0] * 50)
    assert evaluate.conacc(alt) == pytest.approx(-0.99, abs=0.02)
    assert evaluate.conacc([2.0, 2.0, 2.0, 2.0]) == 1.0
    assert np.isnan(evaluate.conacc([1.0, 2.0]))
    # the formula of the notes on a hand-computed series
    a = np.array([1.0, 2.0, 3.0, 2.0])
    d = a - a.mean()
    assert evaluate.conacc(a) == pytest.approx((d[:-1] * d[1:]).sum() / (d * d).sum())


def _view(video: str, correct: list[bool], method: str = "covgs") -> evaluate.VideoResult:
    return evaluate.VideoResult(method, "C", "line_to_line", video, correct=correct,
                                norms=[float(i) for i in range(len(correct))])


def test_all_views_acc_needs_every_camera_right_in_the_same_frame() -> None:
    views = [_view("eval-C#0/left", [True, True, False, False]),
             _view("eval-C#0/right", [True, False, True, False]),
             _view("eval-C#1/left", [True, True]),
             _view("eval-C#1/right", [True, True])]
    # episode 0: only frame 0 is right in both; each view alone is right in half
    assert evaluate.all_views_acc(views) == [0.25, 1.0]


def test_all_views_acc_refuses_cameras_judged_on_different_frames() -> None:
    with pytest.raises(ValueError, match="eval-C#0"):
        evaluate.all_views_acc([_view("eval-C#0/left", [True, True]),
                                _view("eval-C#0/right", [True])])


def test_summarise_reports_per_view_and_all_views_acc() -> None:
    views = [_view("eval-C#0/left", [True, True, False, False]),
             _view("eval-C#0/right", [True, False, True, False])]
    (rec,) = evaluate.summarise(views)
    assert rec["acc"] == pytest.approx(0.5)  # the mean of the two views' 0.5
    assert rec["acc_all_views"] == pytest.approx(0.25)
    assert rec["acc_all_views_std"] == 0.0
    assert rec["frames"] == 8 and rec["videos"] == 2
    table = evaluate.report_table([rec])
    assert "Acc, all views" in table.splitlines()[0]
    assert "| 50.0% ± 0.0 | 25.0% ± 0.0 |" in table


def test_point_misses_are_the_picks_3d_distances_and_where_they_would_meet() -> None:
    from covgs_perception.learn.stereo import CameraModel
    from covgs_shared.messages import Truth
    from covgs_shared.task import ConstraintSpec

    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    c, s = np.cos(0.6), np.sin(0.6)
    T_right = np.eye(4)
    T_right[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    T_right[:3, 3] = [0.8, 0.05, 0.3]
    left, right = CameraModel(K, np.eye(4)), CameraModel(K, T_right)

    def project(cam: CameraModel, p: np.ndarray) -> np.ndarray:
        q = np.linalg.inv(cam.T_world_cam) @ np.append(p, 1.0)
        y = K @ q[:3]
        return y[:2] / y[2]

    face, top = np.array([0.05, 0.0, 2.0]), np.array([0.0, 0.1, 2.1])
    truth = Truth(points_world={"hammer.face_center": face, "nail.top": top}, points_px={})
    spec = ConstraintSpec("point_to_point", "hammer.face_center", "nail.top")
    a, b = np.array([0.006, 0.0, 0.008]), np.array([0.0, 0.012, 0.0])  # 10 mm, 12 mm
    cams = {"left": left, "right": right}
    px = {n: np.stack([project(cam, face + a), project(cam, top + b)]) for n, cam in cams.items()}
    tool, target, meet = evaluate.point_misses_mm(spec, left, right, px["left"], px["right"],
                                                  truth)
    assert tool == pytest.approx(10.0, abs=1e-6)
    assert target == pytest.approx(12.0, abs=1e-6)
    assert meet == pytest.approx(1e3 * np.linalg.norm(a - b), abs=1e-6)  # 15.6 mm
    # misses in the same direction cancel: the picks meet where the truth points do
    px = {n: np.stack([project(cam, face + a), project(cam, top + a)]) for n, cam in cams.items()}
    assert evaluate.point_misses_mm(spec, left, right, px["left"], px["right"], truth)[2] == \
        pytest.approx(0.0, abs=1e-6)
    nan = np.full((2, 2), np.nan)
    assert all(np.isnan(evaluate.point_misses_mm(spec, left, right, nan, px["right"], truth)))


def test_summarise_pools_a_hammers_datasets_unless_asked_for_a_row_each() -> None:
    views = [_view("eval-C#0/left", [True, True]), _view("eval-C#0/right", [True, True]),
             _view("human-C#0/left", [False, False]), _view("human-C#0/right", [False, True])]
    (pooled,) = evaluate.summarise(views)
    assert pooled["datasets"] == ["eval-C", "human-C"] and "dataset" not in pooled
    assert pooled["acc"] == pytest.approx(0.625) and pooled["videos"] == 4
    rows = evaluate.summarise(views, by_dataset=True)
    assert [(r["dataset"], r["acc"], r["videos"]) for r in rows] == [
        ("eval-C", 1.0, 2), ("human-C", 0.25, 2)]
    table = evaluate.report_table(rows).splitlines()
    assert table[2].startswith("| C (eval-C) |") and table[3].startswith("| C (human-C) |")


def test_summarise_gives_the_median_misses_where_there_are_any() -> None:
    pp = evaluate.VideoResult("covgs", "B", "point_to_point", "eval-B#0/left",
                              correct=[True] * 3, norms=[1.0, 2.0, 3.0],
                              miss=[(4.0, 10.0, 6.0), (6.0, 20.0, 8.0),
                                    (float("nan"),) * 3])
    other = evaluate.VideoResult("covgs", "B", "point_to_point", "eval-B#0/right",
                                 correct=[True] * 3, norms=[1.0, 2.0, 3.0])
    (rec,) = evaluate.summarise([pp, other])
    assert (rec["miss_tool_mm"], rec["miss_target_mm"], rec["miss_meet_mm"]) == (5.0, 15.0, 7.0)
    assert "| 5.0 / 15.0 / 7.0 mm |" in evaluate.report_table([rec])
    (line,) = evaluate.summarise([_view("eval-C#0/left", [True])])
    assert "miss_meet_mm" not in line
    assert evaluate.report_table([line]).endswith("|  |")


def test_evaluation_keeps_a_frame_per_hammer_and_triangulates_only_two_placed_views() -> None:
    import dataclasses

    import torch
    from covgs_perception.learn.model import ModelConfig, TaskModel, build_functions
    from covgs_shared.task import load_task
    from synth import SynthDataset

    task = load_task("hammering")
    cfg = ModelConfig(run_keypoints=60, stick=0.0, vote=0.0, stereo=0.0)  # views at one place
    torch.manual_seed(0)
    model = TaskModel(task, cfg, build_functions(task, cfg))

    def run(ds: SynthDataset) -> dict:
        ev = evaluate.evaluate_selection(model, [ds], max_frames=6)
        assert set(ev["examples"]) == {"A"}  # the report's picture of the hammer
        return {(r["method"], r["constraint"]): r for r in ev["results"]}

    same_place = run(SynthDataset("A", 1, length=8, cameras=2))
    assert not any("miss_meet_mm" in r for r in same_place.values())  # no baseline
    placed = SynthDataset("A", 1, length=8, cameras=2)
    T = np.eye(4)
    T[0, 3] = 0.3
    placed.cameras[1] = dataclasses.replace(placed.cameras[1], T_world_cam=T)
    recs = run(placed)
    assert np.isfinite(recs[("covgs", "point_to_point")]["miss_meet_mm"])
    assert "miss_meet_mm" not in recs[("covgs", "line_to_line")]
