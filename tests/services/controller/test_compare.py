"""The paired comparison of trial records: pairs by grasp, splits the choice by phase."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from covgs_controller.compare import compare, load_side, report, right_by_phase

from tests.conftest import covgs_cmd


def _trial(seed: int, success: bool, distance_mm: float, right: list[int | None],
           phases: list[str | None], reached: int = 0) -> dict:
    return {"trial": seed % 1000, "seed": seed, "success": success, "distance_m": distance_mm / 1e3,
            "angle_deg": 5.0, "success_frames": reached, "phases": phases,
            "selection_series": {"line_to_line": {"right": right}}}


def _record(path: Path, hammer: str, trials: list[dict]) -> str:
    path.write_text(json.dumps({"config": {}, "results": [{"hammer": hammer, "details": trials}]}))
    return str(path)


def test_right_is_counted_per_phase_and_unjudged_frames_are_skipped():
    d = _trial(0, False, 50.0, right=[1, 0, None, 1, 1, 0],
               phases=["EXPLORE", "EXPLORE", "SERVO", "SERVO", "CONVERGED", None])
    got = right_by_phase(d, "line_to_line")
    assert got == {"all": (3, 5), "explore": (1, 2), "servo": (2, 2)}
    assert right_by_phase(d, "point_to_point") == {"all": (0, 0), "explore": (0, 0), "servo": (0, 0)}


def test_trials_pair_by_hammer_and_seed_and_the_figures_are_over_pairs_only(tmp_path):
    ph = ["EXPLORE", "SERVO"]
    base = load_side([
        _record(tmp_path / "bA.json", "A", [_trial(0, False, 80.0, [0, 0], ph),
                                            _trial(1, True, 5.0, [1, 1], ph, reached=3)]),
        _record(tmp_path / "bB.json", "B", [_trial(1000, False, 30.0, [0, 1], ph, reached=1),
                                            _trial(1001, False, 99.0, [0, 0], ph)])])
    new = load_side([_record(tmp_path / "n.json", "A", [_trial(0, True, 6.0, [1, 1], ph, reached=2),
                                                        _trial(1, False, 40.0, [0, 1], ph)]),
                     _record(tmp_path / "nB.json", "B", [_trial(1000, True, 9.0, [1, 1], ph, 4)])])
    cmp = compare(base, new)
    assert cmp["unpaired"] == {"base": [("B", 1001)], "new": []}
    a, b, all_ = (cmp["hammers"][h] for h in ("A", "B", "all"))
    assert (a["base"]["successes"], a["new"]["successes"]) == (1, 1)
    assert a["gained"] == [["A", 0]] and a["lost"] == [["A", 1]] and a["closer"] == 1
    assert a["base"]["median_distance_mm"] == pytest.approx(42.5)
    # B's unpaired seed 1001 (99 mm, never right) enters no figure
    assert b["base"]["trials"] == 1 and b["base"]["median_distance_mm"] == pytest.approx(30.0)
    assert b["base"]["right"]["line_to_line"] == {"all": 0.5, "explore": 0.0, "servo": 1.0}
    assert all_["base"]["reached"] == 2 and all_["new"]["reached"] == 2
    assert all_["new"]["right"]["line_to_line"]["explore"] == pytest.approx(2 / 3)
    text = report(cmp)
    assert "| successes | 1 -> 1 | 0 -> 1 | 1 -> 2 |" in text
    assert "unpaired in --base: B/1001" in text


def test_bad_records_are_refused_with_the_file_named(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not a trial record"):
        load_side([str(bad)])
    twice = _record(tmp_path / "t.json", "A", [_trial(3, False, 1.0, [], [])] * 2)
    with pytest.raises(ValueError, match="seed 3 is in the records twice"):
        load_side([twice])
    no_seed = _record(tmp_path / "s.json", "A", [{"trial": 0, "success": False}])
    with pytest.raises(ValueError, match="s.json: a trial without its hammer or seed"):
        load_side([no_seed])
    a = load_side([_record(tmp_path / "a.json", "A", [_trial(0, False, 1.0, [], [])])])
    c = load_side([_record(tmp_path / "c.json", "C", [_trial(0, False, 1.0, [], [])])])
    with pytest.raises(ValueError, match="no trial of --new has a twin"):
        compare(a, c)


def test_the_command_prints_the_table_and_writes_json(tmp_path):
    f = _record(tmp_path / "r.json", "D", [_trial(3000, True, 4.0, [1], ["SERVO"], 1)])
    out = tmp_path / "cmp.json"
    p = subprocess.run([*covgs_cmd(), "eval", "compare", "--base", f, "--new", f, "--json", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "| successes | 1 -> 1 | 1 -> 1 |" in p.stdout
    assert json.loads(out.read_text())["hammers"]["D"]["closer"] == 0
    p = subprocess.run([*covgs_cmd(), "eval", "compare", "--base", f, "--new", str(tmp_path / "none.json")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "none.json: not a trial record" in p.stderr
