"""The budget replay: which frame a budget would have returned to, from a record alone."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from covgs_controller.budget_replay import best_window_frame, merit_series, replay_trial
from covgs_controller.uvs import UVSConfig, UVSController

from tests.conftest import covgs_cmd
from tests.services.controller.test_uvs_maths import _goal_noise


def test_the_window_of_least_median_error_wins_and_its_middle_frame_is_returned():
    norms: list[float | None] = [1.0] * 30
    norms[10:15] = [0.1] * 5  # a dip while servoing
    norms[22:27] = [0.01] * 5  # a deeper one, but an exploration runs through it
    phases = ["SERVO"] * 30
    phases[24] = "EXPLORE"
    # the first window whose median is the least: frames 8-12, three of them in the dip (the
    # live controller keeps the first of equal medians too)
    assert best_window_frame(norms, phases, window=5, before=30) == 10
    assert best_window_frame(norms, phases, window=5, before=12) == 2  # the dip unseen
    assert best_window_frame(norms, ["EXPLORE"] * 30, window=5, before=30) is None
    norms[11] = None  # a frame without a state breaks the run: windows from frame 12 on
    assert best_window_frame(norms, phases, window=5, before=30) == 14
    with pytest.raises(ValueError, match="window"):
        best_window_frame(norms, phases, window=0, before=30)


def _plant_run(budget: float, seed: int = 12):
    """:func:`_noisy_goal_run`'s plant for 40 s: (per frame |E|, phase, q; the controller)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(budget=budget))
    q = rng.uniform(-1.0, 1.0, 7)
    q /= np.linalg.norm(A @ q)
    norms, phases, qs = [], [], []
    for k in range(400):
        qs.append(q.copy())
        qdot = ctrl.step(A @ q + _goal_noise(rng, k >= ctrl.cfg.noise_frames), q, k * 0.1)
        norms.append(ctrl.error_norm)
        phases.append(ctrl.phase)
        q = q + qdot * 0.1
    return norms, phases, qs, ctrl


def test_the_replay_finds_the_joints_the_live_controller_goes_back_to():
    norms, phases, qs, _ = _plant_run(0.0)
    j = best_window_frame(norms, phases, window=9, before=300)
    assert j is not None
    *_, live = _plant_run(30.0)
    assert live.detail.startswith("settled: budget")
    np.testing.assert_allclose(live.best_median[1], qs[j])


def test_the_cli_replays_records_and_refuses_a_budget_past_the_recorded_one(tmp_path):
    norms = [0.5] * 40
    norms[20:25] = [0.05] * 5
    detail = {"trial": 0, "success": False, "distance_m": 0.06, "radius_m": 0.02,
              "error_norms": norms, "phases": ["SERVO"] * 40,
              "truth_series": {"distance_mm": [60.0] * 20 + [5.0] + [60.0] * 19,
                               "angle_deg": [3.0] * 40}}
    record = {"config": {"period": 0.1, "max_angle_deg": 10.0},
              "results": [{"hammer": "B", "details": [detail]}]}
    path = tmp_path / "t.json"
    path.write_text(json.dumps(record))
    r = replay_trial(detail, budget=3.5, period=0.1, window=5, max_angle=10.0)
    assert r.frame == 20 and r.success and r.distance_mm == 5.0
    assert not replay_trial(detail, budget=2.0, period=0.1, window=5, max_angle=10.0).success
    out = tmp_path / "replayed.json"
    run = subprocess.run(covgs_cmd("eval", "budget-replay", str(path), "--budget", "3.5",
                                   "--best-window", "5", "--best-weights", "parallel=1",
                                   "--json", str(out)),
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "successes 0 -> 1 of 1" in run.stdout
    assert json.loads(out.read_text())["results"][0]["trials"][0]["frame"] == 20
    record["config"]["budget"] = 3.0  # a record with a budget replays budgets up to its own
    path.write_text(json.dumps(record))
    run = subprocess.run(covgs_cmd("eval", "budget-replay", str(path)), capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 2 and "recorded with a budget of 3 s" in run.stderr


def test_a_trial_that_stopped_before_the_budget_keeps_its_recorded_end():
    norms = [0.5] * 30
    norms[10:15] = [0.05] * 5
    detail = {"trial": 3, "success": False, "distance_m": 0.06, "radius_m": 0.02,
              "angle_deg": 3.0, "steps": 30, "phase": "SETTLED",
              "error_norms": norms, "phases": ["SERVO"] * 29 + ["SETTLED"],
              "truth_series": {"distance_mm": [60.0] * 10 + [5.0] * 5 + [60.0] * 15,
                               "angle_deg": [3.0] * 30}}
    r = replay_trial(detail, budget=3.5, period=0.1, window=5, max_angle=10.0)
    assert r.ended_before and r.frame is None and not r.success and r.distance_mm == 60.0
    # one still servoing when its record ends is cut at the budget: it goes back to the dip
    detail["phase"] = "SERVO"
    r = replay_trial(detail, budget=3.5, period=0.1, window=5, max_angle=10.0)
    assert not r.ended_before and r.frame == 10 and r.success
    # a budget spent before the stop: the budget ends it, whatever came after
    detail["phase"] = "CONVERGED"
    assert not replay_trial(detail, budget=2.5, period=0.1, window=5, max_angle=10.0).ended_before


def _weighted_record(budget: float | None):
    """One trial whose |E| dips at frames 5-9 by its line's error (the point still 50 px
    off) and whose point's error is least at frames 20-24, where the face is on the nail."""
    n = 40
    pp = [50.0] * n
    pp[20:25] = [2.0] * 5
    ll = [0.5] * n
    ll[5:10] = [0.0] * 5
    norms = [float(np.hypot(p / 500.0, line)) for p, line in zip(pp, ll, strict=True)]
    dist = [60.0] * n
    dist[20:25] = [5.0] * 5
    detail = {"trial": 0, "success": False, "distance_m": 0.06, "radius_m": 0.02,
              "error_norms": norms, "phases": ["SERVO"] * n,
              "selection_series": {"point_to_point": {"error": pp},
                                   "line_to_line": {"error": ll}},
              "truth_series": {"distance_mm": dist, "angle_deg": [3.0] * n}}
    cfg = {"period": 0.1, "max_angle_deg": 10.0, **({"budget": budget} if budget else {})}
    return detail, {"config": cfg, "results": [{"hammer": "B", "details": [detail]}]}


def test_weights_replay_the_merit_from_the_per_constraint_errors():
    detail, _ = _weighted_record(None)
    m = merit_series(detail, {"parallel": 0.0})
    np.testing.assert_allclose(m[0], 50.0 / 500.0)  # the line's share taken out
    np.testing.assert_allclose(m[21], 2.0 / 500.0)
    half = merit_series(detail, {"parallel": 0.5})
    np.testing.assert_allclose(half[0], np.hypot(0.1, 0.25))
    assert merit_series(detail, {}) is detail["error_norms"]
    plain = replay_trial(detail, budget=3.5, period=0.1, window=5, max_angle=10.0)
    assert plain.frame == 5 and not plain.success  # the line's dip, 60 mm off
    r = replay_trial(detail, budget=3.5, period=0.1, window=5, max_angle=10.0,
                     weights={"parallel": 0.0})
    assert r.frame == 20 and r.success and r.distance_mm == 5.0
    detail["selection_series"]["line_to_line"]["error"][3] = None  # a weighed kind unjudged
    assert merit_series(detail, {"parallel": 0.0})[3] is None
    del detail["selection_series"]
    with pytest.raises(ValueError, match="no selection_series"):
        merit_series(detail, {"parallel": 0.0})


def test_the_cli_weighs_and_replays_budgets_up_to_the_recorded_one(tmp_path):
    _, record = _weighted_record(3.5)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(record))
    run = subprocess.run(covgs_cmd("eval", "budget-replay", str(path), "--budget", "3.5",
                                   "--best-window", "5"),  # the controller's default weights
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "successes 0 -> 1 of 1" in run.stdout and "weights parallel=0" in run.stdout
    run = subprocess.run(covgs_cmd("eval", "budget-replay", str(path), "--budget", "4"),
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "replays budgets up to that, not 4 s" in run.stderr
