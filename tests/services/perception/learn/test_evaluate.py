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
