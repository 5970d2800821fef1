"""``covgs eval trials`` end to end: router, lockstep sim, oracle and a controller per trial."""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest
from covgs_shared.task import load_task

from tests.conftest import covgs_cmd

pytest.importorskip("covgs_sim.service")


@pytest.mark.slow
def test_trials_with_the_oracle_report_success_per_hammer(tmp_path):
    out = tmp_path / "trials.json"
    # small images: the oracle reads truth, not pixels, and the renderer costs per pixel
    run = subprocess.run(
        covgs_cmd("eval", "trials", "--errors", "oracle", "--hammers", "B", "--trials", "1",
                  "--seed", "7", "--json", str(out), "--log-dir", str(tmp_path / "logs"),
                  "--sim-arg=--width=160", "--sim-arg=--height=120"),
        capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout + run.stderr
    data = json.loads(out.read_text())
    (res,) = data["results"]
    assert res["method"] == "uvs+oracle" and res["hammer"] == "B" and res["cameras"] == "stereo"
    assert res["trials"] == 1 and res["success_rate"] == 1.0
    (d,) = res["details"]
    assert d["success"] and d["phase"] == "CONVERGED"
    assert d["distance_m"] < d["radius_m"] and d["angle_deg"] < 10.0
    assert 0 < d["steps"] < 600 and d["sim_time"] == pytest.approx(d["steps"] * 0.1, abs=0.05)
    assert d["first_success_step"] is not None and d["first_success_step"] <= d["steps"]
    # converged: every frame from the first that met the test to the end met it (within 2
    # frames: a CONVERGED oracle holds where it stopped)
    assert d["steps"] - d["first_success_step"] - 2 <= d["success_frames"] <= d["steps"] + 1
    assert res["reached"] == 1
    # the per-step series of the run report: one entry per frame from the reset to the end
    norms, phases = d["error_norms"], d["phases"]
    assert len(norms) == len(phases) == d["steps"] + 1
    assert sum(n is None for n in norms) <= 2
    assert norms[-1] < 0.004 < norms[0]
    assert phases[-1] == "CONVERGED" and {"EXPLORE", "SERVO"} <= set(phases)
    assert data["config"]["method"] == "uvs" and data["config"]["errors"] == "oracle"
    # every frame's selection judged against its truth: the oracle's is the truth
    assert d["selection_right"] == {"line_to_line": 1.0, "point_to_point": 1.0}
    assert res["selection_right"] == d["selection_right"]
    # and per step: right, the constraint's own error (pixels for PP), the top-1 score
    series = d["selection_series"]
    assert set(series) == {"line_to_line", "point_to_point"}
    pp = series["point_to_point"]
    assert all(len(v) == d["steps"] + 1 for v in pp.values())
    judged = [i for i, r in enumerate(pp["right"]) if r is not None]
    assert len(judged) >= d["steps"] - 2 and all(pp["right"][i] == 1.0 for i in judged)
    assert pp["error"][judged[0]] > 20.0 > 2.0 > pp["error"][judged[-1]]  # pixels, both cameras
    assert all(pp["score"][i] == 1.0 for i in judged)  # the oracle is sure
    assert "tool_angle_deg" not in pp  # points have no direction
    ll_deg = [v for v in series["line_to_line"]["tool_angle_deg"] if v is not None]
    assert len(ll_deg) >= d["steps"] - 2 and max(ll_deg) < 1e-3  # the truth's own lines...
    pp_px = [v for v in pp["tool_offset_px"] if v is not None]
    assert len(pp_px) >= d["steps"] - 2 and max(pp_px) < 1e-3  # ...and points
    assert "selection right: LL 100% PP 100%" in run.stdout
    # the judge's errors per step: from the grasp's distance down to the final one
    dist = d["truth_series"]["distance_mm"]
    assert len(dist) == d["steps"] + 1 and sum(v is None for v in dist) <= 2
    assert dist[-1] == pytest.approx(1e3 * d["distance_m"]) and dist[0] > 3 * dist[-1]
    assert d["truth_series"]["angle_deg"][-1] == pytest.approx(d["angle_deg"])


def test_the_watcher_judges_each_cameras_selection_against_its_frames_truth():
    from covgs_controller.oracle import oracle_error
    from covgs_controller.trials import Watcher

    from tests.services.controller.test_oracle_metrics import K, make_truth

    task = load_task("hammering")
    w = Watcher.__new__(Watcher)  # the judging part only: no session
    w.specs = {c.name: c for c in task.constraints}
    w.Ks, w.parts, w.sizes, w._unjudged, w.truths = {"left": K, "right": K}, {}, {}, {}, {}
    w.misses = {}
    truth = make_truth([0.6, 0.0, 0.095], [0.0, 0.0, -1.0])
    truth.radii.update({"nail.top": 0.003, "hammer.head_axis": 0.015, "nail.axis": 0.003})
    right = oracle_error(task, truth)
    w._judge(right, truth)
    assert w.right[truth.frame_id] == {"point_to_point": True, "line_to_line": True}
    # the truth's lines lie on their axes, its points on theirs
    assert w.misses[truth.frame_id] == {
        "line_to_line": pytest.approx({"tool_angle_deg": 0.0, "target_angle_deg": 0.0}, abs=1e-6),
        "point_to_point": pytest.approx({"tool_offset_px": 0.0, "target_offset_px": 0.0}, abs=1e-6)}
    turned = oracle_error(task, truth)
    ll_right = next(i for i, b in enumerate(turned.blocks)
                    if b.kind == "line_to_line" and b.camera == "right")
    px = turned.blocks[ll_right].pixels.copy()
    mid, half = 0.5 * (px[0] + px[1]), 0.5 * (px[1] - px[0])
    c, s = math.cos(math.radians(7.0)), math.sin(math.radians(7.0))
    half = np.array([c * half[0] - s * half[1], s * half[0] + c * half[1]])
    px[0], px[1] = mid - half, mid + half  # the right view's tool line turned 7 degrees
    turned.blocks[ll_right].pixels = px
    w._judge(turned, truth)
    ll = w.misses[truth.frame_id]["line_to_line"]
    assert ll == pytest.approx({"tool_angle_deg": 7.0, "target_angle_deg": 0.0}, abs=1e-6)
    assert w.right[truth.frame_id]["line_to_line"]  # within the 10-degree test still
    wrong = oracle_error(task, truth)
    wrong.blocks[2].pixels = wrong.blocks[2].pixels + 60.0  # the right camera's PP, elsewhere
    w._judge(wrong, truth)
    assert w.right[truth.frame_id] == {"point_to_point": False, "line_to_line": True}
    # the moved pick is the PP's tool part (pixels[0]) and target part (pixels[1]) both
    assert w.parts[truth.frame_id] == {"point_to_point": (False, False), "line_to_line": (True, True)}
    wrong = oracle_error(task, truth)
    wrong.blocks[2].pixels = wrong.blocks[2].pixels + np.array([[0.0, 0.0], [60.0, 0.0]])
    w._judge(wrong, truth)  # only the target's feature moved, in one camera
    assert w.parts[truth.frame_id]["point_to_point"] == (True, False)
    assert w.right[truth.frame_id]["point_to_point"] is False
    # the PP error's size over both cameras, in pixels: the moved pick's share is its 60 px
    pp_px, _ = w.sizes[truth.frame_id]["point_to_point"]
    assert pp_px == pytest.approx(float(np.linalg.norm(np.concatenate(
        [b.error for b in wrong.blocks if b.kind == "point_to_point"]))))


def test_selection_series_lines_the_judged_frames_up_by_step():
    from covgs_controller.trials import selection_series

    right = {10: {"point_to_point": True}, 12: {"point_to_point": False, "line_to_line": True}}
    sizes = {10: {"point_to_point": (30.0, 0.9)},
             12: {"point_to_point": (5.0, 0.4), "line_to_line": (0.1, float("nan"))}}
    parts = {10: {"point_to_point": (True, True)}, 12: {"point_to_point": (True, False)}}
    misses = {10: {"point_to_point": {"tool_offset_px": 3.0}},
              12: {"point_to_point": {"tool_offset_px": math.nan},
                   "line_to_line": {"tool_angle_deg": 6.5, "target_angle_deg": math.nan}}}
    s = selection_series(right, sizes, f0=10, last=13, parts=parts, misses=misses)
    assert s["line_to_line"].pop("tool_angle_deg") == [None, None, 6.5, None]
    assert "target_angle_deg" not in s["line_to_line"]  # never seen in every view
    assert s["point_to_point"].pop("tool_offset_px") == [3.0, None, None, None]
    assert s["point_to_point"].pop("tool_right") == [1.0, None, 1.0, None]
    assert s["point_to_point"].pop("target_right") == [1.0, None, 0.0, None]
    assert s["line_to_line"].pop("tool_right") == [None] * 4  # judged, but without parts
    s["line_to_line"].pop("target_right")
    assert s["point_to_point"] == {"right": [1.0, None, 0.0, None], "error": [30.0, None, 5.0, None],
                                   "score": [0.9, None, 0.4, None]}
    assert s["line_to_line"] == {"right": [None, None, 1.0, None], "error": [None, None, 0.1, None],
                                 "score": [None, None, None, None]}  # NaN is not JSON


def test_truth_series_lines_the_judges_errors_up_by_step():
    from covgs_controller.trials import Watcher, truth_series

    from tests.services.controller.test_oracle_metrics import make_truth

    w = Watcher.__new__(Watcher)  # the truth bookkeeping only: no session
    w.truths, w.judged, w._unjudged, w.latest_truth = {}, {}, {}, None
    for i in range(300):  # more frames than the watcher keeps truths of
        w._on_truth(make_truth([0.6, 0.0, 0.095 + 1e-4 * i], [0.0, 0.0, -1.0], frame_id=i))
    assert len(w.truths) < 300 and len(w.judged) == 300
    del w.judged[2]
    s = truth_series(w.judged, f0=0, last=3)
    assert s["distance_mm"] == pytest.approx([0.0, 0.1, None, 0.3])
    assert s["angle_deg"][2] is None and s["angle_deg"][3] == pytest.approx(0.0, abs=1e-6)


def test_step_series_takes_the_first_state_of_each_frame():
    from covgs_controller.trials import step_series
    from covgs_shared.messages import ControllerState as S

    states = [S(phase="IDLE", error_seq=-1), S(phase="EXPLORE", error_norm=0.5, error_seq=10),
              S(phase="EXPLORE", error_norm=0.5, error_seq=10),  # a heartbeat
              S(phase="HOLD", error_seq=11),  # no norm yet: the next state of the frame has it
              S(phase="SERVO", error_norm=0.4, error_seq=11), S(phase="SERVO", error_norm=0.1, error_seq=13),
              S(phase="CONVERGED", error_norm=0.01, error_seq=99)]  # after the end
    norms, phases = step_series(states, f0=10, last=13)
    assert norms == [0.5, 0.4, None, 0.1]
    assert phases == ["EXPLORE", "HOLD", None, "SERVO"]


def test_exploration_starts_keep_each_explorations_first_step_and_reason():
    from covgs_controller.trials import exploration_starts
    from covgs_shared.messages import ControllerState as S

    states = [S(phase="EXPLORE", detail="initial Jacobian", error_seq=9),  # before the reset
              S(phase="SERVO", error_seq=9),
              S(phase="EXPLORE", detail="initial Jacobian", error_seq=10),
              S(phase="EXPLORE", detail="initial Jacobian", error_seq=10),  # a heartbeat
              S(phase="EXPLORE", detail="initial Jacobian", error_seq=11),
              S(phase="SERVO", detail="explored", error_seq=12),
              S(phase="EXPLORE", detail="re-probe: stalled at 0.05", error_seq=15),
              S(phase="SERVO", error_seq=16),
              S(phase="EXPLORE", detail="re-probe: error grew to 0.3", error_seq=30)]  # after
    assert exploration_starts(states, f0=10, last=20) == [
        {"step": 0, "why": "initial Jacobian"}, {"step": 5, "why": "re-probe: stalled at 0.05"}]


def test_baseline_methods_take_their_flags_from_method_arg(tmp_path):
    run = subprocess.run(covgs_cmd("eval", "trials", "--method", "replay", "--controller-arg=--gain=2"),
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--method-arg" in run.stderr
    from argparse import Namespace

    from covgs_controller.trials import controller_argv

    ns = Namespace(method="replay", method_arg=["--trajectory", "t_{hammer}.json"], controller_arg=[],
                   errors="oracle")
    argv = controller_argv(ns, "C", "ctl-1", ["--mode", "client"])
    assert argv[-8:] == ["baseline", "replay", "--instance", "ctl-1", "--trajectory", "t_C.json",
                         "--mode", "client"]


def test_the_controller_gets_the_trial_time_limit_as_its_budget_unless_told_otherwise():
    from argparse import Namespace

    from covgs_controller.trials import build_parser, controller_argv

    def argv(*flags: str) -> list[str]:
        ns = build_parser("t").parse_args(["--errors", "perception", "--model", "m.pt", *flags])
        return controller_argv(ns, "B", "ctl-1", [])

    assert "--budget=29" in argv("--max-sim-time", "30")
    assert "--budget=27.5" in argv("--max-sim-time", "30", "--budget-margin", "2.5")
    assert "--budget=12" in argv("--budget", "12")
    assert not any(a.startswith("--budget") for a in argv("--budget", "0"))
    # a controller flag comes after, so it wins (argparse keeps the last)
    mine = argv("--controller-arg=--budget=5")
    assert mine.index("--budget=5") > mine.index("--budget=59")
    replay = Namespace(method="replay", method_arg=[], controller_arg=[], errors="oracle")
    assert not any(a.startswith("--budget") for a in controller_argv(replay, "B", "c", []))
    run = subprocess.run(covgs_cmd("eval", "trials", "--budget", "-1"), capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 2 and "--budget must be >= 0" in run.stderr


def test_truth_for_servos_on_the_oracles_mix_and_refuses_what_it_cannot_mix():
    from covgs_controller.trials import _mixing_oracle_argv, build_parser, controller_argv

    ns = build_parser("t").parse_args(["--errors", "perception", "--model", "m.pt",
                                       "--truth-for", "line_to_line"])
    argv = controller_argv(ns, "C", "ctl-1", [])
    assert argv[argv.index("--errors") + 1] == "oracle"  # the mix, not perception's own
    assert _mixing_oracle_argv(ns)[-2:] == ["--learned", "point_to_point"]
    plain = build_parser("t").parse_args(["--errors", "perception", "--model", "m.pt"])
    assert controller_argv(plain, "C", "c", [])[controller_argv(plain, "C", "c", []).index(
        "--errors") + 1] == "perception"
    for flags, says in (
            (["--truth-for", "line_to_line"], "needs --method uvs --errors perception"),
            (["--errors", "perception", "--model", "m.pt", "--truth-for", "lines"],
             "--truth-for: lines: not a constraint kind"),
            (["--errors", "perception", "--model", "m.pt",
              "--truth-for", "line_to_line,point_to_point"], "not none or all")):
        run = subprocess.run(covgs_cmd("eval", "trials", *flags), capture_output=True, text=True,
                             timeout=60)
        assert run.returncode == 2 and says in run.stderr, (flags, run.stderr)


@pytest.mark.slow
def test_trials_with_trajectory_replay_instead_of_the_controller(tmp_path):
    """--method replay: the baseline process replaces the controller; no error source runs."""
    pytest.importorskip("covgs_baselines.tracking")
    traj = tmp_path / "traj_B.json"
    rec = subprocess.run(covgs_cmd("baseline", "record-trajectory", "--hammer", "B", "--out", str(traj)),
                         capture_output=True, text=True, timeout=120)
    assert rec.returncode == 0, rec.stdout + rec.stderr
    out = tmp_path / "trials.json"
    run = subprocess.run(
        covgs_cmd("eval", "trials", "--method", "replay", "--method-arg=--trajectory",
                  f"--method-arg={tmp_path}/traj_{{hammer}}.json", "--hammers", "B", "--trials", "1",
                  "--seed", "7", "--json", str(out), "--log-dir", str(tmp_path / "logs"),
                  "--sim-arg=--width=160", "--sim-arg=--height=120"),
        capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout + run.stderr
    data = json.loads(out.read_text())
    assert data["config"]["method"] == "replay" and data["config"]["errors"] is None
    (res,) = data["results"]
    assert res["method"] == "trajectory-replay"
    (d,) = res["details"]
    # the replay runs the recorded path open loop: it ends, whether or not the grasp let it hit
    assert d["phase"] == "CONVERGED" and d["detail"].startswith("end of trajectory")
    assert len(d["error_norms"]) == d["steps"] + 1 and "SERVO" in d["phases"]
    assert not (tmp_path / "logs" / "oracle.log").exists()


def test_a_trial_stopped_by_the_time_limit_is_judged_on_its_last_frame_within_it():
    from covgs_controller.trials import last_in_time

    from tests.services.controller.test_oracle_metrics import make_truth

    def at(frame: int, stamp: float):
        t = make_truth([0.6, 0.0, 0.095], [0.0, 0.0, -1.0], frame_id=frame)
        t.stamp = stamp
        return t

    t0 = at(100, 5.0)
    truths = {k: at(k, 5.0 + 0.1 * (k - 100)) for k in range(90, 402)}  # 90..99: the trial before
    assert last_in_time(truths, t0, 30.0).frame_id == 400  # 30.0 s in; 401 is 30.1 s
    assert last_in_time({k: truths[k] for k in range(90, 100)}, t0, 30.0) is None


def test_a_trial_waits_for_the_last_error_in_flight_before_its_controller_starts():
    """The last trial's last error must not reach the next trial's controller (it would
    command a probe that the reset sim turns into a step of the new episode)."""
    import threading
    import time
    from argparse import Namespace
    from types import SimpleNamespace

    from covgs_controller.trials import METHODS, TrialRunner

    class FakeWatch:
        def __init__(self) -> None:
            self.cond = threading.Condition()
            self.latest_truth = SimpleNamespace(frame_id=296)
            self.last_error_seq = 295

        def wait(self, pred, timeout):
            deadline = time.monotonic() + timeout
            with self.cond:
                while not pred() and time.monotonic() < deadline:
                    self.cond.wait(0.05)
                return pred()

    runner = object.__new__(TrialRunner)
    runner.ns = Namespace(error_wait=5.0)
    runner.method = METHODS["uvs"]
    runner.watch = watch = FakeWatch()

    def answer() -> None:
        time.sleep(0.3)
        with watch.cond:
            watch.last_error_seq = 296
            watch.cond.notify_all()

    threading.Thread(target=answer, daemon=True).start()
    t0 = time.monotonic()
    assert runner.drain() and time.monotonic() - t0 >= 0.25
    runner.ns = Namespace(error_wait=0.2)
    watch.latest_truth = SimpleNamespace(frame_id=300)  # a frame whose error never comes
    assert not runner.drain()
    runner.method = METHODS["replay"]  # no error source: nothing to wait for
    assert runner.drain()


def test_a_trial_that_settled_above_the_tolerance_does_not_count_as_converged():
    from covgs_controller.trials import TrialResult, summarise

    def trial(t: int, detail: str, steps: int, phase: str = "CONVERGED") -> TrialResult:
        return TrialResult(trial=t, seed=t, success=False, phase=phase, steps=steps,
                           sim_time=0.1 * steps, wall_time=1.0, distance_m=0.03, radius_m=0.02,
                           angle_deg=5.0, strike_angle_deg=5.0, first_success_step=None,
                           detail=detail)

    row = summarise("m", "B", "stereo", [trial(0, "|E| < 0.004 for 5 frames", 100),
                                         trial(1, "settled: budget of 29 s spent (29 s)", 293,
                                               "SETTLED"),
                                         # a converged controller that the budget then fixed
                                         trial(2, "settled: budget of 29 s spent, converged",
                                               293)])
    assert row["steps_to_converge"]["max"] == 100 and row["steps_to_converge"]["median"] == 100
